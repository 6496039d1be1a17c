# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Every performance figure in one run: a thin wrapper of `egoallo bench` (same options).

Usage: `.venv/bin/python bench/bench_all.py --json out/bench.json --plot out/bench.png`, or
with `--quick` (under a minute).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.cli.bench import add_arguments, run_from_args  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Parse `egoallo bench`'s options and run it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
