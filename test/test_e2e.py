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

"""End to end: the demo bag → player → pose node → estimator → recorder, over loopback DDS.

The real nodes run in-process (`egoallo_ros.nodes.replay.run_replay`, what `make demo` runs)
with the conftest's loopback-only DDS environment; the recorder takes the raw CDR off DDS and
writes it with rosbags as it arrives, and every assertion reads that bag back. The replay runs
twice with one seed and the two recordings must hold the same messages. The denoiser is the
shipped motion prior (`demo.demo_checkpoint()`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterator
import xml.etree.ElementTree as ET

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs not generated: run tools/gen_tf2_msgs.py")

from egoallo_ros.body import urdf  # noqa: E402
from egoallo_ros.body.joints import FOOT_JOINTS_52  # noqa: E402
from egoallo_ros.cli import demo  # noqa: E402
from egoallo_ros.io import bags  # noqa: E402
from egoallo_ros.io import ros_convert as rc  # noqa: E402
from egoallo_ros.io.demo_data import DEMO_BAG  # noqa: E402
from egoallo_ros.nodes import replay  # noqa: E402
from egoallo_ros.nodes.recorder import header_stamp  # noqa: E402
from egoallo_ros.pipeline.estimate import Estimate  # noqa: E402

P = "/humans/bodies/wearer"
PER_FRAME = [f"{P}/joint_states", f"{P}/root_pose", f"{P}/head_pose", f"{P}/foot_contacts",
             f"{P}/markers", "/teleop/head_pose", "/teleop/left_wrist_pose",
             "/teleop/right_wrist_pose"]
HOP = 16
RATE = 2.0  # playback speed: stamps, not arrival times, drive every node


@dataclasses.dataclass
class Run:
    """One replay and what it wrote; the bag is read once, messages decoded on demand."""

    result: replay.ReplayResult
    bag: Path
    npz: dict[str, np.ndarray]
    _raw: dict[str, list[tuple[str, bytes]]] = dataclasses.field(default_factory=dict)
    #: Log times per topic, in bag order.
    log_times: dict[str, list[int]] = dataclasses.field(default_factory=dict)
    _decoded: dict[str, list[Any]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        """Read every message of the recorded bag (the rosbags reader checks the file)."""
        with bags.open_bag(self.bag) as reader:
            for c, t, raw in bags.iter_messages(reader):
                self._raw.setdefault(c.topic, []).append((c.msgtype, bytes(raw)))
                self.log_times.setdefault(c.topic, []).append(t)

    def messages(self, topic: str) -> list[Any]:
        """The rosbags messages of `topic`, in bag order."""
        if topic not in self._decoded:
            self._decoded[topic] = [bags.deserialize(raw, msgtype, self.bag)
                                    for msgtype, raw in self._raw.get(topic, [])]
        return self._decoded[topic]

    def rclpy_messages(self, topic: str) -> list[Any]:
        """The messages of `topic` deserialized by rclpy (what a subscriber gets)."""
        from rclpy.serialization import deserialize_message

        from egoallo_ros.nodes.bag_player import message_class

        return [deserialize_message(raw, message_class(msgtype))
                for msgtype, raw in self._raw.get(topic, [])]

    def stamps(self, topic: str) -> list[int]:
        """Header stamps of `topic` (a MarkerArray's first marker, a TFMessage's first TF)."""
        return [header_stamp(m) for m in self.messages(topic)]


@pytest.fixture(scope="module")
def checkpoint() -> str:
    """The shipped motion prior (a missing one fails here)."""
    return demo.demo_checkpoint()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, checkpoint: str) -> Iterator[list[Run]]:
    """Two replays of the demo bag with one seed, each recorded into its own MCAP bag."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a shared 2-core box: contending threads ran 10x slower
    try:
        out = []
        for k in range(2):
            path = tmp_path_factory.mktemp(f"e2e{k}") / "estimate.mcap"
            result = replay.run_replay(DEMO_BAG, record=path, checkpoint=checkpoint, steps=2,
                                       seed=5, hop=HOP, rate=RATE, timeout_s=120.0)
            out.append(Run(result, path, Estimate.from_frames(result.frames).to_npz_dict()))
        yield out
    finally:
        torch.set_num_threads(threads)


