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

"""The ROS node suite over real DDS on loopback: pose → estimator → outputs, image, bringup.

Everything runs in-process with rclpy (the conftest forces the loopback-only DDS environment and
gives one rclpy Context per test), except the signal tests, which run `egoallo_bringup` as a
subprocess. The denoiser is a random tiny one and the body model a small synthetic SMPL-H-layout
npz, so the suite needs no checkpoint and runs in well under a minute on 2 cores.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import replace
import math
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterator
import xml.etree.ElementTree as ET

import pytest

rclpy = pytest.importorskip("rclpy")
tf2_msgs_msg = pytest.importorskip(
    "tf2_msgs.msg", reason="tf2_msgs not generated: run tools/gen_tf2_msgs.py")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
from geometry_msgs.msg import PoseArray, PoseStamped, TransformStamped  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, JointState  # noqa: E402
from std_msgs.msg import Float64, String  # noqa: E402
import torch  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from egoallo_ros.body import urdf  # noqa: E402
from egoallo_ros.body.joints import JOINT_NAMES, LEFT_WRIST, SMPLH_PARENT_INDICES  # noqa: E402
from egoallo_ros.body.model import BodyModel  # noqa: E402
from egoallo_ros.geometry import numpy_se3  # noqa: E402
from egoallo_ros.geometry import (  # noqa: E402
    pose_to_wxyz_xyz,
    quat_to_matrix,
    se3_compose,
    xyzw_to_wxyz,
)
from egoallo_ros.model.network import EgoDenoiser  # noqa: E402
from egoallo_ros.model.onnx import OnnxDenoiser  # noqa: E402
from egoallo_ros.nodes.common import (  # noqa: E402
    best_effort_qos,
    BURST_QOS,
    DEFAULT_QOS,
    LATCHED_QOS,
    ns_to_stamp,
    ParameterValueError,
    stamp_to_ns,
    stop_spinning,
    TF_STATIC_QOS,
)
from egoallo_ros.nodes.estimator_node import (  # noqa: E402
    default_estimator_factory,
    EstimatorNode,
)
from egoallo_ros.nodes.hand_msgs import hand_to_pose_array  # noqa: E402
from egoallo_ros.nodes.image_node import HandObservation, ImageNode  # noqa: E402
from egoallo_ros.nodes.pose_node import PoseNode, Resampler  # noqa: E402
from egoallo_ros.pipeline.stream import LOW_LATENCY, StreamConfig  # noqa: E402

TFMessage = tf2_msgs_msg.TFMessage
REPO = Path(__file__).resolve().parents[1]
BASE_NS = 1_000 * 1_000_000_000  # stamps start at t = 1000 s
PERIOD_NS = 1e9 / 30.0
XYZ_DEVICE_CPF = [0.01, -0.05, 0.02]
XYZW_DEVICE_CPF = [math.sin(0.2), 0.0, 0.0, math.cos(0.2)]  # 0.4 rad about x


# -- fixtures ---------------------------------------------------------------------------------
def _rest_joints() -> np.ndarray:
    """A plausible SMPL-H rest skeleton (52, 3), +Y up, metres (synthetic, for tests)."""
    body = np.array([
        [0, 0, 0], [0.06, -0.09, -0.01], [-0.06, -0.09, -0.01], [0, 0.11, -0.02],
        [0.10, -0.47, 0.0], [-0.10, -0.47, 0.0], [0, 0.24, 0.0], [0.09, -0.87, -0.04],
        [-0.09, -0.87, -0.04], [0, 0.30, 0.02], [0.12, -0.93, 0.08], [-0.12, -0.93, 0.08],
        [0, 0.51, -0.01], [0.07, 0.42, 0.0], [-0.07, 0.42, 0.0], [0, 0.58, 0.04],
        [0.17, 0.45, -0.01], [-0.17, 0.45, -0.01], [0.43, 0.43, -0.03], [-0.43, 0.43, -0.03],
        [0.68, 0.43, -0.02], [-0.68, 0.43, -0.02]])
    out = [*body]
    for side, wrist in ((1, 20), (-1, 21)):
        for f in range(5):
            base = body[wrist] + np.array([0.08, -0.01, 0.03 - 0.017 * f]) * [side, 1, 1]
            for k in range(3):
                out.append(base + k * np.array([0.028 * side, 0.0, 0.0]))
    return np.array(out)


@pytest.fixture(scope="session")
def body_npz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny SMPL-H-layout body model file: one vertex per joint plus four CPF vertices."""
    J = _rest_joints()
    cpf = J[15] + np.array([[0.03, 0.08, 0.1], [0.03, 0.08, 0.1], [-0.03, 0.08, 0.1],
                            [-0.03, 0.08, 0.1]])
    v = np.concatenate([J, cpf])
    V = len(v)
    shapedirs = np.zeros((V, 3, 16))
    shapedirs[:, :, 0] = 0.05 * v
    J_reg = np.zeros((52, V))
    J_reg[:, :52] = np.eye(52)
    weights = np.zeros((V, 52))
    weights[:52, :52] = np.eye(52)
    weights[52:, 15] = 1.0
    kintree = np.stack([[-1] + [p + 1 for p in SMPLH_PARENT_INDICES], np.arange(52)])
    path = tmp_path_factory.mktemp("body") / "body_model.npz"
    np.savez(path, v_template=v, shapedirs=shapedirs, posedirs=np.zeros((V, 3, 459)),
             J_regressor=J_reg, weights=weights, f=np.array([[0, 1, 2]]),
             kintree_table=kintree, cpf_vertex_ids=np.array([52, 53, 54, 55]))
    return path


class Graph:
    """The nodes as bringup runs them, plus a probe node.

    As in `egoallo_bringup`: the high-rate pose node on a SingleThreadedExecutor thread (rclpy's
    MultiThreadedExecutor loses part of a 1 kHz stream), the estimator and image nodes on a
    MultiThreadedExecutor. The probe (which collects outputs) shares the single-threaded one.
    """

    def __init__(self, context: Any) -> None:
        self.context = context
        self.single = SingleThreadedExecutor(context=context)
        self.multi = MultiThreadedExecutor(num_threads=3, context=context)
        self.probe = Node("test_probe", context=context)
        self.nodes: list[Node] = [self.probe]
        self.single.add_node(self.probe)
        self._threads = [threading.Thread(target=ex.spin, daemon=True)
                         for ex in (self.single, self.multi)]
        for t in self._threads:
            t.start()

    def add(self, node: Node, single: bool = False) -> Node:
        self.nodes.append(node)
        (self.single if single else self.multi).add_node(node)
        return node

    def collect(self, msg_type: Any, topic: str, qos: Any = BURST_QOS) -> list[Any]:
        msgs: list[Any] = []
        self.probe.create_subscription(msg_type, topic, msgs.append, qos)
        return msgs

    def close(self) -> None:
        stop_spinning((self.single, self.multi), self._threads, self.nodes)


@pytest.fixture
def graph(ros_context: Any) -> Iterator[Graph]:
    """A spinning graph for one test."""
    g = Graph(ros_context)
    try:
        yield g
    finally:
        g.close()


def wait_for(pred: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll `pred` until true; fail naming `what` after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def T_world_device(t: float) -> np.ndarray:
    """A walking head: a 1.5 m circle at ~0.75 m/s, a 2 Hz bob, a little pitch."""
    yaw = 0.5 * t
    pitch = 0.1 * math.sin(2.0 * math.pi * 0.5 * t)
    cz, sz, cy, sy = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(pitch / 2), math.sin(
        pitch / 2)
    q = np.array([cz * cy, -sz * sy, cz * sy, sz * cy])  # yaw about z ⊗ pitch about y
    q /= np.linalg.norm(q)
    p = [1.5 * math.cos(yaw), 1.5 * math.sin(yaw), 1.6 + 0.02 * math.sin(2 * math.pi * 2 * t)]
    return np.concatenate([q, p])


def pose_msg(stamp_ns: int, T: np.ndarray, frame: str = "world") -> PoseStamped:
    """A PoseStamped from a wxyz_xyz pose (the test's own boundary conversion)."""
    msg = PoseStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T[4:])
    (msg.pose.orientation.w, msg.pose.orientation.x, msg.pose.orientation.y,
     msg.pose.orientation.z) = (float(v) for v in T[:4])
    return msg


def play(pub: Any, stamps_ns: list[int], extra: dict[int, list[PoseStamped]] | None = None,
         speed: float = 1.0) -> None:
    """Publish the trajectory at its stamps' rate (1 kHz) in real time, plus extra messages."""
    extra = extra or {}
    start, t0 = time.monotonic(), stamps_ns[0]
    for i, s in enumerate(stamps_ns):
        due = start + (s - t0) * 1e-9 / speed
        delay = due - time.monotonic()
        if delay > 0.002:
            time.sleep(delay)
        pub.publish(pose_msg(s, T_world_device((s - BASE_NS) * 1e-9)))
        for bad in extra.get(i, []):
            pub.publish(bad)


