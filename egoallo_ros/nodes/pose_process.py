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

"""The pose node in a process of its own, started and ended by `egoallo_bringup` (and the soak).

Why: the pose node takes the device's 1 kHz stream, 0.2–0.4 of a core in rclpy's executor.
In the estimator's interpreter it held the GIL that the estimator's many small torch calls
wait for (README, Performance, "Over DDS"). A child process (multiprocessing's spawn context:
a fresh interpreter, no forked rclpy or DDS state) has an interpreter of its own; the nodes
still talk over their ordinary topics, in the environment the child inherits (the loopback
DDS profile, the domain id). The node spins on a SingleThreadedExecutor: rclpy 7's
MultiThreadedExecutor loses 15–30 % of a 1 kHz stream here (measured; ros2/rclpy#1452), and
its EventsExecutor received nothing.

Protocol over the pipe: the child builds its node and sends `("up", info)` (name, rate_hz,
input_topic), or `("error", line)` when the node cannot be built (`startup_error`); then it
answers `"status"` with the node's counters and its CPU seconds; `"stop"`, or the pipe
closing because the parent is gone, ends it (exit 0). The child ignores SIGINT: a Ctrl-C
reaches the whole process group, and the parent then ends the child itself, in order. SIGTERM
shuts it down in order too, with exit 143. Any end the parent did not ask for (a crash, a
kill, a SIGTERM) is the parent's to report (`exitcode`).
"""

from __future__ import annotations

import multiprocessing
from multiprocessing.connection import Connection, wait
import os
import signal
import threading
import time
import traceback
from typing import Any, Callable, Sequence


class PoseProcessError(RuntimeError):
    """The pose node's process could not start its node, or ended before it was up."""


class PoseProcess:
    """Start the pose node in a spawned child process; ask it for its counters; end it."""

    def __init__(self, args: Sequence[str], overrides: Sequence[tuple[str, Any]] = (),
                 program: str = "egoallo_bringup") -> None:
        """Start the child, which hands `args` (a command line, program first) to rclpy.

        The `overrides` are (name, value) pairs, the node's own `parameter_overrides`;
        `program` names the one line a startup error becomes.
        """
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_child, args=(child, list(args), list(overrides),
                                                        program),
                                   name="egoallo_pose", daemon=True)
        self.process.start()
        child.close()
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self.process.pid

    def wait_up(self, keep_waiting: Callable[[], bool] = lambda: True) -> dict[str, Any] | None:
        """The node's info once it is up; None when `keep_waiting()` turns False first.

        Raises PoseProcessError with the child's one line when its node cannot be built, or
        when the child ends without a word.
        """
        while keep_waiting():
            if self._conn.poll(0.1):
                try:
                    kind, value = self._conn.recv()
                except EOFError:
                    break
                if kind == "up":
                    return dict(value)
                raise PoseProcessError(value)
            if not self.process.is_alive():
                break
        else:
            return None
        self.process.join(timeout=5.0)
        raise PoseProcessError(f"the pose node's process ended before its node was up "
                               f"(exit code {self.process.exitcode})")

    def status(self) -> dict[str, Any]:
        """The node's counters and its process's CPU seconds, now (`node_status`)."""
        with self._lock:
            self._conn.send("status")
            return dict(self._conn.recv())

    def wait_exit(self, timeout: float | None = None) -> int | None:
        """Block until the child ends (or `timeout`); its exit code, None while it runs."""
        if wait([self.process.sentinel], timeout):
            self.process.join(timeout=5.0)  # reap it: that sets `exitcode`
        return self.process.exitcode

    def stop(self, timeout: float = 10.0) -> int | None:
        """End the child: ask, then after `timeout` SIGTERM, then SIGKILL; its exit code."""
        if self.process.is_alive():
            try:
                with self._lock:
                    self._conn.send("stop")
            except (BrokenPipeError, OSError):
                pass
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)
        self._conn.close()
        return self.process.exitcode


def node_status(node: Any) -> dict[str, Any]:
    """A pose node's counters, whether it has its CPF extrinsic, this process's CPU seconds."""
    return {"received": node.received, "published": node.published, "resets": node.resets,
            "drops": dict(node.drop_counts), "input_gaps": node.loss.gaps,
            "input_missing": node.loss.missing,
            "cpf_ready": node._T_device_cpf is not None, "cpu_s": time.process_time()}


def _terminated(signum: int, frame: Any) -> None:
    """SIGTERM: unwind (the node and DDS are shut down in order), exit 128 + the signal."""
    raise SystemExit(128 + signum)


def _child(conn: Connection, args: list[str], overrides: list[tuple[str, Any]],
           program: str) -> None:
    """The child process: build the pose node, spin it, answer the parent (see the module)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _terminated)
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from egoallo_ros.nodes.common import shutdown_quietly, startup_error
    from egoallo_ros.nodes.pose_node import PoseNode

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    executor = SingleThreadedExecutor()
    node = None

    def spin() -> None:
        try:
            executor.spin()
        except ExternalShutdownException:
            pass
        except Exception:  # noqa: B902 - a shutdown between two waits: 'context is not valid'
            if rclpy.ok():  # anything else: a dead executor, so end the process (reported)
                traceback.print_exc()
                os._exit(1)

    spinner = threading.Thread(target=spin, daemon=True, name="egoallo_pose_executor")
    try:
        try:
            node = PoseNode(parameter_overrides=[Parameter(n, value=v) for n, v in overrides])
        except Exception as exc:  # noqa: B902 - see startup_error
            conn.send(("error", startup_error(program, exc)))
            return
        executor.add_node(node)
        spinner.start()
        conn.send(("up", {"name": node.get_name(), "rate_hz": node.rate_hz,
                          "input_topic": node.input_topic}))
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if request != "status":
                break
            conn.send(node_status(node))
    finally:
        shutdown_quietly()
        if spinner.is_alive():
            spinner.join(timeout=5.0)
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        conn.close()
