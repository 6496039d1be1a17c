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

"""Aria MPS hand tracking as a hand source, on the sample's real wrist_and_palm_poses files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from egoallo_ros.cli.main import main
from egoallo_ros.geometry.numpy_se3 import se3_compose, se3_inverse
from egoallo_ros.io.aria import read_wrist_and_palm_poses
from egoallo_ros.io.inputs import load_trajectory
from egoallo_ros.io.trajectory import CpfTrajectory

RIGHT_WRIST_52 = 21


def _observed(aria_dir: Path, traj: CpfTrajectory, T_device_cpf: np.ndarray
              ) -> list[tuple[int, np.ndarray]]:
    """(output frame, world wrist) of each confident right-wrist row, recomputed here."""
    v2 = read_wrist_and_palm_poses(aria_dir / "mps_sample" / "hand_tracking"
                                   / "wrist_and_palm_poses_v2.csv")
    out = []
    stamps = traj.timestamps_ns[1:]
    for i in np.nonzero(v2.confidence[:, 1] > 0.7)[0]:
        k = int(np.argmin(np.abs(stamps - v2.stamps_ns[i])))
        if abs(int(stamps[k]) - int(v2.stamps_ns[i])) > 1e9 / 30:
            continue
        T_world_device = se3_compose(traj.T_world_cpf[k + 1], se3_inverse(T_device_cpf))
        pose = np.concatenate([[1.0, 0, 0, 0], v2.wrist[i, 1]])
        out.append((k, se3_compose(T_world_device, pose)[4:]))
    return out


def test_mps_wrists_guide_estimate(tmp_path: Path, aria_dir: Path) -> None:
    from egoallo_ros.io.aria import load_device_calibration, T_device_cpf_from_calibration

    vrs = aria_dir / "aea" / "recording.vrs"
    full = load_trajectory(aria_dir / "mps_sample" / "trajectory" / "closed_loop_trajectory.csv",
                           vrs=vrs)
    # The walk's confident right-wrist rows are near its end: the last 3 s hold them.
    keep = full.timestamps_ns >= full.timestamps_ns[-1] - 3_000_000_000
    traj = CpfTrajectory(full.timestamps_ns[keep], full.T_world_cpf[keep], full.floor_z)
    traj_npz = traj.save(tmp_path / "traj.npz")
    T_device_cpf = T_device_cpf_from_calibration(load_device_calibration(vrs))
    observed = _observed(aria_dir, traj, T_device_cpf)
    assert len(observed) >= 3
    csv = aria_dir / "mps_sample" / "hand_tracking" / "wrist_and_palm_poses_v2.csv"
    common = [str(traj_npz), "--steps", "5", "--guidance", "post", "--vrs", str(vrs)]
    assert main(["estimate", *common, "--out", str(tmp_path / "plain.npz")]) == 0
    assert main(["estimate", *common, "--mps-hands", str(csv),
                 "--out", str(tmp_path / "mps.npz")]) == 0

    def errors(pred: Path) -> np.ndarray:
        joints = np.load(pred)["joints_world"][0]
        return np.array([np.linalg.norm(joints[k, RIGHT_WRIST_52] - w) for k, w in observed])

    plain, guided = errors(tmp_path / "plain.npz"), errors(tmp_path / "mps.npz")
    assert guided.max() < 0.08, guided
    assert guided.mean() < 0.5 * plain.mean(), (guided, plain)
    # Without --guidance the observations would be ignored: refused instead.
    assert main(["estimate", str(traj_npz), "--mps-hands", str(csv), "--vrs", str(vrs),
                 "--out", str(tmp_path / "x.npz")]) == 2


def test_mps_hands_v1_has_no_usable_rows(aria_dir: Path) -> None:
    from egoallo_ros.hands.observations import aria_wrists_along

    v1 = read_wrist_and_palm_poses(aria_dir / "mps_sample" / "hand_tracking"
                                   / "wrist_and_palm_poses.csv")
    t = v1.stamps_ns[:5]
    T = np.tile([1.0, 0, 0, 0, 0, 0, 0], (5, 1))
    assert not aria_wrists_along(v1, t, T, T[0]).valid.any()  # the wrist cost needs normals


def test_aria_to_bag_writes_mps_wrists(tmp_path: Path, aria_dir: Path) -> None:
    from egoallo_ros.io import bags
    from egoallo_ros.io.aria_bag import aria_to_bag

    report = aria_to_bag(aria_dir / "mps_sample", tmp_path / "aria.mcap", progress=False)
    csv = read_wrist_and_palm_poses(aria_dir / "mps_sample" / "hand_tracking"
                                    / "wrist_and_palm_poses_v2.csv")
    inside = (csv.stamps_ns >= report.start_ns) & (csv.stamps_ns <= report.end_ns)
    assert report.counts[bags.MPS_WRIST_PALM] == int(inside.sum()) > 100
    msgtype, count, latched = bags.bag_summary(tmp_path / "aria.mcap")[bags.MPS_WRIST_PALM]
    assert msgtype == "std_msgs/msg/Float64MultiArray" and not latched
    got = bags.read_wrist_palm(tmp_path / "aria.mcap")
    assert got is not None
    np.testing.assert_array_equal(got.stamps_ns, csv.stamps_ns[inside])
    np.testing.assert_array_equal(got.confidence, csv.confidence[inside])
    np.testing.assert_array_equal(got.wrist, csv.wrist[inside])
    np.testing.assert_array_equal(got.palm, csv.palm[inside])
    np.testing.assert_array_equal(got.palm_normal, csv.palm_normal[inside])
    assert (got.confidence[:, 1] > 0.7).sum() >= 3  # the walk's confident right wrist


@pytest.fixture(scope="module")
def tail_bag(tmp_path_factory: pytest.TempPathFactory, aria_dir: Path) -> Path:
    """aria-to-bag (with the VRS: CPF, /tf_static) of the sample's last 3 s: the confident rows."""
    tmp_path = tmp_path_factory.mktemp("mps_tail")
    mps = aria_dir / "mps_sample"
    (tmp_path / "mps" / "trajectory").mkdir(parents=True)
    (tmp_path / "mps" / "hand_tracking").symlink_to(mps / "hand_tracking")
    for f in (mps / "trajectory").iterdir():
        if f.name != "closed_loop_trajectory.csv":
            (tmp_path / "mps" / "trajectory" / f.name).symlink_to(f)
    lines = (mps / "trajectory" / "closed_loop_trajectory.csv").read_text().splitlines()
    t_us = [int(line.split(",")[1]) for line in lines[1:]]
    (tmp_path / "mps" / "trajectory" / "closed_loop_trajectory.csv").write_text("\n".join(
        [lines[0]] + [line for line, t in zip(lines[1:], t_us) if t >= t_us[-1] - 3_000_000])
        + "\n")
    bag = tmp_path / "aria.mcap"
    assert main(["aria-to-bag", "--mps", str(tmp_path / "mps"), "--vrs",
                 str(aria_dir / "aea" / "recording.vrs"), "--out", str(bag),
                 "--no-progress"]) == 0
    return bag


