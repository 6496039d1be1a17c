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

"""Bags: Aria → bag round trip, bag reading errors, the DDS player, and offline processing.

Real bags are written and read by rosbags; the player is tested with real rclpy nodes over
loopback DDS (conftest forces the environment). The estimator runs with a tiny random denoiser
and the shipped body model, so the test checks plumbing, not motion quality.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
import threading
import time
from typing import Iterator

import numpy as np
import pandas as pd
import pytest

from egoallo_ros.geometry import numpy_se3 as np_se3
from egoallo_ros.io import aria, bags
from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.aria_bag import aria_to_bag, AriaBagReport
from egoallo_ros.io.floor import find_points_file, fit_floor
from egoallo_ros.pipeline.process_bag import process_bag

MAX_SECONDS = 1.0


@pytest.fixture(scope="module")
def aria_paths(aria_dir: Path) -> tuple[Path, Path]:
    """The MPS sample and the VRS (its calibration and RGB frames)."""
    mps, vrs = aria_dir / "mps_sample", aria_dir / "aea" / "recording.vrs"
    if not (mps / "trajectory" / "closed_loop_trajectory.csv").is_file() or not vrs.is_file():
        pytest.skip("Aria sample files are absent")
    return mps, vrs


@pytest.fixture(scope="module")
def aria_bag(aria_paths: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory,
             ) -> tuple[Path, AriaBagReport]:
    """A one-second MCAP bag from the real sample (all 8 RGB frames fit in it)."""
    mps, vrs = aria_paths
    out = tmp_path_factory.mktemp("aria") / "aria.mcap"
    report = aria_to_bag(mps, out, vrs=vrs, max_seconds=MAX_SECONDS, progress=False)
    return out, report


def _messages(path: Path, topic: str) -> list[tuple[int, object, bytes]]:
    with bags.open_bag(path) as reader:
        return [(t, bags.deserialize(raw, c.msgtype), raw)
                for c, t, raw in bags.iter_messages(reader, [topic])]


def _expected_device_rows(mps: Path) -> pd.DataFrame:
    """The CSV rows aria-to-bag must write (crop, then the reference's stride), raw columns."""
    df = pd.read_csv(mps / "trajectory" / "closed_loop_trajectory.csv")
    t = df["tracking_timestamp_us"].to_numpy(np.int64)
    df = df[t <= t[0] + int(MAX_SECONDS * 1e6)]
    fps = len(df) / ((df["tracking_timestamp_us"].iloc[-1] - t[0]) * 1e-6)
    return df.iloc[::max(1, int(fps // 30))]


def _hand_rows_within(mps: Path, rows: pd.DataFrame) -> int:
    """MPS wrist/palm rows between the first and the last pose written (raw CSV column)."""
    t = pd.read_csv(mps / "hand_tracking" / "wrist_and_palm_poses_v2.csv")["tracking_timestamp_us"]
    first, last = rows["tracking_timestamp_us"].iloc[0], rows["tracking_timestamp_us"].iloc[-1]
    return int(((t >= first) & (t <= last)).sum())


def test_aria_to_bag_round_trip(aria_bag: tuple[Path, AriaBagReport],
                                aria_paths: tuple[Path, Path]) -> None:
    path, report = aria_bag
    mps, vrs = aria_paths
    rows = _expected_device_rows(mps)
    n = len(rows)
    summary = bags.bag_summary(path)
    expected = {
        bags.DEVICE_POSE: (rc.POSE_STAMPED, n, False), bags.CPF_POSE: (rc.POSE_STAMPED, n, False),
        bags.TF: (rc.TF_MESSAGE, n, False), bags.TF_STATIC: (rc.TF_MESSAGE, 1, True),
        bags.FLOOR_HEIGHT: (rc.FLOAT64, 1, True), bags.POINTS: (rc.POINT_CLOUD2, 1, True),
        bags.CALIBRATION: (rc.STRING, 1, True),
        bags.RGB_IMAGE: (rc.COMPRESSED_IMAGE, 8, False),
        bags.RGB_INFO: (rc.CAMERA_INFO, 8, False),
        bags.MPS_WRIST_PALM: (rc.FLOAT64_ARRAY, _hand_rows_within(mps, rows), False),
    }
    assert summary == expected

    # Stamps and the quaternion order at the boundary, against the raw CSV columns.
    dev = _messages(path, bags.DEVICE_POSE)
    stamps = np.array([t for t, _, _ in dev])
    np.testing.assert_array_equal(stamps, rows["tracking_timestamp_us"].to_numpy(np.int64) * 1000)
    for (t, msg, _), (_, row) in zip(dev, rows.iterrows()):
        assert rc.stamp_ns(msg.header.stamp) == t and msg.header.frame_id == "world"
        q = msg.pose.orientation
        q_csv = row[["qx_world_device", "qy_world_device", "qz_world_device",
                     "qw_world_device"]].to_numpy(float)
        np.testing.assert_allclose([q.x, q.y, q.z, q.w], q_csv / np.linalg.norm(q_csv),
                                   atol=1e-9)
        p = msg.pose.position
        t_csv = row[["tx_world_device", "ty_world_device", "tz_world_device"]].to_numpy(float)
        np.testing.assert_allclose([p.x, p.y, p.z], t_csv)

    # Static transforms and the CPF = device · T_device_cpf.
    calib = aria.load_device_calibration(vrs)
    T_device_cpf = aria.T_device_cpf_from_calibration(calib)
    (_, static, _), = _messages(path, bags.TF_STATIC)
    pairs = {(t.header.frame_id, t.child_frame_id): rc.transform_from_msg(t.transform)
             for t in static.transforms}
    assert set(pairs) == {("aria_device", "aria_cpf"), ("aria_device", "aria_camera_rgb_optical")}
    np.testing.assert_allclose(pairs["aria_device", "aria_cpf"], T_device_cpf, atol=1e-12)
    np.testing.assert_allclose(pairs["aria_device", "aria_camera_rgb_optical"],
                               aria.T_device_camera_from_calibration(calib), atol=1e-12)
    cpf = _messages(path, bags.CPF_POSE)
    T_dev = np.stack([rc.pose_from_msg(m.pose) for _, m, _ in dev])
    T_cpf = np.stack([rc.pose_from_msg(m.pose) for _, m, _ in cpf])
    np.testing.assert_allclose(T_cpf, np_se3.se3_compose(T_dev, T_device_cpf[None]), atol=1e-9)
    tf = _messages(path, bags.TF)
    assert all(m.transforms[0].header.frame_id == "world"
               and m.transforms[0].child_frame_id == "aria_device" for _, m, _ in tf)

    # Floor: the §7 fit of the same points, latched.
    (_, floor, _), = _messages(path, bags.FLOOR_HEIGHT)
    assert floor.data == pytest.approx(fit_floor(find_points_file(mps / "trajectory")).floor_z)
    (_, cloud, _), = _messages(path, bags.POINTS)
    pts = rc.points_from_cloud(cloud)
    assert pts.shape[0] > 1000 and cloud.header.frame_id == "world"

    # RGB: rectified pinhole, stamps mapped into the trajectory range, mapping documented.
    import json

    import cv2

    imgs, infos = _messages(path, bags.RGB_IMAGE), _messages(path, bags.RGB_INFO)
    (_, cal, _), = _messages(path, bags.CALIBRATION)
    mapping = json.loads(cal.data)["rgb_time_mapping"]
    assert mapping["offset_ns"] == report.image_offset_ns
    assert imgs[0][0] == stamps[0] and all(stamps[0] <= t <= stamps[-1] for t, _, _ in imgs)
    assert [t for t, _, _ in imgs] == [t for t, _, _ in infos]
    img = cv2.imdecode(np.frombuffer(bytes(imgs[0][1].data), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1408, 1408, 3) and imgs[0][1].header.frame_id == bags.RGB_FRAME
    info = infos[0][1]
    assert (info.width, info.height, info.distortion_model) == (1408, 1408, "plumb_bob")
    np.testing.assert_allclose(info.k, [450, 0, 703.5, 0, 450, 703.5, 0, 0, 1])

    # rosbags bytes deserialize in rclpy (interop); compare messages, never bytes.
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message

    m = deserialize_message(dev[0][2], PoseStamped)
    assert m.pose.orientation.w == dev[0][1].pose.orientation.w

    # The bag's trajectory is the CPF trajectory, with the floor.
    traj = bags.read_cpf_trajectory(path)
    np.testing.assert_array_equal(traj.timestamps_ns, stamps)
    np.testing.assert_allclose(traj.T_world_cpf, T_cpf, atol=1e-12)
    assert traj.floor_z == pytest.approx(floor.data)


def _synthetic_bag(path: Path, rate_hz: float, seconds: float, with_cpf: bool,
                   T_device_cpf: np.ndarray) -> np.ndarray:
    """A bag of device (and CPF) poses walking along x; returns the device poses."""
    n = int(rate_hz * seconds)
    stamps = 10**9 + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    yaw = np.linspace(0, 1.0, n)
    T = np.zeros((n, 7))
    T[:, 0], T[:, 3] = np.cos(yaw / 2), np.sin(yaw / 2)
    T[:, 4], T[:, 6] = np.linspace(0, 2, n), 1.6
    with bags.BagWriter(path) as w:
        w.write(bags.TF_STATIC, int(stamps[0]), rc.tf_message([rc.transform_stamped(
            int(stamps[0]), "aria_device", "aria_cpf", T_device_cpf)]), latched=True)
        w.write(bags.FLOOR_HEIGHT, int(stamps[0]), rc.float64(-0.1), latched=True)
        T_cpf = np_se3.se3_compose(T, T_device_cpf[None])
        for s, Td, Tc in zip(stamps.tolist(), T, T_cpf):
            w.write(bags.DEVICE_POSE, s, rc.pose_stamped(s, "world", Td))
            if with_cpf:
                w.write(bags.CPF_POSE, s, rc.pose_stamped(s, "world", Tc))
    return T


def test_read_cpf_trajectory_from_device_and_full_rate(tmp_path: Path) -> None:
    T_device_cpf = np.array([np.cos(0.2), np.sin(0.2), 0, 0, 0.05, -0.01, 0.02])
    _synthetic_bag(tmp_path / "dev.mcap", 30.0, 2.0, False, T_device_cpf)
    _synthetic_bag(tmp_path / "both.mcap", 30.0, 2.0, True, T_device_cpf)
    a = bags.read_cpf_trajectory(tmp_path / "dev.mcap")
    b = bags.read_cpf_trajectory(tmp_path / "both.mcap")
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    np.testing.assert_allclose(a.T_world_cpf, b.T_world_cpf, atol=1e-12)
    assert a.floor_z == -0.1 and len(a) == 60
    # 1 kHz in → the reference's stride (33) → ~30 Hz.
    _synthetic_bag(tmp_path / "fast.mcap", 1000.0, 1.0, True, T_device_cpf)
    fast = bags.read_cpf_trajectory(tmp_path / "fast.mcap")
    assert 29.0 < fast.rate_hz < 32.0
    # A folder bag in sqlite3 storage reads the same way.
    with bags.BagWriter(tmp_path / "folder", storage="sqlite3") as w:
        for s, T in ((5 * 10**9, np.r_[1.0, 0, 0, 0, 1, 2, 3]),
                     (5 * 10**9 + 33_000_000, np.r_[0.0, 0, 0, 1, 1, 2, 3])):
            w.write(bags.CPF_POSE, s, rc.pose_stamped(s, "world", T))
    t = bags.read_cpf_trajectory(tmp_path / "folder", floor_z=0.0)
    np.testing.assert_array_equal(t.timestamps_ns, [5 * 10**9, 5 * 10**9 + 33_000_000])
    np.testing.assert_allclose(t.T_world_cpf[1], [0, 0, 0, 1, 1, 2, 3])  # wxyz after the flip


def test_bad_bags_give_clear_errors(aria_bag: tuple[Path, AriaBagReport],
                                    tmp_path: Path) -> None:
    path, _ = aria_bag
    data = path.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(data[:-64] + b"\xff" * 64)  # footer and end magic overwritten
    empty_dir = tmp_path / "not_a_bag"
    empty_dir.mkdir()
    bad_payload = tmp_path / "bad_payload.mcap"  # a readable index, an undecodable message
    with bags.BagWriter(bad_payload) as w:
        conn = w.add_topic(bags.CPF_POSE, rc.POSE_STAMPED)
        w.write_raw(conn, 10**9, b"\x00\x01\x00\x00\x07")
    for bad in (truncated, garbage, corrupt, empty_dir, bad_payload):
        with pytest.raises(ValueError, match=str(bad.name)):
            bags.read_cpf_trajectory(bad)
    with pytest.raises(FileNotFoundError):
        bags.read_cpf_trajectory(tmp_path / "missing.mcap")
    # No CPF source at all.
    with bags.BagWriter(tmp_path / "nocpf.mcap") as w:
        w.write(bags.FLOOR_HEIGHT, 1, rc.float64(0.0), latched=True)
    with pytest.raises(ValueError, match="nocpf.mcap.*no /aria/cpf_pose"):
        bags.read_cpf_trajectory(tmp_path / "nocpf.mcap")


def test_cli_aria_to_bag_sqlite3_without_vrs(aria_paths: tuple[Path, Path],
                                             tmp_path: Path) -> None:
    from egoallo_ros.cli import bags as cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    out = tmp_path / "bag"
    args = parser.parse_args(["aria-to-bag", "--mps", str(aria_paths[0]), "--out", str(out),
                              "--storage", "sqlite3", "--rate", "full", "--max-seconds", "0.2",
                              "--no-progress"])
    assert args.func(args) == 0
    assert (out / "metadata.yaml").is_file() and (out / "bag.db3").is_file()
    summary = bags.bag_summary(out)
    assert bags.CPF_POSE not in summary and summary[bags.FLOOR_HEIGHT][2]  # latched
    assert summary[bags.DEVICE_POSE][1] > 150  # ~1 kHz for 0.2 s
    with pytest.raises(ValueError, match="no aria_device -> aria_cpf"):
        bags.read_cpf_trajectory(out)


# --- the DDS player ---------------------------------------------------------------------------


def _spin_subscriber(ros_context: object, path: Path, topics: list[str]):
    """A node subscribed to `topics` (+ /clock) that records (stamp of receipt order, msg)."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    from egoallo_ros.nodes.bag_player import message_class

    summary = bags.bag_summary(path)
    node = Node("bag_test_recorder", context=ros_context)
    received: dict[str, list[object]] = defaultdict(list)
    for topic in topics:
        msgtype, _, latched = summary[topic]
        qos = QoSProfile(depth=10000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                     else DurabilityPolicy.VOLATILE))
        node.create_subscription(message_class(msgtype), topic,
                                 lambda m, t=topic: received[t].append(m), qos)
    node.create_subscription(Clock, "/clock", lambda m: received["/clock"].append(m),
                             QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    return node, executor, thread, received


def _wait_for(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_player_delivers_every_message(ros_context: object,
                                       aria_bag: tuple[Path, AriaBagReport]) -> None:
    from rclpy.parameter import Parameter

    from egoallo_ros.nodes.bag_player import BagPlayer
    from egoallo_ros.nodes.common import stop_spinning

    path, _ = aria_bag
    summary = bags.bag_summary(path)
    topics = sorted(summary)
    node, executor, thread, received = _spin_subscriber(ros_context, path, topics)
    player = BagPlayer(context=ros_context, parameter_overrides=[
        Parameter("bag", value=str(path)), Parameter("rate", value=4.0),
        Parameter("clock", value=True), Parameter("wait_timeout_s", value=10.0)])
    try:
        assert player.wait_for_subscribers() == []
        total = player.play()
        expected = {t: summary[t][1] for t in topics}
        assert total == sum(expected.values())
        ok = _wait_for(lambda: all(len(received[t]) >= n for t, n in expected.items())
                       and len(received["/clock"]) >= total, 10.0)
        got = {t: len(received[t]) for t in topics}
        assert ok, f"received {got}, expected {expected}"
        assert got == expected
        for t in topics:
            assert all(type(m).__name__ == summary[t][0].split("/")[-1] for m in received[t])
        # /clock carries the bag times, one per message, in order.
        clocks = [rc.stamp_ns(m.clock) for m in received["/clock"]]
        assert clocks == sorted(clocks) and len(clocks) == total
        poses = [rc.stamp_ns(m.header.stamp) for m in received[bags.CPF_POSE]]
        assert set(poses) <= set(clocks)
        assert received[bags.TF_STATIC][0].transforms[0].child_frame_id in (
            "aria_cpf", "aria_camera_rgb_optical")
    finally:
        player.destroy_node()
        stop_spinning([executor], [thread], [node], timeout_s=None)


def test_player_topic_filter_and_start_offset(ros_context: object,
                                              aria_bag: tuple[Path, AriaBagReport]) -> None:
    from rclpy.parameter import Parameter

    from egoallo_ros.nodes.bag_player import BagPlayer
    from egoallo_ros.nodes.common import ParameterValueError, stop_spinning

    path, _ = aria_bag
    topics = [bags.CPF_POSE, bags.TF_STATIC]
    node, executor, thread, received = _spin_subscriber(ros_context, path, topics)
    offset = 0.5
    player = BagPlayer(context=ros_context, parameter_overrides=[
        Parameter("bag", value=str(path)), Parameter("rate", value=10.0),
        Parameter("topics", Parameter.Type.STRING_ARRAY, topics),
        Parameter("start_offset", value=offset)])
    try:
        assert player.played_topics == sorted(topics)
        player.play()
        stamps = [t for t, _, _ in _messages(path, bags.CPF_POSE)]
        want = [s for s in stamps if s >= stamps[0] + int(offset * 1e9)]
        assert _wait_for(lambda: len(received[bags.CPF_POSE]) >= len(want)
                         and len(received[bags.TF_STATIC]) == 1, 10.0)
        assert [rc.stamp_ns(m.header.stamp) for m in received[bags.CPF_POSE]] == want
        assert received["/clock"] == []  # clock off by default
        with pytest.raises(ParameterValueError, match="not in the bag"):
            BagPlayer(context=ros_context, node_name="bad_player", parameter_overrides=[
                Parameter("bag", value=str(path)),
                Parameter("topics", Parameter.Type.STRING_ARRAY, ["/nope"])])
    finally:
        player.destroy_node()
        stop_spinning([executor], [thread], [node], timeout_s=None)


# --- offline processing -----------------------------------------------------------------------


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread: on a shared 2-core box, 2 threads contending ran 10x slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def test_process_bag(aria_bag: tuple[Path, AriaBagReport], tmp_path: Path,
                     one_torch_thread: None) -> None:
    import torch

    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.io.inputs import load_trajectory
    from egoallo_ros.model.config import TINY
    from egoallo_ros.model.network import EgoDenoiser
    from egoallo_ros.pipeline.stream import StreamConfig

    path, _ = aria_bag
    torch.manual_seed(0)
    denoiser = EgoDenoiser(TINY).eval()
    body = BodyModel.load()
    kw = {"config": StreamConfig(window=16, hop=8, steps=2, seed=3), "denoiser": denoiser,
          "body_model": body, "progress": False}
    out = tmp_path / "out.mcap"
    report = process_bag(path, out, **kw)
    traj = load_trajectory(path)  # what `egoallo estimate BAG` reads
    n_in = bags.bag_summary(path)
    summary = bags.bag_summary(out)
    assert set(summary) == set(n_in) | set(rc.OUTPUT_TOPICS)
    frames = len(traj) - 1  # the first pose only anchors the first relative motion
    assert report.frames == frames
    p = "/humans/bodies/wearer"
    shapes = summary[f"{p}/urdf"][1]  # first frame, then whenever β moves (node's rule)
    assert 1 <= shapes <= frames
    for topic, count in ((f"{p}/joint_states", frames), (f"{p}/root_pose", frames),
                         (f"{p}/head_pose", frames), (f"{p}/markers", frames),
                         ("/teleop/head_pose", frames), ("/teleop/left_wrist_pose", frames),
                         ("/teleop/right_wrist_pose", frames), (f"{p}/foot_contacts", frames),
                         (f"{p}/betas", shapes), (f"{p}/height", shapes),
                         ("/diagnostics", report.windows)):
        assert summary[topic][1] == count, topic
        assert summary[topic][0] == rc.OUTPUT_TOPICS[topic]
    assert all(summary[f"{p}/{t}"][2] for t in ("urdf", "betas", "height"))  # latched
    for topic, (msgtype, count, latched) in n_in.items():  # inputs copied through
        if topic != "/tf":
            assert summary[topic] == (msgtype, count, latched)
    assert summary["/tf"][1] == n_in["/tf"][1] + frames

    js = _messages(out, f"{p}/joint_states")
    np.testing.assert_array_equal([t for t, _, _ in js], traj.timestamps_ns[1:])
    assert len(js[0][1].name) == 153 and js[0][1].name[0] == "left_hip_wearer_rx"
    assert js[0][1].header.frame_id == "body_wearer"
    (_, contacts, _), *_ = _messages(out, f"{p}/foot_contacts")
    assert list(contacts.name) == ["left_ankle_wearer", "right_ankle_wearer",
                                   "left_foot_wearer", "right_foot_wearer"]
    head = _messages(out, f"{p}/head_pose")
    np.testing.assert_allclose(rc.pose_from_msg(head[0][1].pose), traj.T_world_cpf[1],
                               atol=1e-6)
    tf = [m for _, m, _ in _messages(out, "/tf") if len(m.transforms) > 1]
    children = {t.child_frame_id for t in tf[0].transforms}
    assert {"body_wearer", "pelvis_wearer", "head_wearer", "teleop_head_wearer",
            "teleop_left_wrist_wearer"} <= children

    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    assert list(deserialize_message(js[0][2], JointState).name) == list(js[0][1].name)

    # Same seed → identical outputs (diagnostics hold wall-clock timings, so not compared).
    again = tmp_path / "again.mcap"
    process_bag(path, again, **kw)
    for topic in rc.OUTPUT_TOPICS:
        if topic != "/diagnostics":
            assert [r for _, _, r in _messages(out, topic)] == \
                [r for _, _, r in _messages(again, topic)], topic


def test_cli_process_bag_and_estimate_read_a_bag(tmp_path: Path, one_torch_thread: None,
                                                 ) -> None:
    import torch

    from egoallo_ros.cli import bags as cli
    from egoallo_ros.cli import model as model_cli
    from egoallo_ros.model.checkpoint import save_checkpoint
    from egoallo_ros.model.config import TINY
    from egoallo_ros.model.network import EgoDenoiser

    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ckpt", 1, EgoDenoiser(TINY))
    T_device_cpf = np.array([1.0, 0, 0, 0, 0.0, 0.0, 0.05])
    _synthetic_bag(tmp_path / "in.mcap", 30.0, 1.0, False, T_device_cpf)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    cli.register(sub)
    model_cli.register(sub)
    args = parser.parse_args(["process-bag", str(tmp_path / "in.mcap"), "--out",
                              str(tmp_path / "out.mcap"), "--steps", "1", "--window", "16",
                              "--hop", "8", "--checkpoint", str(tmp_path / "ckpt"),
                              "--no-progress"])
    assert args.func(args) == 0
    summary = bags.bag_summary(tmp_path / "out.mcap")
    assert summary["/humans/bodies/wearer/joint_states"][1] == 29
    assert summary[bags.DEVICE_POSE][1] == 30
    args = parser.parse_args(["estimate", str(tmp_path / "in.mcap"), "--out",
                              str(tmp_path / "est.npz"), "--steps", "1", "--checkpoint",
                              str(tmp_path / "ckpt")])
    assert args.func(args) == 0 and (tmp_path / "est.npz").is_file()


# --- export from a processed bag --------------------------------------------------------------


def _bag_prefix(src: Path, dst: Path, seconds: float) -> Path:
    """The first `seconds` of a bag (every topic, QoS and definitions kept), as MCAP."""
    with bags.open_bag(src) as reader, bags.BagWriter(dst) as writer:
        conns = {c.id: writer.add_topic(c.topic, c.msgtype, qos=list(c.ext.offered_qos_profiles),
                                        msgdef=c.msgdef.data or None, digest=c.digest or None)
                 for c in reader.connections}
        stop = reader.start_time + int(seconds * 1e9)
        for conn, stamp, raw in bags.iter_messages(reader, stop=stop):
            writer.write_raw(conns[conn.id], stamp, raw)
    return dst


def test_export_from_processed_bag(tmp_path: Path, one_torch_thread: None,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Demo bag (2 s) -> process-bag (shipped prior) -> export BVH -> cpf-from-bvh: same joints."""
    from egoallo_ros.body.joints import JOINT_NAMES
    from egoallo_ros.cli.main import main
    from egoallo_ros.io.demo_data import demo_bag
    from egoallo_ros.motion.sequence import downsample_indices
    from egoallo_ros.viz.inputs import load_bag

    inp = _bag_prefix(demo_bag(), tmp_path / "in.mcap", 2.0)
    out = tmp_path / "out.mcap"
    assert main(["process-bag", str(inp), "--out", str(out), "--steps", "2", "--window", "32",
                 "--hop", "16", "--no-progress"]) == 0
    truth = load_bag(out)  # the estimator's joints as the bag's markers carry them
    T = truth.num_frames
    assert T == len(bags.read_cpf_trajectory(inp)) - 1 and T > 50
    bvh, csv = tmp_path / "e.bvh", tmp_path / "e.csv"
    for fmt, path in (("bvh", bvh), ("csv", csv)):
        assert main(["export", str(out), "--format", fmt, "--out", str(path)]) == 0
    assert main(["cpf-from-bvh", str(bvh), "--rig", "smpl", "--out",
                 str(tmp_path / "back.npz")]) == 0
    back = np.load(tmp_path / "back.npz")
    # The bag's ~30.3 Hz stamps: the BVH keeps their median step, cpf-from-bvh resamples.
    frame_time = float(next(line for line in bvh.read_text().splitlines()
                            if line.startswith("Frame Time:")).split(":")[1])
    idx = downsample_indices(T, 1.0 / frame_time)
    d = np.linalg.norm(back["joints_world"] - truth.joints_world[idx], axis=-1)
    assert d.mean() < 0.003 and np.percentile(d, 99) < 0.008, (d.mean(), d.max())
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert rows.shape == (T, 1 + 7 * len(JOINT_NAMES))
    np.testing.assert_array_equal(rows[:, 0].astype(np.int64), truth.timestamps_ns)
    np.testing.assert_allclose(rows[:, 1:].reshape(T, 52, 7)[..., :3], truth.joints_world,
                               atol=2e-6)
    # A bag without estimator outputs: one line naming it and what to do.
    capsys.readouterr()
    assert main(["export", str(inp), "--format", "bvh", "--out", str(tmp_path / "x.bvh")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not an estimator output bag" in err, err
    assert "process-bag" in err and str(inp) in err
