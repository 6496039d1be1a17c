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