def grid(bag: replay.BagInfo) -> tuple[list[int], np.ndarray]:
    """The pose node's 30 Hz grid over the bag's device poses, and those poses (stamp, T)."""
    dev = [(rc.stamp_ns(m.header.stamp), rc.pose_from_msg(m.pose))
           for m in _bag_messages(DEMO_BAG, bags.DEVICE_POSE)]
    t0, t1 = dev[0][0], dev[-1][0]
    stamps = [t0 + round(k * 1e9 / 30.0) for k in range(int((t1 - t0) * 30e-9) + 2)]
    return [s for s in stamps if s <= t1], np.array([s for s, _ in dev])


def _bag_messages(path: Path, topic: str) -> list[Any]:
    with bags.open_bag(path) as reader:
        return [bags.deserialize(raw, c.msgtype, path)
                for c, _, raw in bags.iter_messages(reader, [topic])]


# --- counts, stamps, frames, names ----------------------------------------------------------


def test_counts_and_30hz_stamps(runs: list[Run]) -> None:
    """Every input recorded; one output per frame, stamped with the CPF stamps of the grid."""
    run = runs[0]
    res = run.result
    cpf_grid, _ = grid(res.bag)
    n = len(cpf_grid)
    frames = n - 1  # the first pose anchors; the idle flush emits the last partial hop
    assert res.cpf_published == n and res.pose_drops == dict.fromkeys(res.pose_drops, 0)
    assert res.estimator_counts["resets"] == 0
    assert res.estimator_counts["dropped_invalid"] == 0
    assert res.estimator_counts["dropped_queue_full"] == 0
    assert res.estimator_counts["idle_flushes"] == 1
    assert len(res.frames) == res.estimator_counts["frames_published"] == frames > 300
    summary = bags.bag_summary(run.bag)
    for topic, (msgtype, count, latched) in res.bag.topics.items():
        got = summary[topic]
        assert got[0] == msgtype and got[2] == latched, topic
        assert got[1] == (count + frames if topic == "/tf" else count), topic
    for topic in PER_FRAME:
        assert summary[topic][1] == frames, topic
    # One wearer, one held shape: the latched body goes out once.
    assert summary[f"{P}/urdf"][1] == summary[f"{P}/betas"][1] == summary[f"{P}/height"][1] == 1
    assert all(summary[f"{P}/{t}"][2] for t in ("urdf", "betas", "height"))
    assert summary["/diagnostics"][1] >= 2

    assert run.stamps(replay.CPF_TOPIC) == cpf_grid
    js = run.stamps(f"{P}/joint_states")
    assert js == cpf_grid[1:1 + frames]
    for topic in PER_FRAME:
        assert run.stamps(topic) == js, topic
    out_tf = [m for m in run.messages("/tf") if len(m.transforms) > 1]
    assert [rc.stamp_ns(m.transforms[0].header.stamp) for m in out_tf] == js
    np.testing.assert_array_equal(run.npz["timestamps_ns"], js)
    assert set(run.npz) >= {"Ts_world_cpf", "Ts_world_root", "body_quats", "left_hand_quats",
                            "right_hand_quats", "contacts", "betas", "frame_nums",
                            "timestamps_ns"}
    assert run.npz["body_quats"].shape == (1, frames, 21, 4)


def test_latched_shape_is_logged_at_its_window(runs: list[Run]) -> None:
    """URDF, β and height are logged at the first frame of the window that made them.

    So a replay (Foxglove, by log time) has the body's shape before its first pose, and each
    later shape from the frame it applies to, not when the recorder happened to receive it.
    """
    run = runs[0]
    js = run.log_times[f"{P}/joint_states"]
    assert js == run.stamps(f"{P}/joint_states")  # stamped outputs: log time = header stamp
    # The windows as the estimator made them: first frame's stamp → last frame's β.
    first: dict[int, int] = {}
    last_betas: dict[int, np.ndarray] = {}
    for f in run.result.frames:
        first.setdefault(f.window_index, f.timestamp_ns)
        last_betas[f.window_index] = f.betas
    betas_at = {first[w]: last_betas[w] for w in first}
    assert sorted(betas_at) == sorted(run.result.window_stamps)
    times = {k: run.log_times[f"{P}/{k}"] for k in rc.SHAPE_KEYS}
    assert times["urdf"] == times["betas"] == times["height"]
    assert times["urdf"][0] == js[0]  # the first shape precedes (equals) the first pose
    assert set(times["urdf"]) <= set(betas_at)
    for t, msg in zip(times["betas"], run.messages(f"{P}/betas")):
        np.testing.assert_allclose(msg.data, betas_at[t], atol=1e-6, err_msg=str(t))


