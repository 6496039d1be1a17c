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

"""Shared helpers for the egoallo_ros nodes: parameters, QoS, stamps, diagnostics.

Why one module: every node declares its parameters up front with descriptors and rejects bad
values with the same kind of message, and every node uses the same QoS profiles, so that the
topic table in the README is true for all of them.
"""

from __future__ import annotations

import math
import re
import sys
import threading
from typing import Any, Callable, Iterable, Sequence, TypedDict
import weakref

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from egoallo_ros.io.ros_convert import split_ns, stamp_ns

#: Per-frame outputs arrive in bursts of `hop` frames per window: deep enough for a burst of
#: several windows, reliable so a slow subscriber does not lose frames silently.
BURST_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
#: The 30 Hz CPF stream from the pose node to the estimator: every pose is needed (a missing
#: one reads as a gap and resets the buffer), and the estimator's executor may be busy with a
#: window for seconds on a loaded CPU, so the queue holds 30 s of poses.
CPF_STREAM_QOS = QoSProfile(depth=900, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE,
                            history=HistoryPolicy.KEEP_LAST)
#: The TF broadcaster profile (what tf2_ros uses): reliable, volatile, depth 100.
TF_QOS = BURST_QOS
#: tf2_ros' static broadcaster/listener profile: reliable, transient local. Depth 100 on the
#: subscriber side so several static broadcasters are all received.
TF_STATIC_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           history=HistoryPolicy.KEEP_LAST)
#: Latched topics (URDF, floor height, β): a late subscriber gets the last value.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         history=HistoryPolicy.KEEP_LAST)
#: Ordinary outputs (diagnostics, tracked ids).
DEFAULT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


class NodeOptions(TypedDict, total=False):
    """The keyword options of `rclpy.node.Node` (after its name), for a node's **kwargs."""

    context: Context | None
    cli_args: list[str] | None
    namespace: str | None
    use_global_arguments: bool
    enable_rosout: bool
    start_parameter_services: bool
    parameter_overrides: list[Parameter] | None
    allow_undeclared_parameters: bool
    automatically_declare_parameters_from_overrides: bool
    enable_logger_service: bool


def best_effort_qos(depth: int) -> QoSProfile:
    """Best-effort input profile (matches reliable and best-effort publishers alike)."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)


_NAME_TOKEN = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_FRAME_ID = re.compile(r"^[A-Za-z_][A-Za-z0-9_/]*$")


class ParameterValueError(ValueError):
    """A parameter value the node cannot run with; the message names node, parameter, value."""


def declare(node: Node, name: str, default: Any, description: str, *,
            float_range: tuple[float, float] | None = None,
            int_range: tuple[int, int] | None = None,
            choices: Sequence[str] | None = None,
            additional_constraints: str = "", live: bool = False) -> Any:
    """Declare a parameter with a descriptor, and return its (checked) value.

    Read-only unless `live` (then `LiveParameters` checks and applies changes). The
    descriptor's range makes rclpy itself refuse out-of-range values, at start-up and later;
    `choices` and finiteness are checked here (and, for live ones, again on every change by
    `check_value`), so every bad value fails with a message that names the parameter and what
    it accepts.
    """
    constraints = additional_constraints
    if choices is not None:
        constraints = (f"one of {', '.join(choices)}. " + constraints).strip()
    descriptor = ParameterDescriptor(name=name, description=description,
                                     additional_constraints=constraints, read_only=not live)
    if float_range is not None:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(float_range[0]), to_value=float(float_range[1]), step=0.0)]
    if int_range is not None:
        descriptor.integer_range = [IntegerRange(
            from_value=int(int_range[0]), to_value=int(int_range[1]), step=0)]
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except Exception as exc:  # rclpy's Invalid/ParameterType exceptions; add what is accepted
        raise ParameterValueError(
            f"{node.get_name()}: parameter '{name}' rejected: {exc} "
            f"(expected {type(default).__name__}"
            f"{'; ' + constraints if constraints else ''})") from exc
    if choices is not None:
        _choices.setdefault(node, {})[name] = tuple(choices)
    check_value(node, name, value)
    return value


#: `declare`'s choices per node and parameter, for `check_value` on later changes.
_choices: "weakref.WeakKeyDictionary[Node, dict[str, tuple[str, ...]]]" = (
    weakref.WeakKeyDictionary())


def check_value(node: Node, name: str, value: Any) -> None:
    """`declare`'s own checks of one value (its choices, finite floats), for every change."""
    choices = _choices.get(node, {}).get(name)
    if choices is not None and value not in choices:
        raise ParameterValueError(
            f"{node.get_name()}: parameter '{name}' must be one of {list(choices)}, "
            f"got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ParameterValueError(
            f"{node.get_name()}: parameter '{name}' must be finite, got {value!r}")