def make_pipeline(graph: Graph, body_npz: Path, pose_params: dict[str, Any] | None = None,
                  **estimator: Any) -> tuple[PoseNode, Any]:
    """Pose node (T_device_cpf by parameter) + estimator (random tiny denoiser)."""
    pose_params = {"cpf_source": "parameter", "device_to_cpf_xyz": XYZ_DEVICE_CPF,
                   "device_to_cpf_xyzw": XYZW_DEVICE_CPF, "input_queue_depth": 5000,
                   "input_reliability": "reliable", "diagnostics_period_s": 0.2,
                   **(pose_params or {})}
    pose = graph.add(PoseNode(context=graph.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in pose_params.items()]), single=True)
    # No back-pressure: these tests count windows and idle flushes, which deferred windows
    # would make depend on the machine's load (back-pressure has its own test_live_load.py).
    # Windowed: these tests count hop-16 windows (the low-latency default has its own tests).
    # Eager PyTorch: "auto" would swap to ONNX Runtime mid-test (its own test below).
    # A 3 s idle flush: the tests count one, the end's, and a loaded machine (CI) has stalled
    # a test process for over a second mid-stream.
    params = {"checkpoint": "random:tiny", "backend": "eager", "body_model": str(body_npz),
              "steps": 2, "stream_mode": "windowed", "diagnostics_period_s": 0.2,
              "back_pressure": False, "idle_flush_s": 3.0, **estimator}
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in params.items()]))
    return pose, est


def input_publisher(graph: Graph) -> Any:
    pub = graph.probe.create_publisher(PoseStamped, "/aria/device_pose", QoSProfile(
        depth=5000, reliability=ReliabilityPolicy.RELIABLE))
    wait_for(lambda: pub.get_subscription_count() >= 1, 10, "pose node to subscribe")
    return pub


def diag_values(msgs: list[DiagnosticArray], name_part: str) -> list[dict[str, str]]:
    """Key/value dicts of every status whose name contains `name_part`, in order."""
    return [{kv.key: kv.value for kv in s.values} | {"_message": s.message}
            for m in list(msgs) for s in m.status if name_part in s.name]


# -- pure helpers -----------------------------------------------------------------------------
def test_resampler_grid_interpolation_and_restart() -> None:
    """1 kHz in → exact 30 Hz grid out, linear in between; a long gap restarts the grid."""
    r = Resampler(30.0, int(0.5e9))
    out = []
    for i in range(1001):
        T = np.array([1.0, 0, 0, 0, i * 1e-3, 0, 0])  # x = t
        samples, restarted = r.add(BASE_NS + i * 1_000_000, T)
        assert not restarted
        out += samples
    stamps = [s for s, _ in out]
    assert stamps == [BASE_NS + round(k * 1e9 / 30) for k in range(31)]
    assert np.allclose([T[4] for _, T in out], [(s - BASE_NS) * 1e-9 for s in stamps])
    samples, restarted = r.add(BASE_NS + 2_000_000_000, np.array([1.0, 0, 0, 0, 2, 0, 0]))
    assert restarted and [s for s, _ in samples] == [BASE_NS + 2_000_000_000]


def test_stream_mode_presets_and_explicit_overrides(ros_context: Any) -> None:
    """stream_mode gives the window parameters' defaults; one set explicitly wins."""
    def node(**params: Any) -> EstimatorNode:
        return EstimatorNode(context=ros_context, estimator_factory=lambda n: None,
                             parameter_overrides=[Parameter(k, value=v)
                                                  for k, v in params.items()])

    default, windowed = node(), node(stream_mode="windowed")
    tuned = node(stream_mode="low_latency", lookahead=5, guidance="post",
                 live_skate_weight=60.0, seam_decay=0.9, checkpoint="random:tiny",
                 backend="eager", threads=0)
    try:
        assert default.stream_mode == "low_latency"
        for n, preset in ((default, LOW_LATENCY), (windowed, StreamConfig())):
            assert (n.window, n.hop, n.lookahead, n.steps, n.warm_steps, n.t_restart,
                    n.guidance, n.guidance_iters, n.live_skate_weight, n.seam_decay) == (
                preset.window, preset.hop, preset.lookahead, preset.steps, preset.warm_steps,
                preset.t_restart, preset.guidance, preset.guidance_iters,
                preset.live_skate_weight, preset.seam_decay)
        assert (tuned.window, tuned.hop, tuned.lookahead, tuned.guidance) == (
            LOW_LATENCY.window, LOW_LATENCY.hop, 5, "post")
        built = default_estimator_factory(tuned).config  # what the node would run
        assert built == replace(LOW_LATENCY, lookahead=5, guidance="post",
                                live_skate_weight=60.0, seam_decay=0.9), built
    finally:
        for n in (default, windowed, tuned):
            n.destroy_node()


def test_joint_angles_match_rotations_and_urdf() -> None:
    """JointState angles rebuild the local rotations; the URDF's revolute joints are the names."""
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(5, 51, 4, generator=g, dtype=torch.float64),
                                      dim=-1)
    ang = urdf.xyz_angles(q.numpy())
    assert np.allclose(urdf.matrix_from_xyz_angles(ang), quat_to_matrix(q).numpy(), atol=1e-9)
    offsets = _rest_joints()[1:] - _rest_joints()[[urdf.parent_of(j) for j in range(1, 52)]]
    root = ET.fromstring(urdf.make_urdf("wearer", offsets))
    revolute = [j.get("name") for j in root.iter("joint") if j.get("type") == "revolute"]
    assert revolute == urdf.dof_names("wearer") and len(revolute) == 153
    links = {link.get("name") for link in root.iter("link")}
    assert {"body_wearer", *(f"{n}_wearer" for n in JOINT_NAMES)} <= links
    assert 1.5 < urdf.height_proxy(offsets) < 2.0


