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

"""Pose node: device (or CPF) poses in, a clean 30 Hz CPF pose stream out.

Why a separate node: the estimator needs an evenly spaced, gap-free CPF stream; real inputs come
at any rate (Aria closed-loop poses at 1 kHz, a VIO at 10–200 Hz), sometimes with NaNs, repeats or
reordering, and a broken or hostile publisher can send anything. This node owns all of that: it
validates each message (dropping and counting non-finite values, non-unit quaternions, positions
beyond `max_abs_position_m`, wrong frames), passes the rest through a `ContinuityGate` (a lone
outlier stamp or teleport is dropped, never adopted; a break that `resync_poses` consistent poses
confirm — a device reboot, `play --loop`, a gap, a relocalisation — restarts the stream), applies
`T_device_cpf` (from `/tf_static` or a parameter), and resamples to `rate_hz` on a grid anchored
at the first good stamp (slerp for rotation, lerp for position, of the *device* pose, then the
rigid CPF offset). A restart (a reset diagnostic) starts a new grid; gaps up to `max_gap_s` are
bridged by interpolation, so the output has either exact grid spacing or a step other than one
period, which is how the estimator recognises a reset.

Input lost on the way (DDS drops best-effort samples before any callback sees them) is
counted from the stamps the continuity gate accepts (`GapCounter`): a step longer than 1.5× the
median of the recent steps and no longer than `max_gap_s` is a gap of `round(step / median) − 1`
missing poses (`input_gaps`, `input_missing` on /diagnostics); longer breaks restart the stream.

Input is taken in batches (`input_batch_s`): after a pose, the node waits that long and then
takes every pose queued behind it at once. rclpy's executor costs about 0.2 ms per wake-up, so
a 1 kHz stream taken one pose at a time kept a fifth of a core busy on this project's 2-core
machines before the node did anything with it; batches of ~3 poses cost a little over half
that, and a few milliseconds are nothing against the 33 ms output period.

Output: `egoallo/cpf_pose` (geometry_msgs/PoseStamped in `world_frame`, reliable, depth 900).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import threading
import time
from typing import Callable, Unpack

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Pose, PoseStamped, TransformStamped
from nav_msgs.msg import Odometry
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy

from egoallo_ros.geometry import pose_to_wxyz_xyz, wxyz_xyz_to_pose
from egoallo_ros.geometry.numpy_se3 import quat_slerp, se3_compose, se3_inverse
from egoallo_ros.nodes.common import (
    best_effort_qos,
    check_frame_id,
    CPF_STREAM_QOS,
    declare,
    declare_plausibility,
    DEFAULT_QOS,
    diagnostic_array,
    diagnostic_status,
    NodeOptions,
    ns_to_stamp,
    reject,
    spin_alone,
    stamp_to_ns,
    TF_STATIC_QOS,
)
from egoallo_ros.pipeline.stream import ContinuityGate, GapCounter

try:  # generated into the venv by tools/gen_tf2_msgs.py; part of every real ROS install
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - only without tf2_msgs
    TFMessage = None

INPUT_TYPES = {"pose_stamped": PoseStamped, "transform_stamped": TransformStamped,
               "odometry": Odometry}
CPF_SOURCES = ("tf_static", "parameter", "identity")
DROP_REASONS = ("non_finite", "implausible_position", "non_unit_quaternion", "stamp_backwards",
                "duplicate_stamp", "stamp_step", "implausible_speed", "wrong_frame",
                "waiting_for_tf_static")


@dataclass
class Resampler:
    """Resample a pose stream onto a fixed-rate grid; pure Python, so it is testable alone.

    `add` takes strictly increasing stamps (the node filters the rest) and returns the grid
    samples that became computable, plus whether the grid restarted (gap > max_gap_ns).
    """

    rate_hz: float
    max_gap_ns: int
    _anchor: int | None = None
    _k: int = 0
    _prev: tuple[int, np.ndarray] | None = field(default=None, repr=False)

    def grid(self, k: int) -> int:
        """Stamp (ns) of grid sample k."""
        assert self._anchor is not None
        return self._anchor + round(k * 1e9 / self.rate_hz)

    def reset(self) -> None:
        """Forget the grid and the last sample."""
        self._anchor, self._k, self._prev = None, 0, None

    def add(self, stamp_ns: int, T: np.ndarray) -> tuple[list[tuple[int, np.ndarray]], bool]:
        """Grid samples (stamp_ns, T (7,)) up to `stamp_ns`, and whether the grid restarted."""
        restarted = False
        if self._prev is not None and stamp_ns - self._prev[0] > self.max_gap_ns:
            self.reset()
            restarted = True
        if self._prev is None:
            self._anchor, self._k, self._prev = stamp_ns, 1, (stamp_ns, T)
            return [(stamp_ns, T)], restarted
        s0, T0 = self._prev
        out: list[tuple[int, np.ndarray]] = []
        while self.grid(self._k) <= stamp_ns:
            g = self.grid(self._k)
            alpha = (g - s0) / (stamp_ns - s0)
            out.append((g, interpolate(T0, T, alpha)))
            self._k += 1
        self._prev = (stamp_ns, T)
        return out, restarted


def interpolate(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """wxyz_xyz pose at fraction alpha between T0 and T1 (slerp + lerp)."""
    if alpha <= 0.0:
        return T0
    if alpha >= 1.0:
        return T1
    q = quat_slerp(T0[:4], T1[:4], np.float64(alpha))
    return np.concatenate([q, (1.0 - alpha) * T0[4:] + alpha * T1[4:]])


class PoseNode(Node):
    """Validate, transform to CPF and resample head poses for the estimator."""

    def __init__(self, *, node_name: str = "egoallo_pose",
                 on_cpf_pose: Callable[[int, np.ndarray], None] | None = None,
                 **kwargs: Unpack[NodeOptions]) -> None:
        """Declare and check every parameter, then wire the input and outputs.

        `on_cpf_pose(stamp_ns, T_world_cpf)` is an optional in-process hook (tests, tools); the
        estimator itself always subscribes to the topic, so the graph is the same in bringup
        and under launch.
        """
        super().__init__(node_name, **kwargs)
        self.input_type: str = declare(
            self, "input_type", "pose_stamped", "Message type of the input pose topic.",
            choices=tuple(INPUT_TYPES))
        self.input_topic: str = declare(
            self, "input_topic", "/aria/device_pose", "Device (or CPF) pose input topic.")
        self.input_queue_depth: int = declare(
            self, "input_queue_depth", 1000,
            "Input queue depth (1 kHz input: 1 s of poses, to ride out diffusion windows).",
            int_range=(1, 100000))
        self.input_batch_s: float = declare(
            self, "input_batch_s", 0.003,
            "After a pose, wait this long and take every pose queued by then at once (0: one "
            "per executor wake-up, which costs ~0.2 ms each at 1 kHz).",
            float_range=(0.0, 0.02))
        self.input_reliability: str = declare(
            self, "input_reliability", "best_effort",
            "Input QoS reliability: best_effort matches every publisher (a lost pose is "
            "interpolated over); reliable loses none but needs reliable publishers.",
            choices=("best_effort", "reliable"))
        self.world_frame: str = check_frame_id(self, "world_frame", declare(
            self, "world_frame", "world",
            "Frame the input poses are in (REP-105 world/map); other frame ids are dropped. "
            "Also the output frame."))
        self.cpf_source: str = declare(
            self, "cpf_source", "tf_static",
            "Where T_device_cpf comes from: /tf_static (device_frame -> cpf_frame), the "
            "device_to_cpf_* parameters, or identity (the input already is the CPF pose).",
            choices=CPF_SOURCES)
        self.device_frame: str = check_frame_id(self, "device_frame", declare(
            self, "device_frame", "aria_device", "Device frame in /tf_static (parent)."))
        self.cpf_frame: str = check_frame_id(self, "cpf_frame", declare(
            self, "cpf_frame", "aria_cpf", "CPF frame in /tf_static (child)."))
        xyz = declare(self, "device_to_cpf_xyz", [0.0, 0.0, 0.0],
                      "T_device_cpf translation x, y, z (m), with cpf_source = parameter.")
        xyzw = declare(self, "device_to_cpf_xyzw", [0.0, 0.0, 0.0, 1.0],
                       "T_device_cpf rotation as ROS x, y, z, w, with cpf_source = parameter.")
        self.rate_hz: float = declare(self, "rate_hz", 30.0, "Output (resampling) rate, Hz.",
                                      float_range=(1.0, 1000.0))
        self.max_gap_s: float = declare(
            self, "max_gap_s", 0.5,
            "An input gap longer than this resets the stream (diagnostic, estimator reset); "
            "shorter gaps are interpolated.", float_range=(0.001, 60.0))
        self.quat_tolerance: float = declare(
            self, "quat_tolerance", 0.01,
            "Drop poses whose quaternion norm differs from 1 by more than this.",
            float_range=(1e-9, 0.5))
        self.max_abs_position_m, self.max_speed_mps, self.resync_poses = declare_plausibility(
            self, "poses", resync_default=5)
        self.diagnostics_period_s: float = declare(
            self, "diagnostics_period_s", 1.0, "Period of /diagnostics, s.",
            float_range=(0.01, 3600.0))
        if len(xyz) != 3:
            reject(self, "device_to_cpf_xyz", list(xyz), "must have 3 elements")
        if len(xyzw) != 4:
            reject(self, "device_to_cpf_xyzw", list(xyzw), "must have 4 elements (x, y, z, w)")
        T_param = pose_to_wxyz_xyz(tuple(xyz), tuple(xyzw))
        if not np.all(np.isfinite(T_param)) or abs(np.linalg.norm(T_param[:4]) - 1.0) > 1e-3:
            reject(self, "device_to_cpf_xyzw", list(xyzw), "must be a finite unit quaternion")
        if 1.0 / self.rate_hz > self.max_gap_s:
            reject(self, "max_gap_s", self.max_gap_s,
                   f"must be at least one output period (1/rate_hz = {1.0 / self.rate_hz} s)")

        self._T_device_cpf: np.ndarray | None = {
            "parameter": T_param / np.r_[np.linalg.norm(T_param[:4]), 1, 1, 1, 1, 1, 1],
            "identity": np.array([1.0, 0, 0, 0, 0, 0, 0]),
            "tf_static": None}[self.cpf_source]
        self._on_cpf_pose = on_cpf_pose
        self._lock = threading.Lock()
        self._resampler = Resampler(self.rate_hz, int(round(self.max_gap_s * 1e9)))
        self._gate = ContinuityGate(1, int(round(self.max_gap_s * 1e9)), self.max_speed_mps,
                                    self.resync_poses)
        self.drop_counts: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        #: Poses lost before they reached the node (gaps in the stamps).
        self.loss = GapCounter(int(round(self.max_gap_s * 1e9)))
        self.received = 0
        self.published = 0
        self.resets = 0
        self._last_reset_gap_s = 0.0

        self._group = MutuallyExclusiveCallbackGroup()
        self.cpf_pub = self.create_publisher(PoseStamped, "egoallo/cpf_pose", CPF_STREAM_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
        input_qos = best_effort_qos(self.input_queue_depth)
        if self.input_reliability == "reliable":
            input_qos.reliability = ReliabilityPolicy.RELIABLE
        self._input = self.create_subscription(
            INPUT_TYPES[self.input_type], self.input_topic, self._on_input_batch, input_qos,
            callback_group=self._group)
        if self.cpf_source == "tf_static":
            if TFMessage is None:
                reject(self, "cpf_source", "tf_static", "needs tf2_msgs, which is not importable "
                       "(run tools/gen_tf2_msgs.py, or set cpf_source:=parameter)")
            self.create_subscription(TFMessage, "/tf_static", self._on_tf_static, TF_STATIC_QOS,
                                     callback_group=self._group)
        self.create_timer(self.diagnostics_period_s, self.publish_diagnostics,
                          callback_group=self._group)
        self.get_logger().info(
            f"{self.input_type} on {self.input_topic} -> egoallo/cpf_pose at {self.rate_hz} Hz "
            f"(T_device_cpf from {self.cpf_source})")

    # -- input -------------------------------------------------------------------------------
    def _on_tf_static(self, msg: "TFMessage") -> None:
        """Take T_device_cpf from the first matching static transform (either direction)."""
        for t in msg.transforms:
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            tr, r = t.transform.translation, t.transform.rotation
            T = pose_to_wxyz_xyz((tr.x, tr.y, tr.z), (r.x, r.y, r.z, r.w))
            if (parent, child) == (self.device_frame, self.cpf_frame):
                pass
            elif (parent, child) == (self.cpf_frame, self.device_frame):
                T = se3_inverse(np.asarray(T, dtype=np.float64))
            else:
                continue
            if self._T_device_cpf is None:
                self.get_logger().info(f"T_device_cpf from /tf_static: {T.round(4).tolist()}")
            self._T_device_cpf = T
            return

    def _extract(self, msg: PoseStamped | TransformStamped | Odometry
                 ) -> tuple[int, str, np.ndarray]:
        if isinstance(msg, TransformStamped):
            tr, r = msg.transform.translation, msg.transform.rotation
            p = (tr.x, tr.y, tr.z)
        else:
            pose: Pose = msg.pose.pose if isinstance(msg, Odometry) else msg.pose
            p = (pose.position.x, pose.position.y, pose.position.z)
            r = pose.orientation
        T = pose_to_wxyz_xyz(p, (r.x, r.y, r.z, r.w))
        return stamp_to_ns(msg.header.stamp), msg.header.frame_id.lstrip("/"), T

    def waiting_message(self) -> str:
        """What the node says once when poses arrive before T_device_cpf: what, and the way out."""
        return (f"poses arrive on {self.input_topic} but no static transform {self.device_frame}"
                f" -> {self.cpf_frame} has come on /tf_static yet: dropping them until it does "
                "(a bag from `egoallo aria-to-bag` carries it). Without such a transform, start "
                "with -p cpf_source:=identity (the input already is the CPF) or "
                "-p cpf_source:=parameter with device_to_cpf_xyz / device_to_cpf_xyzw")

    def _drop(self, reason: str) -> None:
        self.drop_counts[reason] += 1
        self.get_logger().warn(f"dropping input pose: {reason}", throttle_duration_sec=2.0)

    def _on_input_batch(self, msg: PoseStamped | TransformStamped | Odometry) -> None:
        """Take `msg`, then after `input_batch_s` every pose queued behind it (the module).

        At most a queue's depth per batch: a publisher faster than the node cannot keep it
        here and starve its timer and `/tf_static`.
        """
        self._on_input(msg)
        if self.input_batch_s <= 0.0:
            return
        time.sleep(self.input_batch_s)
        sub = self._input
        with sub.handle:
            for _ in range(self.input_queue_depth):
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is None:
                    return
                self._on_input(taken[0])

    def _on_input(self, msg: PoseStamped | TransformStamped | Odometry) -> None:
        """Validate one pose; feed the resampler; publish the grid samples it yields."""
        self.received += 1
        stamp, frame, T = self._extract(msg)
        if not np.all(np.isfinite(T)):
            return self._drop("non_finite")
        if float(np.max(np.abs(T[4:]))) > self.max_abs_position_m:
            return self._drop("implausible_position")
        norm = float(np.linalg.norm(T[:4]))
        if abs(norm - 1.0) > self.quat_tolerance:
            return self._drop("non_unit_quaternion")
        if frame and frame != self.world_frame:
            return self._drop("wrong_frame")
        if self._T_device_cpf is None:
            if not self.drop_counts["waiting_for_tf_static"]:  # once; then only counted
                self.get_logger().warn(self.waiting_message())
            self.drop_counts["waiting_for_tf_static"] += 1
            return None
        T = T.copy()
        T[:4] /= norm
        last = self._gate.last_stamp
        result = self._gate.offer(stamp, T)
        for why in result.dropped:
            self._drop(why)
        if result.restart:
            assert last is not None  # a restart breaks away from an accepted pose
            self._resampler.reset()
            self.loss.reset()
            self.resets += 1
            self._last_reset_gap_s = (result.accepted[0][0] - last) * 1e-9
            self.get_logger().warn(
                f"stream break confirmed by {len(result.accepted)} poses (stamp step "
                f"{self._last_reset_gap_s:.3f} s, max_gap_s = {self.max_gap_s}): restarting")
            self.publish_diagnostics()
        for s, T_s in result.accepted:
            self.loss.add(s)
            self._publish(self._resampler.add(s, T_s)[0])
        return None

    def _publish(self, samples: list[tuple[int, np.ndarray]]) -> None:
        """Publish resampled device poses as CPF poses."""
        if not samples:
            return
        T_dev = np.stack([s[1] for s in samples]).astype(np.float64)
        T_cpf = se3_compose(T_dev, np.asarray(self._T_device_cpf, dtype=np.float64)[None])
        for (g, _), T_world_cpf in zip(samples, T_cpf):
            out = PoseStamped()
            out.header.stamp = ns_to_stamp(g)
            out.header.frame_id = self.world_frame
            (out.pose.position.x, out.pose.position.y, out.pose.position.z), (
                out.pose.orientation.x, out.pose.orientation.y, out.pose.orientation.z,
                out.pose.orientation.w) = wxyz_xyz_to_pose(T_world_cpf)
            self.cpf_pub.publish(out)
            self.published += 1
            if self._on_cpf_pose is not None:
                self._on_cpf_pose(g, T_world_cpf)

    # -- diagnostics -------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        """Publish drop counts, resets and rates on /diagnostics."""
        dropped = sum(self.drop_counts.values())
        if self._T_device_cpf is None:
            level, text = DiagnosticStatus.WARN, (
                f"waiting for {self.device_frame} -> {self.cpf_frame} on /tf_static")
        elif dropped:
            level, text = DiagnosticStatus.WARN, f"{dropped} input poses dropped"
        else:
            level, text = DiagnosticStatus.OK, "ok"
        status = diagnostic_status(
            f"{self.get_name()}: pose input", self.input_topic, level, text,
            [("received", self.received), ("published", self.published),
             ("dropped", dropped), *((f"dropped_{k}", v) for k, v in self.drop_counts.items()),
             ("resets", self.resets), ("last_reset_gap_s", self._last_reset_gap_s),
             ("input_gaps", self.loss.gaps), ("input_missing", self.loss.missing),
             ("held_for_resync", self._gate.held),
             ("rate_hz", self.rate_hz)])
        self.diag_pub.publish(diagnostic_array(self, status))


def main(args: list[str] | None = None) -> None:
    """Run the pose node alone (console script `pose_node`)."""
    spin_alone(PoseNode, SingleThreadedExecutor, args)


if __name__ == "__main__":
    main()
