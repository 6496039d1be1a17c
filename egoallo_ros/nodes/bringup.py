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

"""`egoallo_bringup`: the pose, estimator and image nodes in one process.

Why: launch and ros2cli are not on PyPI, so this is how the graph runs from a venv; on a real
install it also saves two processes. The nodes talk over their ordinary topics (same graph as
under launch). The estimator and image nodes share a MultiThreadedExecutor (their callback
groups keep a diffusion window from blocking inputs and diagnostics). The pose node, whose
input may be 1 kHz, spins on its own SingleThreadedExecutor thread: rclpy 7's
MultiThreadedExecutor loses 15–30 % of a 1 kHz stream here (measured; ros2/rclpy#1452), a
single-threaded one none. SIGINT and SIGTERM end both spins (rclpy's signal handlers shut the
context down); every node is then destroyed and the process exits 0.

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
from typing import Sequence

import rclpy
from rclpy.executors import (
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node
from rclpy.parameter import Parameter
import yaml

from egoallo_ros.nodes.common import reject, shutdown_quietly, startup_error
from egoallo_ros.nodes.estimator_node import EstimatorNode
from egoallo_ros.nodes.image_node import ImageNode
from egoallo_ros.nodes.pose_node import PoseNode


#: The bringup's nodes, by name (the prefix of a per-node `-p node:name:=value`).
NODES = {"egoallo_pose": PoseNode, "egoallo_estimator": EstimatorNode,
         "egoallo_image": ImageNode}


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
    node's and the estimator's rate_hz differing) is one line on stderr, no traceback.
    """
    rclpy.init(args=args)
    overrides = node_overrides(sys.argv if args is None else args)
    nodes: list[Node] = []
    pose_executor = SingleThreadedExecutor()
    executor = MultiThreadedExecutor(num_threads=3)
    pose_thread = threading.Thread(target=_spin_quietly, args=(pose_executor,), daemon=True,
                                   name="egoallo_pose_executor")
    try:
        try:
            pose = PoseNode(parameter_overrides=overrides["egoallo_pose"])
            nodes.append(pose)
            est = EstimatorNode(parameter_overrides=overrides["egoallo_estimator"])
            nodes.append(est)
            nodes.append(ImageNode(parameter_overrides=overrides["egoallo_image"]))
            if pose.rate_hz != est.rate_hz:
                reject(est, "rate_hz", est.rate_hz,
                       f"differs from {pose.get_name()}'s rate_hz = {pose.rate_hz}: the "
                       "estimator takes the pose node's stream, so both must be equal")
        except Exception as exc:  # noqa: B902 - see startup_error
            print(startup_error("egoallo_bringup", exc), file=sys.stderr)
            return 2
        pose_executor.add_node(nodes[0])
        for node in nodes[1:]:
            executor.add_node(node)
        pose_thread.start()
        nodes[0].get_logger().info("egoallo_bringup: all nodes up, spinning")
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # a signal between two waits: rcl says 'context is not valid'
        if rclpy.ok():
            raise
    finally:
        shutdown_quietly()  # ends the pose thread's spin too
        if pose_thread.is_alive():
            pose_thread.join(timeout=5.0)
        executor.shutdown()
        pose_executor.shutdown()
        for node in reversed(nodes):
            node.destroy_node()
    return 0


def _spin_quietly(executor: SingleThreadedExecutor) -> None:
    """Spin until the context shuts down (the shutdown exception is the normal end)."""
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # the same shutdown race as in main()
        if rclpy.ok():
            raise


if __name__ == "__main__":
    sys.exit(main())
