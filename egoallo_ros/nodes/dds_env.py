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

"""The loopback-only DDS environment, declared once for the shell, the tests and the demo.

Why one module: `tools/ros_env.sh` (it evals the `export` lines this file prints),
`test/conftest.py` and `egoallo demo` must agree on every variable, or a test run and a demo
run could differ in what leaves the host. rcl reads these at `rclpy.init`, so they are set
before that. This module imports nothing from rclpy or the package (the shell runs it by path,
before anything is set).

    RMW_IMPLEMENTATION                the only RMW on PyPI
    FASTRTPS/FASTDDS_DEFAULT_PROFILES_FILE  UDPv4 on 127.0.0.1 plus shared memory only
    ROS_AUTOMATIC_DISCOVERY_RANGE, ROS_STATIC_PEERS  no discovery off the host
    ROS_DOMAIN_ID                     per run (1..101, from a pid) so concurrent runs on one host
                                      do not see each other
    ROS_LOCALHOST_ONLY                unset: deprecated in Jazzy, conflicts with the range
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import shlex
import sys
from typing import MutableMapping

PROFILE_NAME = "fastdds_loopback.xml"
#: The variables that do not depend on the run or the install.
FIXED = {
    "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    "ROS_STATIC_PEERS": "",
}
#: Deprecated variables removed from the environment.
UNSET = ("ROS_LOCALHOST_ONLY",)


def profile_path() -> Path:
    """The Fast DDS loopback profile: the checkout's `config/`, else the installed share/.

    Raises FileNotFoundError naming both places: without it DDS would use every interface.
    """
    candidates = [Path(__file__).resolve().parents[2] / "config" / PROFILE_NAME,
                  Path(sys.prefix) / "share" / "egoallo_ros" / "config" / PROFILE_NAME]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"the Fast DDS loopback profile is missing (looked for "
                            f"{' and '.join(map(str, candidates))})")


def domain_id(pid: int) -> int:
    """The per-run ROS domain, 1..101, derived from `pid`."""
    return pid % 101 + 1


def loopback_env(pid: int) -> dict[str, str]:
    """Every variable of the loopback-only environment, the domain from `pid`."""
    profile = str(profile_path())
    return {**FIXED, "FASTRTPS_DEFAULT_PROFILES_FILE": profile,
            "FASTDDS_DEFAULT_PROFILES_FILE": profile, "ROS_DOMAIN_ID": str(domain_id(pid))}


def apply(environ: MutableMapping[str, str], pid: int, *, force: bool,
          keep_domain: bool = True) -> dict[str, str]:
    """Set the loopback environment in `environ`; return what it holds afterwards.

    `force` overrides what is already set (the shell, the tests); without it only unset
    variables are filled in (`egoallo demo` under a caller's own environment).
    `keep_domain` keeps an already chosen ROS_DOMAIN_ID even when forcing.
    """
    env = loopback_env(pid)
    for key, value in env.items():
        if key not in environ or (force and not (keep_domain and key == "ROS_DOMAIN_ID")):
            environ[key] = value
    for key in UNSET:
        environ.pop(key, None)
    return {key: environ[key] for key in env}


def shell_lines(environ: MutableMapping[str, str], pid: int) -> list[str]:
    """POSIX sh lines that force the environment (a domain already set is kept)."""
    env = apply(dict(environ), pid, force=True)
    return ([f"export {k}={shlex.quote(v)}" for k, v in env.items()]
            + [f"unset {k}" for k in UNSET])


def main(argv: list[str] | None = None) -> int:
    """Print the `export` lines for `tools/ros_env.sh` to eval."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pid", type=int, default=os.getppid(),
                    help="the pid the domain derives from (the sourcing shell's)")
    args = ap.parse_args(argv)
    try:
        print("\n".join(shell_lines(os.environ, args.pid)))
    except FileNotFoundError as exc:
        print(f"dds_env: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