# -- the pipeline ---------------------------------------------------------------------------
def test_1khz_head_gives_30hz_joint_states_and_drops_bad_input(graph: Graph,
                                                               body_npz: Path) -> None:
    """1 kHz device poses → 30 Hz CPF → per-frame outputs with matching stamps; bad input counted.

    Also: TF and JointState agree (joint values drive the URDF to the published pose), the head
    pose equals the input CPF pose, the URDF is latched, and window boundaries are continuous.
    """
    pose, est = make_pipeline(graph, body_npz)
    cpf = graph.collect(PoseStamped, "egoallo/cpf_pose")
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    tfs = graph.collect(TFMessage, "/tf")
    heads = graph.collect(PoseStamped, "/humans/bodies/wearer/head_pose")
    markers = graph.collect(MarkerArray, "/humans/bodies/wearer/markers")
    contacts = graph.collect(JointState, "/humans/bodies/wearer/foot_contacts")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    floor_pub = graph.probe.create_publisher(Float64, "/aria/floor_height", LATCHED_QOS)
    floor_pub.publish(Float64(data=0.0))
    pub = input_publisher(graph)

    stamps = [BASE_NS + i * 1_000_000 for i in range(2500)]  # 2.5 s at 1 kHz
    play(pub, stamps[:1200])
    # Bad messages, spaced out (a best-effort burst could lose one, and this checks counts).
    s0 = stamps[1199]
    nan_T = T_world_device(1.2)
    nan_T[5] = float("nan")
    long_T = T_world_device(1.2)
    long_T[:4] *= 1.5
    for bad in (pose_msg(s0 + 100_000, nan_T), pose_msg(s0 + 200_000, long_T),
                pose_msg(s0, T_world_device(1.199)),                     # duplicate
                pose_msg(stamps[1100], T_world_device(1.1)),             # backwards
                pose_msg(s0 + 300_000, T_world_device(1.2), "odom")):    # wrong frame
        time.sleep(0.02)
        pub.publish(bad)
    time.sleep(0.02)
    play(pub, stamps[1200:])

    n_cpf = 75  # grid stamps k = 0..74 lie within 2.499 s
    wait_for(lambda: len(cpf) >= n_cpf, 10, "75 CPF poses")
    # The first pose only anchors; windows every 16 frames, then, with no pose for
    # idle_flush_s, one more window emits the 10 frames short of a hop.
    expected = n_cpf - 1
    wait_for(lambda: len(joints) >= expected, 60, f"{expected} joint states")
    time.sleep(0.3)
    assert est.counts["idle_flushes"] == 1
    cpf_stamps = [stamp_to_ns(m.header.stamp) for m in cpf]
    assert cpf_stamps == [BASE_NS + round(k * PERIOD_NS) for k in range(n_cpf)]
    assert all(m.header.frame_id == "world" for m in cpf)
    # CPF = device ∘ T_device_cpf, interpolated exactly enough at 1 kHz.
    T_dc = pose_to_wxyz_xyz(XYZ_DEVICE_CPF, XYZW_DEVICE_CPF)
    for m, s in zip(cpf[::10], cpf_stamps[::10]):
        want = se3_compose(torch.as_tensor(T_world_device((s - BASE_NS) * 1e-9)),
                           torch.as_tensor(T_dc)).numpy()
        p, o = m.pose.position, m.pose.orientation
        got = pose_to_wxyz_xyz((p.x, p.y, p.z), (o.x, o.y, o.z, o.w))
        assert np.allclose(got[4:], want[4:], atol=1e-3)
        assert abs(abs(np.dot(got[:4], want[:4])) - 1) < 1e-6

    # Joint states: 30 Hz, stamped with the CPF stamps, REP-155 names, finite.
    js_stamps = [stamp_to_ns(m.header.stamp) for m in joints]
    assert len(js_stamps) == expected
    assert js_stamps == cpf_stamps[1:1 + expected]
    assert all(list(m.name) == urdf.dof_names("wearer") for m in joints)
    assert np.all(np.isfinite([m.position for m in joints]))
    assert [stamp_to_ns(m.header.stamp) for m in heads] == js_stamps
    assert [stamp_to_ns(m.header.stamp) for m in contacts] == js_stamps
    assert len(contacts[0].name) == 4 and contacts[0].name[0] == "left_ankle_wearer"

    # The head output is the input CPF pose (the body is aligned to it).
    by_stamp = {stamp_to_ns(m.header.stamp): m for m in cpf}
    for h in heads[::7]:
        c = by_stamp[stamp_to_ns(h.header.stamp)]
        assert abs(h.pose.position.x - c.pose.position.x) < 1e-5
        assert abs(h.pose.position.z - c.pose.position.z) < 1e-5

    # TF: world → body_wearer → every joint, same stamps; joint values = TF rotations.
    body_tfs = [m for m in tfs if any(t.child_frame_id == "body_wearer" for t in m.transforms)]
    assert [stamp_to_ns(m.transforms[0].header.stamp) for m in body_tfs] == js_stamps
    tf0 = {t.child_frame_id: t for t in body_tfs[-1].transforms}
    assert tf0["body_wearer"].header.frame_id == "world"
    assert set(urdf.link_names("wearer")) | {
        f"teleop_{k}_wearer" for k in ("head", "left_wrist", "right_wrist")} == set(tf0)
    assert tf0["left_knee_wearer_rx_link"].header.frame_id == "left_hip_wearer"
    ang = np.asarray(joints[-1].position).reshape(51, 3)
    for j in (4, 16, 20, 30):  # knee, shoulder, wrist, a finger: rx · ry · rz = the rotation
        name = f"{JOINT_NAMES[j]}_wearer"
        R_tf = np.eye(3)
        for link in (f"{name}_rx_link", f"{name}_ry_link", name):
            r = tf0[link].transform.rotation
            R_tf = R_tf @ quat_to_matrix(torch.as_tensor(xyzw_to_wxyz(
                np.array([r.x, r.y, r.z, r.w])))).numpy()
        assert np.allclose(urdf.matrix_from_xyz_angles(ang[j - 1]), R_tf, atol=1e-5)

    # Latched URDF (a late subscriber gets it) with exactly the JointState names.
    urdfs = graph.collect(String, "/humans/bodies/wearer/urdf", LATCHED_QOS)
    wait_for(lambda: len(urdfs) >= 1, 5, "the latched URDF")
    root = ET.fromstring(urdfs[0].data)
    assert [j.get("name") for j in root.iter("joint") if j.get("type") == "revolute"] == list(
        joints[0].name)

    # Bad input: each kind dropped and counted, the stream went on (stamps after them above).
    assert pose.drop_counts["non_finite"] == 1, (pose.drop_counts, pose.received)
    assert pose.drop_counts["non_unit_quaternion"] == 1, (pose.drop_counts, pose.received)
    assert pose.drop_counts["duplicate_stamp"] == 1
    assert pose.drop_counts["stamp_backwards"] == 1
    assert pose.drop_counts["wrong_frame"] == 1
    assert pose.resets == 0 and est.counts["resets"] == 0
    assert (pose.loss.gaps, est.counts["input_gaps"]) == (0, 0)  # reliable: nothing lost
    assert pose.received == len(stamps) + 5  # every pose taken, in batches (input_batch_s)
    wait_for(lambda: any(d.get("dropped") == "5" for d in diag_values(diags, "pose input")),
             5, "the drop counts on /diagnostics")
    d = [d for d in diag_values(diags, "pose input") if d.get("dropped") == "5"][-1]
    assert d["dropped_non_finite"] == "1" and d["dropped_stamp_backwards"] == "1"
    est_diag = diag_values(diags, "estimator")[-1]
    assert {"latency_s", "buffer_fill", "window_time_s_mean", "dropped_queue_full"} <= set(
        est_diag)
    assert est_diag["floor_z"] == "0"

    # Window boundaries are continuous: the step into a new window's first frame is no bigger
    # than the steps inside windows.
    body = {stamp_to_ns(m.markers[0].header.stamp): np.array(
        [[p.x, p.y, p.z] for p in m.markers[0].points]) for m in markers
        if m.markers and m.markers[0].action == Marker.ADD and m.markers[0].ns.endswith("body")}
    seq = [body[s] for s in js_stamps]
    steps = [float(np.max(np.linalg.norm(b - a, axis=-1))) for a, b in zip(seq, seq[1:])]
    first = set(est.window_first_stamps)
    boundary = [st for st, s in zip(steps, js_stamps[1:]) if s in first]
    inside = [st for st, s in zip(steps, js_stamps[1:]) if s not in first]
    assert len(boundary) == -(-expected // 16) - 1
    assert max(boundary) <= 2.0 * max(inside) + 0.01, (boundary, max(inside))


def test_gap_resets_stream_and_clears_markers(graph: Graph, body_npz: Path) -> None:
    """A gap > max_gap_s: one reset in each node, DELETEALL, no frame lost on either side."""
    pose, est = make_pipeline(graph, body_npz)
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    markers = graph.collect(MarkerArray, "/humans/bodies/wearer/markers")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    pub = input_publisher(graph)
    first = [BASE_NS + i * 1_000_000 for i in range(1000)]
    second = [BASE_NS + 2_000_000_000 + i * 1_000_000 for i in range(1000)]
    play(pub, first)
    time.sleep(0.3)
    play(pub, second)
    # 30 poses per segment: the first anchors, 29 frames; the gap flushes the 29 pre-gap
    # frames, the second segment gives one window of 16 and, once idle, the other 13.
    wait_for(lambda: len(joints) >= 29 + 29, 30,
             f"58 joint states ({len(joints)}, {est.counts}, {pose.resets})")
    time.sleep(0.3)
    assert pose.resets == 1 and est.counts["resets"] == 1 and est.counts["idle_flushes"] == 1
    js = [stamp_to_ns(m.header.stamp) for m in joints]
    assert js == ([BASE_NS + round(k * PERIOD_NS) for k in range(1, 30)]
                  + [BASE_NS + 2_000_000_000 + round(k * PERIOD_NS) for k in range(1, 30)])
    deletes = [i for i, m in enumerate(markers) if m.markers[0].action == Marker.DELETEALL]
    assert len(deletes) == 1
    wait_for(lambda: any(d["_message"].startswith("reset") for d in diag_values(
        diags, "estimator")), 5, "a reset diagnostic")
    assert any(d.get("resets") == "1" for d in diag_values(diags, "pose input"))


def test_auto_backend_exports_in_the_background_and_swaps_to_onnx_runtime(
        graph: Graph, body_npz: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """backend auto, no cached export: eager until the child's export is in, then ONNX."""
    monkeypatch.setenv("EGOALLO_CACHE", str(tmp_path))
    pose, est = make_pipeline(graph, body_npz, backend="auto")
    assert isinstance(est.estimator.denoiser, EgoDenoiser) and not est.backend_ready.is_set()
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    wait_for(est.backend_ready.is_set, 300, "the background ONNX export")
    assert isinstance(est.estimator.denoiser, OnnxDenoiser)
    assert list((tmp_path / "onnx").glob("denoiser_*.onnx"))
    play(input_publisher(graph), [BASE_NS + i * 1_000_000 for i in range(1000)])
    wait_for(lambda: len(joints) >= 29, 30, f"29 joint states ({len(joints)}, {est.counts})")
    wait_for(lambda: any(d.get("backend") == "onnx" for d in diag_values(diags, "estimator")),
             5, "backend onnx on /diagnostics")
    # A node started on the cached export runs ONNX Runtime from its first window.
    again = graph.add(EstimatorNode(context=graph.context, node_name="estimator_again",
                                    parameter_overrides=[
                                        Parameter("checkpoint", value="random:tiny"),
                                        Parameter("body_model", value=str(body_npz))]))
    assert isinstance(again.estimator.denoiser, OnnxDenoiser) and again.backend_ready.is_set()


def _export_children(cache_dir: Path) -> list[int]:
    """Pids of live `python -m egoallo_ros.model.onnx` processes writing into cache_dir."""
    pids = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"egoallo_ros.model.onnx" in argv and str(cache_dir).encode() in b" ".join(argv):
            pids.append(int(proc.name))
    return pids


def test_stopping_mid_export_leaves_no_export_process(
        ros_context: Any, body_npz: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """destroy_node while the background ONNX export runs kills the child and stays eager."""
    monkeypatch.setenv("EGOALLO_CACHE", str(tmp_path))
    est = EstimatorNode(context=ros_context, start_worker=False, parameter_overrides=[
        Parameter("checkpoint", value="random:tiny"), Parameter("backend", value="auto"),
        Parameter("body_model", value=str(body_npz))])
    try:
        wait_for(lambda: bool(_export_children(tmp_path)), 60, "the export child")
    finally:
        est.destroy_node()
    assert not _export_children(tmp_path)
    assert est.backend_ready.wait(5)  # final: eager
    assert isinstance(est.estimator.denoiser, EgoDenoiser)
    assert not list((tmp_path / "onnx").glob("denoiser_*.onnx"))


def _hand_extrinsics(body_npz: Path) -> tuple[TFMessage, np.ndarray, np.ndarray]:
    """/tf_static as `aria-to-bag` writes it (the demo recording's values) and a reachable hand.

    Returns the TFMessage, the rest pose's left wrist in the CPF frame and as the RGB camera
    sees it (mean shape, identity rotations: reachable by construction).
    """
    T_device_cpf = pose_to_wxyz_xyz(XYZ_DEVICE_CPF, XYZW_DEVICE_CPF)
    T_device_camera = np.array([0.9433, 0.3278, 0.0384, 0.0337, -0.0046, -0.0117, -0.0049])
    T_device_camera[:4] /= np.linalg.norm(T_device_camera[:4])
    edges = []
    for child, T in (("aria_cpf", T_device_cpf), ("aria_camera_rgb_optical", T_device_camera)):
        t = TransformStamped(child_frame_id=child)
        t.header.frame_id = "aria_device"
        tr, r = t.transform.translation, t.transform.rotation
        tr.x, tr.y, tr.z = (float(v) for v in T[4:])
        r.w, r.x, r.y, r.z = (float(v) for v in T[:4])
        edges.append(t)
    rest = BodyModel.load(body_npz).with_shape(torch.zeros(16)).with_pose(
        torch.tensor([1.0, 0, 0, 0, 0, 0, 0]), torch.tensor([1.0, 0, 0, 0]).repeat(51, 1))
    T_world_wrist = rest.Ts_world_joint[LEFT_WRIST].numpy()
    T_cpf_wrist = numpy_se3.se3_compose(numpy_se3.se3_inverse(rest.T_world_cpf().numpy()),
                                        T_world_wrist)
    T_camera_wrist = numpy_se3.se3_compose(numpy_se3.se3_compose(
        numpy_se3.se3_inverse(T_device_camera), T_device_cpf), T_cpf_wrist)
    return TFMessage(transforms=edges), T_cpf_wrist, T_camera_wrist


def _publish_hand_extrinsics(graph: Graph, body_npz: Path) -> tuple[Any, np.ndarray, np.ndarray]:
    """`_hand_extrinsics` on /tf_static; the probe's left-hand publisher and the two wrists."""
    tf, T_cpf_wrist, T_camera_wrist = _hand_extrinsics(body_npz)
    tf_pub = graph.probe.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
    tf_pub.publish(tf)
    hand_pub = graph.probe.create_publisher(PoseArray, "egoallo/hands/left", BURST_QOS)
    wait_for(lambda: hand_pub.get_subscription_count() and tf_pub.get_subscription_count(),
             10, "estimator hand subscriptions")
    return hand_pub, T_cpf_wrist, T_camera_wrist


def _hand_msg(T_camera_wrist: np.ndarray, k: int) -> PoseArray:
    """The observed left hand at the k-th CPF stamp."""
    msg = hand_to_pose_array(None, np.tile(T_camera_wrist[4:], (21, 1)), T_camera_wrist[:4],
                             np.tile([1.0, 0, 0, 0], (15, 1)))
    msg.header.stamp = ns_to_stamp(BASE_NS + round(k * PERIOD_NS))
    msg.header.frame_id = "aria_camera_rgb_optical"
    return msg


def _publish_hands(hand_pub: Any, T_camera_wrist: np.ndarray, n: int) -> None:
    """The observed left hand at each of the first `n` CPF stamps."""
    for k in range(n):
        hand_pub.publish(_hand_msg(T_camera_wrist, k))
        time.sleep(0.002)


def _wrist_errors(wrists: list[PoseStamped], T_cpf_wrist: np.ndarray) -> list[float]:
    """Published left wrist → the observed one, in metres, per frame."""
    T_device_cpf = pose_to_wxyz_xyz(XYZ_DEVICE_CPF, XYZW_DEVICE_CPF)
    errors = []
    for m in wrists:
        s = stamp_to_ns(m.header.stamp)
        T_world_cpf = numpy_se3.se3_compose(T_world_device((s - BASE_NS) * 1e-9), T_device_cpf)
        target = numpy_se3.se3_compose(T_world_cpf, T_cpf_wrist)[4:]
        p = m.pose.position
        errors.append(float(np.linalg.norm(np.array([p.x, p.y, p.z]) - target)))
    return errors


def test_estimator_guides_the_wrist_with_hand_observations(graph: Graph, body_npz: Path) -> None:
    """Hand PoseArrays + /tf_static extrinsics → the estimator's wrist goes to the observation.

    The observation is the rest pose's left wrist seen from the RGB camera, whose extrinsic
    comes from /tf_static. A malformed message is a counted drop; one from a camera with no
    extrinsic is held until /tf_static gives one (here never).
    """
    pose, est = make_pipeline(graph, body_npz, guidance="post", use_hands=True)
    wrists = graph.collect(PoseStamped, "teleop/left_wrist_pose")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    hand_pub, T_cpf_wrist, T_camera_wrist = _publish_hand_extrinsics(graph, body_npz)
    n_cpf = 60
    _publish_hands(hand_pub, T_camera_wrist, n_cpf)
    bad = hand_to_pose_array(None, np.tile(T_camera_wrist[4:], (20, 1)), T_camera_wrist[:4],
                             None)
    bad.header.frame_id = "aria_camera_rgb_optical"
    unknown = hand_to_pose_array(None, np.tile(T_camera_wrist[4:], (21, 1)),
                                 T_camera_wrist[:4], None)
    unknown.header.frame_id = "some_other_camera"
    hand_pub.publish(bad)
    hand_pub.publish(unknown)
    wait_for(lambda: est.counts["hands_received"] == n_cpf + 2, 10, "the hand observations")

    pub = input_publisher(graph)
    play(pub, [BASE_NS + i * 1_000_000 for i in range(2000)])  # 60 CPF poses
    wait_for(lambda: est.counts["idle_flushes"] == 1, 180, "every frame (the idle flush)")
    wait_for(lambda: len(wrists) >= n_cpf - 1, 10, "the wrists of every frame")
    time.sleep(0.2)
    assert len(wrists) == n_cpf - 1
    c = est.counts
    assert c["hands_dropped_invalid"] == 1 and c["hands_dropped_no_extrinsic"] == 0, c
    assert len(est._hands_waiting) == 1 and est._hands_waiting[0][0] == "some_other_camera"
    assert c["hands_used"] == n_cpf and c["hands_late"] == 0, c
    wait_for(lambda: any(int(d.get("window_hand_frames", 0)) > 0
                         for d in diag_values(diags, "estimator")), 5, "window_hand_frames")
    errors = _wrist_errors(wrists, T_cpf_wrist)
    # Measured: 0.15 m with the observations, 0.37 m when they go to an unknown camera (the
    # random denoiser's priors and the post phase's 20 iterations leave part of the way).
    assert np.mean(errors) < 0.25, errors


@pytest.mark.parametrize("hand_wait_s", [0.0, 5.0])
def test_hand_wait_holds_poses_until_their_hands_are_in(graph: Graph, body_npz: Path,
                                                        hand_wait_s: float) -> None:
    """Hands that come after their poses (a slow detector) guide those frames only if held.

    The hands of all 60 frames are sent once the estimator has every pose (2 s of them):
    held 5 s, no frame is published before its hand is in (none late, every wrist guided);
    not held, the hops already published cannot use theirs, and `hands_late` counts them.
    """
    pose, est = make_pipeline(graph, body_npz, guidance="post", use_hands=True,
                              hand_wait_s=hand_wait_s)
    wrists = graph.collect(PoseStamped, "teleop/left_wrist_pose")
    hand_pub, T_cpf_wrist, T_camera_wrist = _publish_hand_extrinsics(graph, body_npz)
    pub = input_publisher(graph)
    n_cpf = 60
    play(pub, [BASE_NS + i * 1_000_000 for i in range(2000)])
    wait_for(lambda: est.counts["received"] == n_cpf, 30, "every CPF pose")
    if not hand_wait_s:
        wait_for(lambda: est.counts["frames_published"] >= 16, 30, "the first hop")
    _publish_hands(hand_pub, T_camera_wrist, n_cpf)
    wait_for(lambda: est.counts["hands_received"] == n_cpf, 10, "the hand observations")
    wait_for(lambda: est.counts["idle_flushes"] == 1, 180, "every frame (the idle flush)")
    wait_for(lambda: len(wrists) >= n_cpf - 1, 10, "the wrists of every frame")
    time.sleep(0.2)
    c = est.counts
    assert len(wrists) == n_cpf - 1 and c["hands_used"] == n_cpf, c
    if hand_wait_s:
        assert c["hands_late"] == 0, c
        assert np.mean(_wrist_errors(wrists, T_cpf_wrist)) < 0.25
    else:
        assert c["hands_late"] >= 16, c  # at least the first hop went out without its hands


def _holding_estimator(body_npz: Path, ros_context: Any) -> EstimatorNode:
    """An estimator with hands that holds each pose 0.2 s, its worker stopped."""
    return EstimatorNode(context=ros_context, start_worker=False, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            "checkpoint": "random:tiny", "backend": "eager", "body_model": str(body_npz),
            "steps": 2, "stream_mode": "windowed", "guidance": "post", "use_hands": True,
            "hand_wait_s": 0.2, "back_pressure": False, "threads": 0}.items()])


def _queue_held_poses(est: EstimatorNode, body_npz: Path, n: int) -> np.ndarray:
    """Floor, hand extrinsics and `n` CPF poses into `est`'s queue; T_camera_wrist (7,)."""
    tf, _, T_camera_wrist = _hand_extrinsics(body_npz)
    est._on_floor(Float64(data=0.0))
    est._on_tf_static(tf)
    T_device_cpf = pose_to_wxyz_xyz(XYZ_DEVICE_CPF, XYZW_DEVICE_CPF)
    for k in range(n):
        s = BASE_NS + round(k * PERIOD_NS)
        est._on_cpf_pose(pose_msg(s, numpy_se3.se3_compose(
            T_world_device((s - BASE_NS) * 1e-9), T_device_cpf)))
    return T_camera_wrist


def test_held_poses_wait_for_the_hands_queued_behind_them(body_npz: Path,
                                                          ros_context: Any) -> None:
    """A worker behind by more than hand_wait_s still takes a pose's hands before its frame.

    The poses of 2 s and then their hands are queued with the worker stopped (the backlog of a
    loaded machine) until every pose's hold is over; one pass of the worker must still take
    the hands queued behind the poses before it publishes their frames.
    """
    est = _holding_estimator(body_npz, ros_context)
    try:
        n = 40
        T_camera_wrist = _queue_held_poses(est, body_npz, n)
        for k in range(n):
            est._on_hand(_hand_msg(T_camera_wrist, k), "left")
        time.sleep(0.5)  # every pose's hold is over before the worker sees it
        est._work()
        c = est.counts
        assert c["frames_published"] >= 16 and c["hands_late"] == 0, c
        assert c["hands_received"] == n, c
    finally:
        est.destroy_node()


def test_hands_that_come_while_held_poses_are_offered_are_taken_first(
        body_npz: Path, ros_context: Any) -> None:
    """Hands that arrive while the worker offers held poses go in before the next pose.

    40 poses wait past their holds; their hands arrive (through the node's own callback)
    while the worker takes the first held pose, so a worker that offered the other 39 before
    looking at its queue again would publish their frames without their hands.
    """
    est = _holding_estimator(body_npz, ros_context)
    try:
        n = 40
        T_camera_wrist = _queue_held_poses(est, body_npz, n)
        est._work()  # the poses are held, nothing is due yet
        assert len(est._held) == n and est.counts["frames_published"] == 0
        time.sleep(0.3)
        offer = est._offer

        def offer_while_the_hands_come(*args: Any, **kwargs: Any) -> None:
            if est.counts["hands_received"] == 0:
                for k in range(n):
                    est._on_hand(_hand_msg(T_camera_wrist, k), "left")
            offer(*args, **kwargs)

        est._offer = offer_while_the_hands_come  # type: ignore[method-assign]
        est._work()
        est._work()  # the pass the hands' arrival woke the worker for
        c = est.counts
        assert c["hands_used"] == n and not est._held and not est._queue, c
        assert c["hands_late"] == 0, c["hands_late"]
        assert c["frames_published"] >= 16, c
    finally:
        est.destroy_node()


def test_full_queue_drops_oldest_poses_and_hands_but_keeps_latched_inputs(
        ros_context: Any, body_npz: Path) -> None:
    """max_queue bounds the backlog: the oldest pose or hand goes, counted.

    Floor and /tf_static items never do (no worker thread here, so nothing drains).
    """
    est = EstimatorNode(context=ros_context, start_worker=False, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            "checkpoint": "random:tiny", "backend": "eager", "body_model": str(body_npz),
            "max_queue": 4, "stream_mode": "windowed", "guidance": "post",
            "use_hands": True}.items()])
    try:
        est._on_floor(Float64(data=0.0))
        est._on_tf_static(TFMessage(transforms=[TransformStamped(child_frame_id="aria_cpf")]))
        stamps = [BASE_NS + round(k * PERIOD_NS) for k in range(5)]
        for s in stamps:
            est._on_cpf_pose(pose_msg(s, T_world_device(0.0)))
        hand = hand_to_pose_array(None, np.full((21, 3), 0.3), np.array([1.0, 0, 0, 0]), None)
        hand.header.frame_id = "aria_camera_rgb_optical"
        est._on_hand(hand, "left")
        est._on_hand(hand, "left")
        kinds = [k for k, _ in est._queue]
        # 5 poses into 2 free slots: 3 dropped; each hand then pushes out the oldest left.
        assert kinds == ["floor", "tf_static", "hand", "hand"]
        assert est.counts["dropped_queue_full"] == 3 + 2
        assert est.counts["hands_dropped_queue_full"] == 0
        est._on_hand(hand, "left")
        assert [k for k, _ in est._queue] == ["floor", "tf_static", "hand", "hand"]
        assert est.counts["hands_dropped_queue_full"] == 1
    finally:
        est.destroy_node()


