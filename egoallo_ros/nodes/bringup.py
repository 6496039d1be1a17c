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

"""`egoallo_bringup`: the pose node in a child process, the estimator and image nodes in this one.

Why: launch and ros2cli are not on PyPI, so this is how the graph runs from a venv. The nodes
talk over their ordinary topics (same graph as under launch). The pose node, whose input may
be 1 kHz, runs in a process of its own (`pose_process`, multiprocessing's spawn context): in
this interpreter its executor took about 0.4 of a core and held the GIL the estimator's torch
calls wait for (README, Performance, "Over DDS"). The estimator and image nodes share a
MultiThreadedExecutor (their callback groups keep a diffusion window from blocking inputs and
diagnostics); they publish 30 Hz or less, which one interpreter carries.

Lifetime: the child is started first (its imports overlap the estimator's start-up) and
reports its node's `rate_hz`, which must equal the estimator's. SIGINT and SIGTERM end this
process's spin (rclpy's signal handlers); the child ignores SIGINT (a Ctrl-C reaches the whole
process group) and is ended by the parent in order, then every node here is destroyed and the
bringup exits 0. A child that ends by itself (a crash, a kill) is one line on stderr, and the
bringup shuts down with exit 1. The child inherits this process's environment (the loopback
DDS profile, the domain id) and the same ROS arguments.

Parameters go to each node as usual: `--ros-args --params-file config/egoallo.yaml` (the
file's `/**/<node>:` keys reach that node under any namespace), `-p name:=value` (every node
that declares it) or `-p egoallo_estimator:body_id:=alice` (that node). rcl matches the node
prefix of a `-p` rule against the fully qualified name without the namespace, so under
`-r __ns:=/ns` it would silently miss; the bringup hands such per-node rules to its nodes
itself (`node_overrides`), so they hold in any namespace.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
import yaml

from egoallo_ros.nodes.common import reject, shutdown_quietly, startup_error
from egoallo_ros.nodes.pose_process import PoseProcess, PoseProcessError

PROGRAM = "egoallo_bringup"
#: The bringup's nodes, by name (the prefix of a per-node `-p node:name:=value`).
NODES = ("egoallo_pose", "egoallo_estimator", "egoallo_image")
#: Seconds a child that ended is given before it counts as dead: a signal to the whole
#: process group (systemd, a terminal) may end it just before it ends us.
CHILD_GRACE_S = 1.0


def node_overrides(args: Sequence[str]) -> dict[str, list[Parameter]]:
    """Per-node `-p <node>:<name>:=<yaml>` rules after `--ros-args`, as rclpy Parameters.

    Values are YAML, as rcl reads them (`30.0` a double, `true` a bool, `[1.0, 2.0]` a list).
    """
    out: dict[str, list[Parameter]] = {name: [] for name in NODES}
    ros = False
    it = iter(args)
    for arg in it:
        if arg == "--ros-args":
            ros = True
        elif arg == "--":
            ros = False
        elif ros and arg in ("-p", "--param"):
            rule = next(it, "")
            node, _, rest = rule.partition(":")
            name, sep, value = rest.partition(":=")
            if node in out and sep:
                out[node].append(Parameter(name, value=yaml.safe_load(value)))
    return out


def main(args: list[str] | None = None) -> int:
    """Run all nodes until SIGINT/SIGTERM; 0 on a clean shutdown, 2 when it cannot start.

    What cannot start (a bad parameter, a missing or corrupt checkpoint or body model, the pose
    node's and the estimator's rate_hz differing) is one line on stderr, no traceback. A pose
    node process that ends while the bringup runs is one line on stderr and exit 1.
    """
    from egoallo_ros.nodes.estimator_node import EstimatorNode
    from egoallo_ros.nodes.image_node import ImageNode

    argv = list(sys.argv if args is None else args)
    rclpy.init(args=args)
    overrides = node_overrides(argv)
    pose = PoseProcess(argv, [(p.name, p.value) for p in overrides["egoallo_pose"]],
                       PROGRAM)
    nodes: list[Node] = []
    executor = MultiThreadedExecutor(num_threads=3)
    stopping = threading.Event()
    died: list[str] = []
    up = False
    code = 0
    try:
        try:
            est = EstimatorNode(parameter_overrides=overrides["egoallo_estimator"])
            nodes.append(est)
            nodes.append(ImageNode(parameter_overrides=overrides["egoallo_image"]))
            info = pose.wait_up(rclpy.ok)
            if info is None:  # a signal while the child started
                return 0
            if info["rate_hz"] != est.rate_hz:
                reject(est, "rate_hz", est.rate_hz,
                       f"differs from {info['name']}'s rate_hz = {info['rate_hz']}: the "
                       "estimator takes the pose node's stream, so both must be equal")
        except PoseProcessError as exc:
            print(str(exc) if str(exc).startswith(f"{PROGRAM}:")
                  else f"{PROGRAM}: cannot start: {exc}", file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: B902 - see startup_error
            print(startup_error(PROGRAM, exc), file=sys.stderr)
            return 2
        up = True
        for node in nodes:
            executor.add_node(node)
        threading.Thread(target=_watch, args=(pose, stopping, died), daemon=True,
                         name="egoallo_pose_watch").start()
        nodes[0].get_logger().info(f"{PROGRAM}: all nodes up ({info['name']} in process "
                                   f"{pose.pid}), spinning")
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # a signal between two waits: rcl says 'context is not valid'
        if rclpy.ok():
            raise
    finally:
        stopping.set()
        shutdown_quietly()
        rc = pose.stop(10.0 if up else 1.0)
        executor.shutdown()
        for node in reversed(nodes):
            node.destroy_node()
    if died:
        print(died[0], file=sys.stderr)
        code = 1
    elif rc not in (0, None):
        print(f"{PROGRAM}: the pose node's process (pid {pose.pid}) exited with code {rc} "
              "on shutdown", file=sys.stderr)
        code = 1
    return code


def _watch(pose: PoseProcess, stopping: threading.Event, died: list[str]) -> None:
    """Shut the bringup down when the pose node's process ends before we asked it to."""
    rc = pose.wait_exit()
    deadline = time.monotonic() + CHILD_GRACE_S
    while not stopping.is_set() and rclpy.ok() and time.monotonic() < deadline:
        time.sleep(0.05)
    if stopping.is_set() or not rclpy.ok():
        return
    died.append(f"{PROGRAM}: the pose node's process (pid {pose.pid}) ended with exit code "
                f"{rc}: shutting down")
    shutdown_quietly()


if __name__ == "__main__":
    sys.exit(main())