class LiveParameters:
    """Changes of a node's live parameters, checked as at start-up, then applied.

    Why here: every node validates its parameters once at construction; the few that are safe
    to change while it runs (declared with `live=True`) must pass the same checks on every
    `ros2 param set`, or a typo would reach a running node. The others are read-only and rclpy
    rejects them ("Trying to set a read-only parameter"). `check(values)` gets every live
    value, the changed ones new, and raises `ParameterValueError` (its message becomes the
    rejection reason); `apply(changed)` runs once the values are set. Parameters the node
    writes itself (`set_internal`) are refused to everyone else.
    """

    def __init__(self, node: Node, names: Sequence[str],
                 check: Callable[[dict[str, Any]], None],
                 apply: Callable[[dict[str, Any]], None]) -> None:
        """Register the callbacks on `node` for the live parameters `names`."""
        self._node, self._names, self._check, self._apply = node, tuple(names), check, apply
        self._owned: set[str] = set()
        self._internal = threading.local()
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)

    def _is_internal(self) -> bool:
        return bool(getattr(self._internal, "active", False))

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        if self._is_internal():
            return SetParametersResult(successful=True)
        changed = {p.name: p.value for p in params}
        owned = sorted(set(changed) & self._owned)
        if owned:
            return SetParametersResult(successful=False, reason=(
                f"{self._node.get_name()}: {', '.join(owned)} is written by the node itself "
                "(read-only)"))
        live = {n: v for n, v in changed.items() if n in self._names}
        values = {n: self._node.get_parameter(n).value for n in self._names} | live
        try:
            for name, value in live.items():
                check_value(self._node, name, value)
            self._check(values)
        except ParameterValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_post_set(self, params: list[Parameter]) -> None:
        live = {p.name: p.value for p in params if p.name in self._names}
        if live and not self._is_internal():
            self._apply(live)

    def set_internal(self, name: str, value: Any, description: str) -> None:
        """Declare or set a parameter the node writes itself (refused to everyone else)."""
        self._owned.add(name)
        self._internal.active = True
        try:
            if not self._node.has_parameter(name):
                declare(self._node, name, value, description, live=True)
                return
            result = self._node.set_parameters([Parameter(name, value=value)])[0]
        finally:
            self._internal.active = False
        if not result.successful:
            raise ParameterValueError(f"{self._node.get_name()}: cannot set {name}: "
                                      f"{result.reason}")


def declare_plausibility(node: Node, subject: str, resync_default: int
                         ) -> tuple[float, float, int]:
    """Declare the pose plausibility limits the pose and estimator nodes share.

    Returns (max |coordinate| in m, max speed in m/s, poses that confirm a break): one name,
    range and meaning in either node. `subject` names what the position limit checks
    ("poses", "CPF poses and floor heights").
    """
    max_abs_position_m: float = declare(
        node, "max_abs_position_m", 1e4,
        f"Drop {subject} with a coordinate beyond this (m): no head is 10 km from the origin, "
        "and larger values lose precision in float32.", float_range=(1.0, 1e7))
    max_speed_mps: float = declare(
        node, "max_speed_mps", 20.0,
        "Drop poses that would move the head faster than this (m/s) since the last one "
        "(a teleport), unless resync_poses consistent poses confirm the new place.",
        float_range=(0.1, 1e5))
    resync_poses: int = declare(
        node, "resync_poses", resync_default,
        "Consistent poses that confirm a break in time or place (clock reset, loop, gap, "
        "relocalisation) before the stream restarts on them; a lone outlier is dropped.",
        int_range=(1, 1000))
    return max_abs_position_m, max_speed_mps, resync_poses