def test_frames_and_joint_names(runs: list[Run]) -> None:
    """REP-155 frames and names; JointState names are the URDF's revolute joints."""
    run = runs[0]
    js, *_ = run.messages(f"{P}/joint_states")
    assert js.header.frame_id == "body_wearer"
    robot, *_ = run.messages(f"{P}/urdf")
    root = ET.fromstring(robot.data)
    revolute = [j.get("name") for j in root.iter("joint") if j.get("type") == "revolute"]
    assert list(js.name) == revolute == urdf.dof_names("wearer")
    assert len(js.name) == 153 and len(js.position) == 153
    contacts, *_ = run.messages(f"{P}/foot_contacts")
    assert contacts.header.frame_id == "body_wearer"
    assert list(contacts.name) == ["left_ankle_wearer", "right_ankle_wearer",
                                   "left_foot_wearer", "right_foot_wearer"]
    for topic in (replay.CPF_TOPIC, f"{P}/root_pose", f"{P}/head_pose", "/teleop/head_pose"):
        assert {m.header.frame_id for m in run.messages(topic)} == {"world"}, topic
    markers, *_ = run.messages(f"{P}/markers")
    assert {m.header.frame_id for m in markers.markers} == {"world"}
    assert {m.ns for m in markers.markers} == {"wearer/body", "wearer/hands"}
    assert all(m.action == m.ADD for ms in run.messages(f"{P}/markers")
               for m in ms.markers)  # no reset, so no DELETEALL
    tf = next(m for m in run.messages("/tf") if len(m.transforms) > 1)
    edges = {t.child_frame_id: t.header.frame_id for t in tf.transforms}
    assert edges["body_wearer"] == "world" and edges["pelvis_wearer"] == "body_wearer"
    assert edges["left_knee_wearer_rx_link"] == "left_hip_wearer"
    assert edges["left_knee_wearer"] == "left_knee_wearer_ry_link"
    assert {edges[f"teleop_{k}_wearer"] for k in ("head", "left_wrist", "right_wrist")} == {
        "world"}
    assert len(edges) == 155 + 3  # every URDF link (the root's parent is world), the teleop


# --- geometry -------------------------------------------------------------------------------


def test_cpf_is_the_input_pose(runs: list[Run]) -> None:
    """The pose node's CPF is the bag's CPF on the grid; the head output is that CPF."""
    from egoallo_ros.nodes.pose_node import interpolate

    run = runs[0]
    cpf_in = [(rc.stamp_ns(m.header.stamp), rc.pose_from_msg(m.pose))
              for m in _bag_messages(DEMO_BAG, bags.CPF_POSE)]
    t_in = np.array([s for s, _ in cpf_in])
    T_in = np.stack([T for _, T in cpf_in])
    cpf_out = {rc.stamp_ns(m.header.stamp): rc.pose_from_msg(m.pose)
               for m in run.messages(replay.CPF_TOPIC)}
    first = min(cpf_out)
    assert first == t_in[0]
    np.testing.assert_allclose(cpf_out[first], T_in[0], atol=1e-9)
    for s, T in list(cpf_out.items())[::7]:
        k = int(np.searchsorted(t_in, s, side="right")) - 1
        k1 = min(k + 1, len(t_in) - 1)
        alpha = 0.0 if k1 == k else (s - t_in[k]) / (t_in[k1] - t_in[k])
        want = interpolate(T_in[k], T_in[k1], alpha)  # slerp/lerp of the bag's CPF poses
        assert np.linalg.norm(T[4:] - want[4:]) < 5e-3, s
        assert abs(abs(float(np.dot(T[:4], want[:4]))) - 1.0) < 1e-6, s
    for topic in (f"{P}/head_pose", "/teleop/head_pose"):
        for m in run.messages(topic):
            T, want = rc.pose_from_msg(m.pose), cpf_out[rc.stamp_ns(m.header.stamp)]
            assert np.linalg.norm(T[4:] - want[4:]) < 1e-5, topic  # float32 in the sampler
            assert abs(abs(float(np.dot(T[:4], want[:4]))) - 1.0) < 1e-6, topic
    np.testing.assert_allclose(run.npz["Ts_world_cpf"][:, 4:], np.stack(
        [rc.pose_from_msg(m.pose) for m in run.messages(f"{P}/head_pose")])[:, 4:],
        atol=1e-5)