def _bag_observed(aria_dir: Path, bag: Path) -> dict[int, np.ndarray]:
    """Output stamp → world right wrist of each confident MPS row, via the bag's own CPF."""
    from egoallo_ros.io import bags

    T_device_cpf = bags.read_T_device_cpf(bag)
    assert T_device_cpf is not None
    traj = load_trajectory(bag)
    observed = _observed(aria_dir, traj, T_device_cpf)
    assert len(observed) >= 3
    return {int(traj.timestamps_ns[k + 1]): w for k, w in observed}


def test_mps_wrists_from_a_bag_guide_estimate(tmp_path: Path, aria_dir: Path,
                                              tail_bag: Path) -> None:
    """The bag path: aria-to-bag (with the VRS: CPF, /tf_static), then estimate BAG."""
    from egoallo_ros.io import bags

    bag = tail_bag
    T_device_cpf = bags.read_T_device_cpf(bag)
    assert T_device_cpf is not None
    traj = load_trajectory(bag)
    observed = _observed(aria_dir, traj, T_device_cpf)
    assert len(observed) >= 3
    assert main(["estimate", str(bag), "--steps", "3", "--guidance", "post", "--mps-hands",
                 str(bag), "--out", str(tmp_path / "mps.npz")]) == 0
    joints = np.load(tmp_path / "mps.npz")["joints_world"][0]
    err = np.array([np.linalg.norm(joints[k, RIGHT_WRIST_52] - w) for k, w in observed])
    assert err.max() < 0.08, err