# -- hostile input ----------------------------------------------------------------------------
def _moved(T: np.ndarray, **xyz: float) -> np.ndarray:
    """A copy of pose T with some position coordinates replaced."""
    T = T.copy()
    for axis, v in xyz.items():
        T[4 + "xyz".index(axis)] = v
    return T


def test_hostile_poses_are_dropped_and_frames_keep_coming(graph: Graph, body_npz: Path) -> None:
    """Each attack on the pose input is one counted drop, never a reset; no frame is lost.

    x = 1e39 (finite in float64, inf in float32), 1e10 and 1e20 m, a 1 km teleport and a pose
    stamped +3 h, each between two good poses of a 1 kHz walk.
    """
    pose, est = make_pipeline(graph, body_npz)
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    pub = input_publisher(graph)
    stamps = [BASE_NS + i * 1_000_000 for i in range(2000)]

    def attack(i: int, T: np.ndarray, dt_ns: int = 500_000) -> list[PoseStamped]:
        return [pose_msg(stamps[i] + dt_ns, T)]

    good = T_world_device
    play(pub, stamps, extra={
        300: attack(300, _moved(good(0.3), x=1e39)),
        500: attack(500, _moved(good(0.5), y=1e10)),
        700: attack(700, _moved(good(0.7), z=-1e20)),
        900: attack(900, _moved(good(0.9), x=good(0.9)[4] + 1000.0)),
        1200: attack(1200, good(1.2), dt_ns=3 * 3600 * 10**9)})
    n_cpf = 60  # grid stamps k = 0..59 lie within 1.999 s
    wait_for(lambda: len(joints) >= n_cpf - 1, 180,
             f"every frame ({len(joints)}, {est.counts}, {pose.drop_counts})")
    time.sleep(0.3)
    assert pose.drop_counts["implausible_position"] == 3, pose.drop_counts
    assert pose.drop_counts["implausible_speed"] == 1, pose.drop_counts
    assert pose.drop_counts["stamp_step"] == 1, pose.drop_counts
    assert pose.resets == 0 and est.counts["resets"] == 0, (pose.resets, est.counts)
    js = [stamp_to_ns(m.header.stamp) for m in joints]
    assert js == [BASE_NS + round(k * PERIOD_NS) for k in range(1, n_cpf)]
    assert np.all(np.isfinite([m.position for m in joints]))
    wait_for(lambda: any(d.get("dropped") == "5" and d.get("dropped_implausible_position") == "3"
                         for d in diag_values(diags, "pose input")), 5, "drops on /diagnostics")


