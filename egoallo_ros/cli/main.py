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

"""The one `egoallo` command: each subcommand lives in its own module under `egoallo_ros.cli`.

A subcommand module exposes `register(subparsers)`, which adds its parser and sets `func`
(a callable taking the parsed `argparse.Namespace` and returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: Modules that contribute subcommands, imported lazily so `egoallo --help` stays fast.
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "egoallo_ros.cli.body",
    "egoallo_ros.cli.data",
    "egoallo_ros.cli.export",
    "egoallo_ros.cli.model",
    "egoallo_ros.cli.bags",
    "egoallo_ros.cli.viz",
    "egoallo_ros.cli.hands",
    "egoallo_ros.cli.demo",
    "egoallo_ros.cli.bench",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(prog="egoallo", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `egoallo` console script.

    Any error is one line and exit 2 (a missing, truncated or corrupt file fails inside
    numpy, safetensors, zipfile or torch with their own exception types, and a user needs the
    message, not the stack); `EGOALLO_TRACEBACK=1` re-raises it for a developer.
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"egoallo {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: B902 - see the docstring
        if os.environ.get("EGOALLO_TRACEBACK") == "1":
            raise
        what = "" if isinstance(exc, (FileNotFoundError, ValueError)) else (
            f"{type(exc).__name__}: ")
        text = " ".join(str(exc).split()) or "(no message)"
        print(f"egoallo {args.command}: error: {what}{text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