def _right_wrists(bag: Path) -> dict[int, np.ndarray]:
    """Stamp → position of every /teleop/right_wrist_pose the estimator wrote into `bag`."""
    from egoallo_ros.io import bags
    from egoallo_ros.io import ros_convert as rc

    out = {}
    with bags.open_bag(bag) as reader:
        for conn, _, raw in bags.iter_messages(reader, [rc.OutputNames().topic(
                "teleop_right_wrist")]):
            msg = bags.deserialize(raw, conn.msgtype, bag)
            p = msg.pose.position
            out[rc.stamp_ns(msg.header.stamp)] = np.array([p.x, p.y, p.z])
    return out


def _errors(wrists: dict[int, np.ndarray], observed: dict[int, np.ndarray]) -> np.ndarray:
    return np.array([np.linalg.norm(wrists[s] - w) for s, w in observed.items()])


def test_process_bag_streams_mps_wrists(tmp_path: Path, aria_dir: Path, tail_bag: Path
                                        ) -> None:
    """process-bag --hand-source mps: the streamed right wrist goes to the confident MPS rows.

    The same bag, seed and windows with hand_source images (the bag has no image detections,
    so: no hand observations) is the comparison; a window whose frames have a confident row
    says so in its /diagnostics (`wrist_frames`).
    """
    from egoallo_ros.io import bags
    from egoallo_ros.pipeline.process_bag import process_bag
    from egoallo_ros.pipeline.stream import StreamConfig

    observed = _bag_observed(aria_dir, tail_bag)
    config = StreamConfig(steps=3, warm_steps=2, hop=32, guidance="post")
    runs = {}
    for source in ("images", "mps"):
        out = tmp_path / f"{source}.mcap"
        report = process_bag(tail_bag, out, config, hand_source=source, progress=False)
        assert report.frames == len(load_trajectory(tail_bag)) - 1
        runs[source] = _right_wrists(out)
    plain, guided = _errors(runs["images"], observed), _errors(runs["mps"], observed)
    assert guided.max() < 0.08, guided
    assert guided.mean() < 0.5 * plain.mean(), (guided, plain)
    with bags.open_bag(tmp_path / "mps.mcap") as reader:
        wrist_frames = [
            int(kv.value) for conn, _, raw in bags.iter_messages(reader, ["/diagnostics"])
            for st in bags.deserialize(raw, conn.msgtype).status for kv in st.values
            if kv.key == "wrist_frames"]
    assert len(wrist_frames) == report.windows and sum(wrist_frames) >= len(observed)
    with pytest.raises(ValueError, match="acts through the guidance"):
        process_bag(tail_bag, tmp_path / "x.mcap", StreamConfig(), hand_source="mps")