def test_hostile_cpf_poses_and_floor_never_reach_the_sampler(graph: Graph,
                                                             body_npz: Path) -> None:
    """Attacks straight on the estimator's inputs are counted drops, and no NaN reaches /tf.

    A zero quaternion, x = 1e39 and a NaN on egoallo/cpf_pose; floor = 1e39 and NaN (latched).
    Every frame of the good stream is still published.
    """
    pose, est = make_pipeline(graph, body_npz)
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    tfs = graph.collect(TFMessage, "/tf")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    floor_pub = graph.probe.create_publisher(Float64, "/aria/floor_height", LATCHED_QOS)
    cpf_pub = graph.probe.create_publisher(PoseStamped, "egoallo/cpf_pose", BURST_QOS)
    wait_for(lambda: floor_pub.get_subscription_count() and cpf_pub.get_subscription_count(),
             10, "estimator subscriptions")
    # Depth 1 keeps only the newest sample: send each once the previous one has arrived.
    floor_pub.publish(Float64(data=0.0))
    wait_for(lambda: est._floor_z == 0.0, 60, "the good floor")
    for n, bad in enumerate((1e39, float("nan")), 1):
        floor_pub.publish(Float64(data=bad))
        wait_for(lambda: est.counts["floor_dropped_invalid"] == n, 60, f"floor drop {n}")
    pub = input_publisher(graph)
    stamps = [BASE_NS + i * 1_000_000 for i in range(2000)]
    play(pub, stamps[:1000])
    s = BASE_NS + round(10.5 * PERIOD_NS)
    zero_q = pose_msg(s, T_world_device(0.35))
    zero_q.pose.orientation.w = 0.0
    for bad in (zero_q, pose_msg(s, _moved(T_world_device(0.35), x=1e39)),
                pose_msg(s, _moved(T_world_device(0.35), z=float("nan")))):
        cpf_pub.publish(bad)
    wait_for(lambda: est.counts["dropped_invalid"] == 3, 10, f"the drops ({est.counts})")
    play(pub, stamps[1000:])
    wait_for(lambda: len(joints) >= 59, 180, f"every frame ({len(joints)}, {est.counts})")
    time.sleep(0.3)
    js = [stamp_to_ns(m.header.stamp) for m in joints]
    assert js == [BASE_NS + round(k * PERIOD_NS) for k in range(1, 60)]
    assert est.counts["resets"] == 0 and est.counts["window_errors"] == 0, est.counts
    rot = np.array([[t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
                     t.transform.rotation.w] for m in tfs for t in m.transforms])
    assert len(rot) and np.all(np.isfinite(rot))
    assert np.allclose(np.linalg.norm(rot, axis=1), 1.0, atol=1e-6)
    wait_for(lambda: any(d.get("floor_dropped_invalid") == "2" and d.get("floor_z") == "0"
                         for d in diag_values(diags, "estimator")), 5, "floor on /diagnostics")


