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

"""
Shared pytest setup: loopback-only DDS for every ROS test, and the real-data paths.

DDS must never leave the host in tests, and concurrent test runs on one host must not see each
other, so the environment is forced here, in ``pytest_configure``, before any test module (and so
rclpy) is imported. rcl reads these variables at ``rclpy.init``; the shared-library path of the
PyPI wheels is set by their own ``.pth`` hook (or by ``tools/ros_env.sh``) at interpreter start.
"""

from __future__ import annotations

import os
from pathlib import Path
import sys
from typing import Iterator

import pytest

from egoallo_ros.nodes import dds_env

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


def run_domain_id() -> int:
    """Return the ROS domain for this test run: 1..101 from the pid (why: per run)."""
    override = os.environ.get("EGOALLO_TEST_DOMAIN_ID")
    return int(override) if override else dds_env.domain_id(os.getpid())


def force_loopback_ros_env() -> dict[str, str]:
    """Force `dds_env`'s loopback-only DDS environment in ``os.environ``; return it."""
    env = dds_env.apply(os.environ, os.getpid(), force=True, keep_domain=False)
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"] = str(run_domain_id())
    # PyPI wheels in a venv: ament_index must find the venv's share/ (a colcon install has its
    # own AMENT_PREFIX_PATH, left as it is).
    if sys.prefix != sys.base_prefix and (Path(sys.prefix) / "share" / "rclpy").is_dir():
        parts = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
        if sys.prefix not in parts:
            os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *parts])
    return env


def pytest_configure(config: pytest.Config) -> None:
    """Force the DDS environment before test modules import rclpy."""
    try:
        dds_env.profile_path()
    except FileNotFoundError as exc:
        raise pytest.UsageError(str(exc)) from None
    if "rclpy" in sys.modules:
        # Only a problem if rclpy was also initialised already; rcl reads the env at init.
        import rclpy

        if rclpy.ok():
            raise pytest.UsageError("rclpy was initialised before the DDS env was forced")
    force_loopback_ros_env()


def pytest_report_header(config: pytest.Config) -> str:
    """Show the DDS settings in the pytest header (helps when two runs collide)."""
    return (f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')} "
            f"RMW={os.environ.get('RMW_IMPLEMENTATION')} "
            f"profile={os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE')}")


@pytest.fixture
def ros_context() -> Iterator[object]:
    """
    Give an initialised rclpy Context for one test, shut down afterwards.

    Pass it to nodes (``Node(..., context=ros_context)``) and executors
    (``MultiThreadedExecutor(context=ros_context)``).
    """
    rclpy = pytest.importorskip("rclpy")
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        context.try_shutdown()


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """Return the shared real-data directory (``../shared`` from the repo root), or skip."""
    if not SHARED_DIR.is_dir():
        pytest.skip(f"shared data directory {SHARED_DIR} is absent")
    return SHARED_DIR


@pytest.fixture(scope="session")
def aria_dir(shared_dir: Path) -> Path:
    """Return the Project Aria sample data directory, or skip."""
    path = shared_dir / "data" / "aria"
    if not path.is_dir():
        pytest.skip(f"Aria sample data directory {path} is absent")
    return path
