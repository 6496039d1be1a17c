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
    """aria-to-bag (with the VRS: CPF, /tf_static) of the sample's last 3 s (the confident rows)."""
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