def reject(node: Node, name: str, value: Any, why: str) -> None:
    """Raise the project's parameter error for `name` (for cross-parameter checks)."""
    raise ParameterValueError(f"{node.get_name()}: parameter '{name}' = {value!r} {why}")


def check_name_token(node: Node, name: str, value: str) -> str:
    """Ids used inside ROS names and frame ids: letters, digits, underscores, letter first."""
    if not _NAME_TOKEN.match(value):
        reject(node, name, value, "must be non-empty, start with a letter and contain only "
               "letters, digits and underscores (it is used in topic and frame names)")
    return value


def check_frame_id(node: Node, name: str, value: str) -> str:
    """A TF frame id: non-empty, no leading slash (tf2 rejects it), no spaces."""
    if not _FRAME_ID.match(value) or value.startswith("/"):
        reject(node, name, value, "must be a non-empty TF frame id (letters, digits, '_', '/', "
               "no leading '/')")
    return value


def ns_to_stamp(stamp_ns: int) -> Time:
    """rclpy builtin_interfaces/Time from integer nanoseconds (`ros_convert.split_ns`)."""
    sec, nanosec = split_ns(stamp_ns)
    return Time(sec=sec, nanosec=nanosec)


#: Integer nanoseconds of an rclpy builtin_interfaces/Time (`ros_convert.stamp_ns`).
stamp_to_ns: Callable[[Any], int] = stamp_ns


def diagnostic_status(name: str, hardware_id: str, level: int, message: str,
                      values: Iterable[tuple[str, Any]]) -> DiagnosticStatus:
    """A DiagnosticStatus whose values are stringified key/value pairs."""
    return DiagnosticStatus(
        level=bytes([level]) if isinstance(level, int) else level, name=name,
        message=message, hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=_fmt(v)) for k, v in values])


def diagnostic_array(node: Node, *statuses: DiagnosticStatus) -> DiagnosticArray:
    """A DiagnosticArray stamped with the node's clock."""
    msg = DiagnosticArray(status=list(statuses))
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def startup_error(program: str, exc: BaseException) -> str:
    """The one line a program prints when it cannot start (no traceback: it is not a crash).

    Why every exception type: what fails at startup is input (a parameter, a missing or
    corrupt checkpoint or body model, a bad topic name), and the user needs its message only.
    """
    what = "" if isinstance(exc, ParameterValueError) else f"{type(exc).__name__}: "
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{program}: cannot start: {what}{text}"


def shutdown_quietly() -> None:
    """Shut rclpy down unless a signal handler already did (it may race us: rcl then raises)."""
    try:
        rclpy.try_shutdown()
    except RuntimeError:  # rclpy's RCLError "rcl_shutdown already called"
        pass


def stop_spinning(executors: Iterable[Executor], threads: Iterable[threading.Thread],
                  nodes: Iterable[Node], timeout_s: float | None = 5.0) -> None:
    """Shut the executors down, wait for the threads that spin them, then destroy `nodes`.

    In that order: a node destroyed while an executor still spins it in another thread fails
    that executor's wait set ('NoneType' has no attribute 'handle', seen on a loaded machine).
    """
    for executor in executors:
        executor.shutdown(timeout_sec=timeout_s)
    for thread in threads:
        if thread.is_alive():
            thread.join(timeout=timeout_s)
    for node in nodes:
        node.destroy_node()


def spin_alone(make_node: Callable[[], Node], make_executor: Callable[[], Executor],
               args: list[str] | None = None) -> None:
    """Run one node until SIGINT/SIGTERM and shut down cleanly (the nodes' console scripts).

    A node that cannot be built exits 2 with one line (`startup_error`). A signal that lands
    between two waits makes rcl raise "context is not valid"; once rclpy is shut down that is a
    clean exit too.
    """
    rclpy.init(args=args)
    node = None
    executor = make_executor()
    code = 0
    try:
        try:
            node = make_node()
        except Exception as exc:  # noqa: B902 - see startup_error
            print(startup_error(sys.argv[0].rsplit("/", 1)[-1], exc), file=sys.stderr)
            code = 2
        else:
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: B902 - see the docstring
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        shutdown_quietly()
    if code:
        sys.exit(code)