def test_clock_stepping_back_restarts_the_stream(graph: Graph, body_npz: Path) -> None:
    """A clock that steps back and stays (`play --loop`, a device reboot) restarts cleanly.

    One reset in each node; the second pass gives all its frames, its first window from the
    stream itself (not from an idle flush).
    """
    pose, est = make_pipeline(graph, body_npz)
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    pub = input_publisher(graph)
    stamps = [BASE_NS + i * 1_000_000 for i in range(1500)]
    grid = [BASE_NS + round(k * PERIOD_NS) for k in range(1, 45)]  # k = 0..44 within 1.499 s
    play(pub, stamps)
    play(pub, stamps)
    wait_for(lambda: len(joints) >= 2 * len(grid), 180,
             f"both passes ({len(joints)}, {est.counts}, {pose.drop_counts})")
    time.sleep(0.3)
    assert [stamp_to_ns(m.header.stamp) for m in joints] == grid + grid
    assert pose.resets == 1 and est.counts["resets"] == 1, (pose.resets, est.counts)
    assert est.counts["idle_flushes"] == 1
    assert list(est.window_first_stamps).count(grid[0]) == 2


@pytest.mark.parametrize("pose_rate", [10.0, 25.0])
def test_rate_mismatch_is_an_error_on_diagnostics(graph: Graph, body_npz: Path,
                                                  pose_rate: float) -> None:
    """A pose node at 10 or 25 Hz into an estimator at 30 Hz: an error, never taken for 30 Hz."""
    pose, est = make_pipeline(graph, body_npz, pose_params={"rate_hz": pose_rate})
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    pub = input_publisher(graph)
    play(pub, [BASE_NS + i * 1_000_000 for i in range(1500)])
    wait_for(lambda: any(f"({pose_rate:.2f} Hz) but rate_hz is 30.0" in d["_message"]
                         for d in diag_values(diags, "estimator")), 10,
             f"the rate error on /diagnostics ({est.rate_error!r})")
    assert not joints and est.counts["windows"] == 0
    assert est.counts["dropped_stamp_step"] > 0


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height, with no real pixel data (a decoding bomb)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def test_image_node_drops_undecodable_images_and_goes_on(graph: Graph) -> None:
    """Empty, garbage, bomb-sized and mis-sized images are counted decode errors.

    The next good image (compressed and raw) is processed.
    """
    import cv2
    from sensor_msgs.msg import Image

    seen: list[tuple[int, ...]] = []

    def detector(rgb: np.ndarray, K: np.ndarray) -> list[HandObservation]:
        seen.append(rgb.shape)
        return []

    node = graph.add(ImageNode(context=graph.context, detector=detector))
    raw = graph.add(ImageNode(context=graph.context, node_name="egoallo_image_raw",
                              detector=detector, parameter_overrides=[
                                  Parameter("image_transport", value="raw"),
                                  Parameter("image_topic", value="/aria/camera_rgb/image")]))
    sensor = best_effort_qos(5)
    img_pub = graph.probe.create_publisher(CompressedImage, "/aria/camera_rgb/image/compressed",
                                           sensor)
    raw_pub = graph.probe.create_publisher(Image, "/aria/camera_rgb/image", sensor)
    info_pub = graph.probe.create_publisher(CameraInfo, "/aria/camera_rgb/camera_info", sensor)
    wait_for(lambda: img_pub.get_subscription_count() and raw_pub.get_subscription_count()
             and info_pub.get_subscription_count() >= 2, 10, "image node subscriptions")
    info = CameraInfo(width=64, height=48, k=[50.0, 0, 32, 0, 50.0, 24, 0, 0, 1])
    wait_for(lambda: info_pub.publish(info) or (node._K is not None and raw._K is not None), 5,
             "the camera info")

    def send(pub: Any, target: ImageNode, msg: Any) -> None:
        n = target.counts["received"]
        for _ in range(10):  # best effort: resend until it arrives (not sooner: a late
            pub.publish(msg)  # first copy on a loaded machine would be counted twice)
            try:
                wait_for(lambda: target.counts["received"] > n, 2.0, "the image")
                break
            except AssertionError:
                continue
        wait_for(lambda: not target._waiting, 5, "the image to be handled")

    jpeg = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))[1].tobytes()
    for data in (b"", b"not an image at all", _png_header(5000, 5000),
                 _png_header(100_000, 100_000)):
        send(img_pub, node, CompressedImage(format="jpeg", data=data))
    send(img_pub, node, CompressedImage(format="jpeg", data=jpeg))
    for bad in (Image(width=64, height=48, encoding="rgb8", step=192, data=b""),
                Image(width=64, height=48, encoding="rgb8", step=192, data=bytes(100)),
                Image(width=64, height=48, encoding="rgb8", step=10, data=bytes(480)),
                Image(width=100_000, height=100_000, encoding="mono8", step=100_000,
                      data=bytes(10))):
        send(raw_pub, raw, bad)
    send(raw_pub, raw, Image(width=64, height=48, encoding="rgb8", step=192,
                             data=bytes(48 * 192)))
    assert node.counts["decode_errors"] == 4 and node.counts["processed"] == 1, node.counts
    assert raw.counts["decode_errors"] == 4 and raw.counts["processed"] == 1, raw.counts
    assert seen == [(48, 64, 3), (48, 64, 3)]


# -- parameters -------------------------------------------------------------------------------
@pytest.mark.parametrize("cls, params, match", [
    (PoseNode, {"input_type": "pose"}, r"'input_type' must be one of \['pose_stamped'"),
    (PoseNode, {"rate_hz": 0.0}, r"'rate_hz' rejected"),
    (PoseNode, {"rate_hz": 30}, r"'rate_hz' rejected.*expected float"),
    (PoseNode, {"device_to_cpf_xyzw": [0.0, 0.0, 0.0, 2.0]}, r"finite unit quaternion"),
    (PoseNode, {"world_frame": "/world"}, r"'world_frame'.*TF frame id"),
    (EstimatorNode, {"teleop_left_wrist_frame": "teleop_head_wearer"},
     r"teleop_\*_frame.*distinct"),
    (EstimatorNode, {"teleop_head_frame": "head_wearer"}, r"teleop_\*_frame.*links of the"),
    (EstimatorNode, {"teleop_head_frame": ""}, r"'teleop_head_frame'.*non-empty"),
    (EstimatorNode, {"body_id": "we-arer"}, r"'body_id'.*letters, digits and underscores"),
    (EstimatorNode, {"hop": 200}, r"'hop' = 200 must not exceed window"),
    (EstimatorNode, {"stream_mode": "fast"}, r"'stream_mode' must be one of \['windowed'"),
    (EstimatorNode, {"lookahead": LOW_LATENCY.window - LOW_LATENCY.hop + 1},
     rf"'lookahead' = {LOW_LATENCY.window - LOW_LATENCY.hop + 1} must not exceed window - hop "
     rf"\({LOW_LATENCY.window - LOW_LATENCY.hop}\)"),
    (EstimatorNode, {"checkpoint": "random:huge"}, r"'checkpoint'.*names no config"),
    (EstimatorNode, {"robot_state_publisher": "rsp node"},
     r"'robot_state_publisher' = 'rsp node' is not a usable node name"),
    (EstimatorNode, {"stream_mode": "windowed", "use_hands": True},
     r"'use_hands'.*needs guidance post, inner or live"),
    (EstimatorNode, {"guidance": "post", "hand_guidance_mode": "no_hands"},
     r"'hand_guidance_mode'.*hamer_wrist.*hamer_reproj2"),
    (ImageNode, {"image_transport": "jpeg"}, r"'image_transport' must be one of"),
    (ImageNode, {"camera_info_topic": ""}, r"'camera_info_topic' = '' must not be empty"),
    (ImageNode, {"image_rate_hz": 1.0, "max_gap_s": 1.5},
     r"'max_gap_s' = 1.5 must exceed 1.5 image periods"),
    (ImageNode, {"image_rate_hz": -1.0}, r"'image_rate_hz' rejected"),
])
def test_bad_parameters_rejected(ros_context: Any, cls: type, params: dict, match: str) -> None:
    """Bad values fail at construction with a message naming the parameter."""
    kwargs: dict[str, Any] = {"estimator_factory": lambda node: None} if (
        cls is EstimatorNode) else {}
    with pytest.raises(ParameterValueError, match=match):
        cls(context=ros_context, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()], **kwargs)