def test_feet_near_the_floor(runs: list[Run]) -> None:
    """The lowest ankle/foot joint stays near the floor (`/aria/floor_height`) while walking."""
    run = runs[0]
    floor = run.result.bag.floor_z
    J = np.stack([np.array([[p.x, p.y, p.z] for p in m.markers[0].points])
                  for m in run.messages(f"{P}/markers")])  # (T, 22, 3) body joints
    np.testing.assert_allclose(J, run.npz["joints_world"][0, :, :22], atol=1e-5)
    feet = J[:, list(FOOT_JOINTS_52), 2].min(axis=1) - floor
    head = run.npz["Ts_world_cpf"][:, 6] - floor
    assert 1.2 < np.median(head) < 1.9  # the wearer's eyes above the fitted floor
    # The wearer sits down in the last second (eyes 1.45 → 1.05 m); the Bandai training mocap
    # has no sitting, so only the walking frames (eyes near their standing height) are held
    # to the floor.
    walking = head > np.median(head) - 0.15
    assert walking.mean() > 0.8
    assert abs(float(np.median(feet[walking]))) < 0.15, np.median(feet[walking])
    assert np.mean(np.abs(feet[walking]) < 0.3) > 0.9


def test_body_shape_is_constant(runs: list[Run]) -> None:
    """Bones measured on the published skeleton are constant and are the URDF's bones."""
    run = runs[0]
    markers = run.messages(f"{P}/markers")
    J = np.stack([np.array([[p.x, p.y, p.z] for p in m.markers[0].points + m.markers[2].points])
                  for m in markers])  # (T, 52, 3): 22 body joints, then 30 hand joints
    parents = [urdf.parent_of(j) for j in range(1, 52)]
    bones = np.linalg.norm(J[:, 1:] - J[:, parents], axis=-1)  # (T, 51)
    assert float(np.max(bones.max(axis=0) - bones.min(axis=0))) < 0.002
    robot, = run.messages(f"{P}/urdf")
    root = ET.fromstring(robot.data)
    origins = {j.get("name"): np.array(j.find("origin").get("xyz").split(), dtype=float)
               for j in root.iter("joint") if j.find("origin") is not None}
    first_dof = [f"{urdf.link_name(j, 'wearer')}_{urdf.AXES[0]}" for j in range(1, 52)]
    urdf_bones = np.linalg.norm([origins[name] for name in first_dof], axis=-1)
    np.testing.assert_allclose(urdf_bones, np.median(bones, axis=0), atol=0.002)
    betas, = run.messages(f"{P}/betas")
    np.testing.assert_allclose(run.npz["betas"][0], np.broadcast_to(
        np.asarray(betas.data), run.npz["betas"][0].shape), atol=1e-12)


# --- determinism and bad bags ---------------------------------------------------------------


def test_second_run_is_identical(runs: list[Run]) -> None:
    """Same seed, same messages on every output and input topic (diagnostics hold timings)."""
    a, b = runs
    topics = sorted(set(bags.bag_summary(a.bag)) - {"/diagnostics"})
    assert topics == sorted(set(bags.bag_summary(b.bag)) - {"/diagnostics"})
    for topic in topics:
        ma, mb = a.rclpy_messages(topic), b.rclpy_messages(topic)
        assert len(ma) == len(mb), topic
        assert ma == mb, topic  # field by field (rclpy's __eq__), never the bytes
    for key in a.npz:
        np.testing.assert_array_equal(a.npz[key], b.npz[key], err_msg=key)


def test_truncated_or_corrupt_bags_give_clear_errors(tmp_path: Path, ros_context: Any) -> None:
    """The replay names the bad bag before any DDS traffic; so does the player on its own."""
    from rclpy.parameter import Parameter

    from egoallo_ros.nodes.bag_player import BagPlayer

    data = DEMO_BAG.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    bad_payload = tmp_path / "bad_payload.mcap"
    with bags.BagWriter(bad_payload) as w:
        w.write(bags.FLOOR_HEIGHT, 10**9, rc.float64(0.0), latched=True)
        conn = w.add_topic(bags.CPF_POSE, rc.POSE_STAMPED)
        w.write_raw(conn, 10**9, b"\x00\x01\x00\x00\x07")
    for bad in (truncated, garbage, bad_payload):
        with pytest.raises(ValueError, match=rf"{bad.name}.*(truncated or corrupt|corrupt bag)"):
            replay.run_replay(bad, checkpoint="random:tiny", timeout_s=5.0)
    with pytest.raises(FileNotFoundError):
        replay.run_replay(tmp_path / "missing.mcap", checkpoint="random:tiny")
    for bad in (truncated, garbage):
        player = None
        with pytest.raises(ValueError, match=rf"{bad.name}.*truncated or corrupt"):
            player = BagPlayer(context=ros_context, parameter_overrides=[
                Parameter("bag", value=str(bad)), Parameter("wait_timeout_s", value=0.0)])
            player.play()
        if player is not None:
            player.destroy_node()