def test_estimator_node_streams_mps_wrists_over_dds(aria_dir: Path, tail_bag: Path) -> None:
    """The real graph over loopback DDS (player → pose node → estimator, hand_source mps).

    The MPS rows reach the estimator node as the bag's std_msgs/Float64MultiArray messages,
    every one decoded and used; the published right wrist goes to the confident rows, placed
    in the world with the frames' own CPF poses (the pose node's 30 Hz grid, not the bag's).
    """
    pytest.importorskip("rclpy")
    from egoallo_ros.io import bags
    from egoallo_ros.nodes import replay

    result = replay.run_replay(tail_bag, steps=3, seed=0, hop=32, guidance="post",
                               mps_hands=True, timeout_s=600.0)
    counts = result.estimator_counts
    rows = bags.read_wrist_palm(tail_bag)
    assert rows is not None
    assert counts["wrists_received"] == counts["wrists_used"] == len(rows.stamps_ns), counts
    assert counts["wrists_dropped_invalid"] == counts["wrists_dropped_queue_full"] == 0, counts
    assert "hands_received" not in counts  # hand_source mps: no image hand subscriptions
    frames = sorted(result.frames, key=lambda f: f.timestamp_ns)
    stamps = np.array([f.timestamp_ns for f in frames], dtype=np.int64)
    Ts = np.stack([f.T_world_cpf for f in frames])
    # Poses 1..N of this trajectory are the published frames (`_observed` indexes frames so).
    traj = CpfTrajectory(np.concatenate([[stamps[0] - 1], stamps]), np.concatenate([Ts[:1], Ts]),
                         0.0)
    T_device_cpf = bags.read_T_device_cpf(tail_bag)
    assert T_device_cpf is not None
    observed = _observed(aria_dir, traj, T_device_cpf)
    assert len(observed) >= 3
    err = np.array([np.linalg.norm(frames[k].joints_world[RIGHT_WRIST_52] - w)
                    for k, w in observed])
    assert err.max() < 0.08, err


def test_estimator_node_wrist_rows_are_decoded_queued_or_counted(ros_context: object) -> None:
    """hand_source mps: a row of the bag layout is queued; a malformed one is a counted drop.

    The node has no worker thread, so the queue keeps what arrived; at `max_queue` the oldest row
    goes (counted). `hand_source` takes only its choices.
    """
    rclpy_parameter = pytest.importorskip("rclpy.parameter")
    from std_msgs.msg import Float64MultiArray

    from egoallo_ros.io import ros_convert as rc
    from egoallo_ros.nodes.common import ParameterValueError
    from egoallo_ros.nodes.estimator_node import EstimatorNode

    def node(**params: object) -> EstimatorNode:
        return EstimatorNode(context=ros_context, estimator_factory=lambda n: None,
                             start_worker=False,
                             parameter_overrides=[rclpy_parameter.Parameter(k, value=v)
                                                  for k, v in params.items()])

    with pytest.raises(ParameterValueError, match=r"'hand_source' must be one of"):
        node(hand_source="camera")
    est = node(guidance="post", use_hands=True, hand_source="mps", max_queue=2)
    try:
        good = rc.wrist_palm_array(5_000_000_000, np.array([0.9, -1.0]), np.ones((2, 3)),
                                   np.ones((2, 3)), np.full((2, 3), np.nan)).data
        for data in (good[:-1], np.concatenate([[0.5], good[1:]])):  # short, fractional stamp
            est._on_wrist(Float64MultiArray(data=data.tolist()))
        assert est.counts["wrists_dropped_invalid"] == 2 and not est._queue
        for _ in range(3):
            est._on_wrist(Float64MultiArray(data=good.tolist()))
        assert [k for k, _ in est._queue] == ["wrist", "wrist"]
        assert est.counts["wrists_received"] == 5
        assert est.counts["wrists_dropped_queue_full"] == 1
        stamp, confidence, wrist, _, normal = est._queue[0][1]
        assert stamp == 5_000_000_000 and confidence.tolist() == [0.9, -1.0]
        assert wrist.shape == (2, 3) and np.isnan(normal).all()
        assert "hands_received" not in est.counts  # no image hand subscriptions
    finally:
        est.destroy_node()