def test_params_file_loads_and_parameters_are_read_only(ros_context: Any) -> None:
    """config/egoallo.yaml matches every node (floats as floats); runtime changes are refused."""
    args = ["--ros-args", "--params-file", str(REPO / "config" / "egoallo.yaml")]
    pose = PoseNode(context=ros_context, cli_args=args)
    est = EstimatorNode(context=ros_context, cli_args=args, estimator_factory=lambda n: None)
    img = ImageNode(context=ros_context, cli_args=args, detector=lambda rgb, K: [])
    assert pose.rate_hz == 30.0 and pose.input_topic == "/aria/device_pose"
    assert est.body_id == "wearer" and est.stream_mode == "low_latency"
    assert (est.guidance, est.window) == (LOW_LATENCY.guidance, LOW_LATENCY.window)
    assert img.image_topic == "/aria/camera_rgb/image/compressed"
    result = pose.set_parameters([Parameter("rate_hz", value=10.0)])[0]
    assert not result.successful and "read-only" in result.reason
    assert img.set_parameters([Parameter("min_score", value=0.8)])[0].successful  # live
    assert img.min_score == 0.8
    assert not img.set_parameters([Parameter("min_score", value=1.5)])[0].successful
    for node in (pose, est, img):
        node.destroy_node()


def test_live_parameters_over_the_parameter_service(graph: Graph, body_npz: Path) -> None:
    """SetParameters over DDS: live ones are checked as at start-up and take effect.

    The rest are refused; `publish_joint_tf: false` leaves only world → body and the teleop
    frames on /tf.
    """
    from rclpy.parameter_client import AsyncParameterClient

    pose, est = make_pipeline(graph, body_npz)
    tfs = graph.collect(TFMessage, "/tf")
    markers = graph.collect(MarkerArray, "/humans/bodies/wearer/markers")
    client = AsyncParameterClient(graph.probe, est.get_fully_qualified_name())
    assert client.wait_for_services(timeout_sec=10.0)

    def set_one(name: str, value: Any) -> Any:
        future = client.set_parameters([Parameter(name, value=value)])
        wait_for(future.done, 10, f"setting {name}")
        return future.result().results[0]

    for name, value, why in (("window", 64, "read-only"),
                             ("guidance", "bogus", "must be one of"),
                             ("teleop_head_frame", "head_wearer", "links of the"),
                             ("teleop_left_wrist_frame", "teleop_right_wrist_wearer",
                              "distinct")):
        result = set_one(name, value)
        assert not result.successful and why in result.reason, (name, result.reason)
    for name, value in (("publish_joint_tf", False), ("publish_markers", False),
                        ("teleop_head_frame", "vr_head"), ("guidance", "post")):
        result = set_one(name, value)
        assert result.successful, (name, result.reason)
    assert est.get_parameter("window").value == 128
    play(input_publisher(graph), [BASE_NS + i * 1_000_000 for i in range(1200)])
    wait_for(lambda: len(tfs) >= 16, 60, "the first window's TF")
    assert {t.child_frame_id for t in tfs[-1].transforms} == {
        "body_wearer", "vr_head", "teleop_left_wrist_wearer", "teleop_right_wrist_wearer"}
    assert markers == [] and est.estimator.config.guidance == "post"

    # human_description_<id> holds the latched URDF; only the node writes it.
    future = client.get_parameters(["human_description_wearer"])
    wait_for(future.done, 10, "human_description_wearer")
    text = future.result().values[0].string_value
    assert ET.fromstring(text).get("name") == "body_wearer"
    result = set_one("human_description_wearer", "<robot/>")
    assert not result.successful and "written by the node" in result.reason


def test_urdf_reaches_a_robot_state_publisher_that_starts_late(graph: Graph,
                                                               body_npz: Path) -> None:
    """TF mode (b): the latched URDF becomes robot_state_publisher's robot_description.

    Sent over that node's parameter service once it is up, here after the URDF was latched.
    robot_state_publisher is C++ (no PyPI wheel): a node of its name declaring its parameter
    stands in, answering with rclpy's own parameter service over DDS.
    """
    pose, est = make_pipeline(graph, body_npz, publish_joint_tf=False,
                              robot_state_publisher="robot_state_publisher")
    urdfs = graph.collect(String, "/humans/bodies/wearer/urdf", LATCHED_QOS)
    diags = graph.collect(DiagnosticArray, "/diagnostics")
    play(input_publisher(graph), [BASE_NS + i * 1_000_000 for i in range(1200)])
    wait_for(lambda: urdfs, 60, "the latched URDF")
    rsp = graph.add(Node("robot_state_publisher", context=graph.context))
    rsp.declare_parameter("robot_description", "")
    wait_for(lambda: rsp.get_parameter("robot_description").value == urdfs[-1].data, 20,
             "the URDF as robot_state_publisher's robot_description")
    assert ET.fromstring(urdfs[-1].data).get("name") == "body_wearer"
    wait_for(lambda: any(d.get("description_sent") == "1"
                         for d in diag_values(diags, "estimator")), 10, "description_sent 1")
    last = diag_values(diags, "estimator")[-1]
    assert last["description_refused"] == "0" and len(urdfs) == 1, last


def test_pose_node_says_once_what_it_waits_for(graph: Graph,
                                               capfd: pytest.CaptureFixture[str]) -> None:
    """No /tf_static yet: poses are counted drops, and one log line names the way out."""
    pose = graph.add(PoseNode(context=graph.context, parameter_overrides=[
        Parameter("input_reliability", value="reliable")]), single=True)
    pub = input_publisher(graph)
    play(pub, [BASE_NS + i * 1_000_000 for i in range(200)])
    wait_for(lambda: pose.drop_counts["waiting_for_tf_static"] == 200, 20, "200 waiting drops")
    assert pose.published == 0
    err = capfd.readouterr().err
    assert err.count("has come on /tf_static yet") == 1, err[-2000:]
    assert "aria_device -> aria_cpf" in err and "cpf_source:=identity" in err
    assert "cpf_source:=parameter" in err and "dropping input pose" not in err


def test_bringup_per_node_overrides_hold_under_a_namespace(ros_context: Any) -> None:
    """`-p egoallo_estimator:body_id:=...` with `-r __ns:=...`: rcl alone would drop it."""
    from egoallo_ros.nodes.bringup import node_overrides

    args = ["egoallo_bringup", "--ros-args", "-r", "__ns:=/alice",
            "-p", "egoallo_estimator:body_id:=alice", "-p", "egoallo_estimator:hop:=8",
            "-p", "egoallo_pose:rate_hz:=30.0", "-p", "world_frame:=map"]
    context = rclpy.Context()
    rclpy.init(args=args, context=context)
    try:
        overrides = node_overrides(args)
        est = EstimatorNode(context=context, estimator_factory=lambda n: None,
                            parameter_overrides=overrides["egoallo_estimator"])
        assert est.get_fully_qualified_name() == "/alice/egoallo_estimator"
        assert (est.body_id, est.hop, est.world_frame) == ("alice", 8, "map")
        assert [p.name for p in overrides["egoallo_pose"]] == ["rate_hz"]
        assert overrides["egoallo_pose"][0].value == 30.0
        est.destroy_node()
    finally:
        context.try_shutdown()


# -- image node -------------------------------------------------------------------------------
def _rgb_publishers(graph: Graph, depth: int) -> tuple[Any, Any]:
    """Compressed RGB frame and CameraInfo publishers, matched by the image node (QoS `depth`)."""
    sensor = best_effort_qos(depth)
    img_pub = graph.probe.create_publisher(CompressedImage, "/aria/camera_rgb/image/compressed",
                                           sensor)
    info_pub = graph.probe.create_publisher(CameraInfo, "/aria/camera_rgb/camera_info", sensor)
    wait_for(lambda: img_pub.get_subscription_count() and info_pub.get_subscription_count(),
             10, "image node subscriptions")
    return img_pub, info_pub


def _publish_camera_info(info_pub: Any) -> None:
    """A 64 × 48 camera's CameraInfo, three times (best effort)."""
    info = CameraInfo(width=64, height=48, k=[50.0, 0, 32, 0, 50.0, 24, 0, 0, 1])
    info.header.frame_id = "camera_rgb_optical"
    for _ in range(3):
        info_pub.publish(info)
        time.sleep(0.05)


def _publish_grey_jpegs(img_pub: Any, n: int) -> list[int]:
    """n grey 64 × 48 JPEG frames, 10 ms apart in stamp and in time; their stamps."""
    import cv2

    jpeg = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))[1].tobytes()
    stamps = [BASE_NS + i * 10_000_000 for i in range(n)]
    for stamp in stamps:
        msg = CompressedImage(format="jpeg", data=jpeg)
        msg.header.stamp = ns_to_stamp(stamp)
        msg.header.frame_id = "camera_rgb_optical"
        img_pub.publish(msg)
        time.sleep(0.01)
    return stamps