# --- hands: image node → estimator ----------------------------------------------------------


@pytest.fixture(scope="module")
def hands_runs(tmp_path_factory: pytest.TempPathFactory, checkpoint: str) -> Iterator[list[Run]]:
    """The demo bag with post guidance, with and without the image node's hands (use_hands)."""
    pytest.importorskip("mediapipe", reason="the hands extra is not installed")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = []
        for hands in (True, False):
            path = tmp_path_factory.mktemp("e2e_hands") / "estimate.mcap"
            result = replay.run_replay(DEMO_BAG, record=path, checkpoint=checkpoint, steps=2,
                                       seed=5, rate=1.0, timeout_s=180.0,
                                       guidance="post", hands=hands)
            out.append(Run(result, path, Estimate.from_frames(result.frames).to_npz_dict()))
        yield out
    finally:
        torch.set_num_threads(threads)


def test_image_hands_guide_the_estimator(hands_runs: list[Run]) -> None:
    """Real frames → MediaPipe + fit → PoseArrays over DDS → the estimator's wrist follows them.

    The frames come from another recording than the walk (data/demo/ATTRIBUTION.md), so the
    hand is a test signal; it is still a hand held in view, which the body can reach.
    """
    from egoallo_ros.geometry.numpy_se3 import se3_compose
    from egoallo_ros.geometry.ros_quat import pose_to_wxyz_xyz
    from egoallo_ros.io.tf_tree import StaticTfTree

    hands_run, plain = hands_runs
    res = hands_run.result
    img, est = res.image_counts, res.estimator_counts
    # A replay queues every frame for the detector (replay.IMAGE_QUEUE), each after the
    # CameraInfo, so the detections do not depend on the machine's load.
    assert img["received"] == img["processed"] == 8 and img["left"] >= 1, img
    hands = hands_run.messages("/egoallo/hands/left")
    assert len(hands) == img["left"] and est["hands_received"] == img["left"] + img["right"]
    # Each pose is held (replay.HAND_WAIT_S) until its frame's detections are in.
    assert est["hands_used"] == est["hands_received"] and est["hands_late"] == 0, est
    assert est["hands_dropped_invalid"] == est["hands_dropped_no_extrinsic"] == 0
    assert len(res.frames) == len(plain.result.frames) and est["resets"] == 0
    assert not plain.result.image_counts and "hands_received" not in plain.result.estimator_counts

    tree = StaticTfTree()
    for msg in hands_run.messages("/tf_static"):
        assert not tree.add_transforms(msg.transforms)
    stamps = hands_run.npz["timestamps_ns"]
    np.testing.assert_array_equal(stamps, plain.npz["timestamps_ns"])
    errors: dict[str, list[float]] = {"hands": [], "none": []}
    for msg in hands:
        p, o = msg.poses[0].position, msg.poses[0].orientation
        T_camera_wrist = pose_to_wxyz_xyz((p.x, p.y, p.z), (o.x, o.y, o.z, o.w))
        T_cpf_camera = tree.lookup("aria_cpf", msg.header.frame_id)
        k = int(np.argmin(np.abs(stamps - rc.stamp_ns(msg.header.stamp))))
        for name, run in (("hands", hands_run), ("none", plain)):
            T_world_cpf = run.npz["Ts_world_cpf"][k].astype(np.float64)
            seen = se3_compose(se3_compose(T_world_cpf, T_cpf_camera), T_camera_wrist)[4:]
            wrist = run.npz["joints_world"][0, k, 20]  # left wrist, 52-joint indexing
            errors[name].append(float(np.linalg.norm(wrist - seen)))
    # Measured: 0.12 and 0.07 m with the hands, 0.35 and 0.41 m without (the two left-hand
    # detections of the frames), both with post guidance and the same hop.
    assert np.mean(errors["hands"]) < 0.5 * np.mean(errors["none"]), errors