def test_image_node_publishes_hands_and_drops_when_busy(graph: Graph) -> None:
    """Compressed images at 100 Hz into a 40 ms detector: newest frames processed, rest counted."""
    def detector(rgb: np.ndarray, K: np.ndarray) -> list[HandObservation]:
        assert rgb.shape == (48, 64, 3) and K[0, 0] == 50.0
        time.sleep(0.04)
        kp = np.array([[0.1 + 0.01 * k, 0.05, 0.4] for k in range(21)])
        return [HandObservation("left", kp + 1.0, np.array([0.0, 1.0, 0.0, 0.0]), 0.9,
                                hand_quats=np.tile([0.0, 0.0, 1.0, 0.0], (15, 1)),
                                fit_keypoints=kp),
                HandObservation("right", kp, np.array([1.0, 0.0, 0.0, 0.0]), 0.1)]

    node = graph.add(ImageNode(context=graph.context, detector=detector))
    left = graph.collect(PoseArray, "egoallo/hands/left")
    right = graph.collect(PoseArray, "egoallo/hands/right")
    hand_markers = graph.collect(MarkerArray, "egoallo/hands/markers")
    img_pub, info_pub = _rgb_publishers(graph, 5)
    _publish_camera_info(info_pub)
    _publish_grey_jpegs(img_pub, 40)
    c = node.counts
    # Handled: nothing in the mailbox, and the image the worker holds is finished (counted).
    wait_for(lambda: c["received"] >= 30 and not node._waiting and c["received"] == (
        c["processed"] + c["dropped_busy"] + c["skipped_no_camera_info"]), 5, "images handled")
    time.sleep(0.1)
    assert c["processed"] >= 3 and c["dropped_busy"] >= 5
    assert c["received"] == c["processed"] + c["dropped_busy"] + c["skipped_no_camera_info"]
    assert len(left) == c["processed"] and not right  # low-score right hand filtered out
    arr = left[-1]
    assert arr.header.frame_id == "camera_rgb_optical" and len(arr.poses) == 21
    o = arr.poses[0].orientation
    assert (o.x, o.y, o.z, o.w) == (1.0, 0.0, 0.0, 0.0)  # wxyz (0, 1, 0, 0) → xyzw
    assert abs(arr.poses[20].position.x - 0.3) < 1e-9  # the fitted keypoints, not the raw
    spheres = [m for m in hand_markers[-1].markers if m.type == Marker.SPHERE_LIST]
    assert abs(max(p.x for p in spheres[0].points) - 0.3) < 1e-9
    # Poses 1..15 carry the fitted hand joint rotations (wxyz (0, 0, 1, 0)), the tips identity.
    assert all((p.orientation.y, p.orientation.w) == (1.0, 0.0) for p in arr.poses[1:16])
    assert all(p.orientation.w == 1.0 for p in arr.poses[16:])
    kinds = {m.type for m in hand_markers[-1].markers}
    assert kinds == {Marker.SPHERE_LIST, Marker.LINE_LIST}


def test_image_node_queue_keeps_every_image_in_order_after_the_camera_info(graph: Graph) -> None:
    """image_queue > 1 (a replay): images before any CameraInfo wait, then all go, oldest first."""
    def detector(rgb: np.ndarray, K: np.ndarray) -> list[HandObservation]:
        time.sleep(0.04)  # slower than the images come
        kp = np.array([[0.1 + 0.01 * k, 0.05, 0.4] for k in range(21)])
        return [HandObservation("left", kp, np.array([1.0, 0.0, 0.0, 0.0]), 0.9)]

    node = graph.add(ImageNode(context=graph.context, detector=detector, parameter_overrides=[
        Parameter("image_queue", value=64)]))
    left = graph.collect(PoseArray, "egoallo/hands/left")
    img_pub, info_pub = _rgb_publishers(graph, 50)
    stamps = _publish_grey_jpegs(img_pub, 20)
    wait_for(lambda: node.counts["received"] == 20, 5, "the images")
    time.sleep(0.1)
    assert node.counts["processed"] == 0 and len(node._waiting) == 20  # no CameraInfo yet
    _publish_camera_info(info_pub)
    wait_for(lambda: len(left) == 20, 10, "every image's hand")
    c = node.counts
    assert c["processed"] == 20 and c["dropped_busy"] == c["skipped_no_camera_info"] == 0, c
    assert [stamp_to_ns(m.header.stamp) for m in left] == stamps


def test_image_node_without_hands_extra_still_runs(ros_context: Any) -> None:
    """No detector and no hands extra: a clear note, frames counted, nothing published."""
    node = ImageNode(context=ros_context)
    try:
        if node.detector is not None:
            pytest.skip("the hands extra is installed here")
        assert "hands extra not installed" in node.detector_note
        node._on_image(CompressedImage())
        node._work()
        assert node.counts["skipped_no_detector"] == 1
    finally:
        node.destroy_node()


# -- bringup ----------------------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_bringup_shuts_down_cleanly_on_signal(body_npz: Path, sig: int) -> None:
    """`egoallo_bringup` (and its pose node process) exits 0, no traceback, on SIGINT/SIGTERM."""
    with running_bringup(body_npz) as (proc, lines):
        time.sleep(0.5)
        proc.send_signal(sig)
        rc = proc.wait(timeout=20)
    out = "".join(lines)
    assert rc == 0, out
    assert "Traceback" not in out, out


def test_bringup_runs_the_pose_node_in_its_own_process(body_npz: Path,
                                                       ros_context: Any) -> None:
    """The pose node is a child process in the same DDS environment; SIGINT ends both, rc 0."""
    with running_bringup(body_npz) as (proc, lines):
        up = re.search(r"egoallo_pose in process (\d+)", "".join(lines))
        assert up, "".join(lines)
        child = int(up.group(1))
        assert child != proc.pid and child in child_pids(proc.pid)
        env = dict(kv.split("=", 1) for kv in Path(f"/proc/{child}/environ").read_bytes()
                   .decode().split("\0") if "=" in kv)
        for key in ("ROS_DOMAIN_ID", "FASTRTPS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION"):
            assert env.get(key) == os.environ.get(key), key
        probe = rclpy.create_node("bringup_probe", context=ros_context)
        try:  # both processes' nodes are on this domain's graph
            wait_for(lambda: {"egoallo_pose", "egoallo_estimator"} <= set(probe.get_node_names()),
                     20, "the bringup's nodes on the graph")
        finally:
            probe.destroy_node()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    out = "".join(lines)
    assert rc == 0 and "Traceback" not in out, out
    assert not Path(f"/proc/{child}").exists(), "the pose node's process outlived the bringup"


def test_bringup_reports_a_pose_process_that_dies(body_npz: Path) -> None:
    """A killed pose node process: one line naming it, and the bringup ends with exit 1."""
    with running_bringup(body_npz) as (proc, lines):
        child = int(re.search(r"egoallo_pose in process (\d+)", "".join(lines)).group(1))
        os.kill(child, signal.SIGKILL)
        rc = proc.wait(timeout=30)
    out = "".join(lines)
    died = [ln for ln in out.splitlines() if "pose node's process" in ln]
    assert rc == 1 and "Traceback" not in out, out
    assert len(died) == 1 and f"pid {child}" in died[0] and "exit code -9" in died[0], out


def child_pids(pid: int) -> set[int]:
    """The processes whose parent is `pid` (from /proc)."""
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


@contextmanager
def running_bringup(body_npz: Path, *params: str
                    ) -> Iterator[tuple[subprocess.Popen, list[str]]]:
    """`egoallo_bringup`, once all its nodes are up: (process, output lines so far).

    A reader thread collects the output lines. On leaving, a bringup still running is killed
    and the reader has taken the rest of its output; one that does not come up is killed.
    """
    cmd, env = _bringup_command(body_npz, *params)
    proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        wait_for(lambda: any("all nodes up" in ln for ln in lines) or proc.poll() is not None,
                 60, "bringup to start")
        assert proc.poll() is None, "".join(lines)
        yield proc, lines
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=5)


def _bringup_command(body_npz: Path, *params: str) -> tuple[list[str], dict[str, str]]:
    """The `egoallo_bringup` command line (tiny random model, identity CPF) and its env."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    cmd = [sys.executable, "-m", "egoallo_ros.nodes.bringup", "--ros-args",
           "--params-file", str(REPO / "config" / "egoallo.yaml"),
           "-p", "egoallo_estimator:checkpoint:=random:tiny",
           "-p", f"egoallo_estimator:body_model:={body_npz}",
           "-p", "egoallo_pose:cpf_source:=identity",
           *(a for p in params for a in ("-p", p))]
    return cmd, env


def _bringup_startup(body_npz: Path, *params: str) -> tuple[int, str]:
    """Run `egoallo_bringup` with the given `-p` overrides until it exits; (code, output)."""
    cmd, env = _bringup_command(body_npz, *params)
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    return proc.returncode, proc.stderr


@pytest.mark.parametrize("params, match", [
    (["egoallo_estimator:rate_hz:=25.0"],
     r"'rate_hz' = 25.0 differs from egoallo_pose's rate_hz = 30.0"),
    (["egoallo_estimator:checkpoint:=/nonexistent/ckpt"], r"FileNotFoundError: .*nonexistent"),
    (["egoallo_pose:max_gap_s:=0.001"], r"egoallo_pose: parameter 'max_gap_s' = 0.001 must be"),
], ids=["rate_mismatch", "missing_checkpoint", "pose_node_parameter"])
def test_bringup_startup_errors_are_one_line(body_npz: Path, params: list[str],
                                             match: str) -> None:
    """What keeps the bringup from starting is one line on stderr and exit 2, no traceback."""
    code, err = _bringup_startup(body_npz, *params)
    lines = [ln for ln in err.splitlines() if ln.startswith("egoallo_bringup:")]
    assert code == 2, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert re.search(match, lines[0]), lines[0]
