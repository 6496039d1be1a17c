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

"""Aria MPS/VRS readers, the CPF trajectory container and the floor fit, on the real sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from egoallo_ros.geometry import numpy_se3 as np_se3
from egoallo_ros.io import aria, floor
from egoallo_ros.io.trajectory import CpfTrajectory


@pytest.fixture(scope="module")
def slam_dir(aria_dir: Path) -> Path:
    return aria_dir / "mps_sample" / "trajectory"


@pytest.fixture(scope="module")
def device_traj(slam_dir: Path) -> aria.DeviceTrajectory:
    return aria.read_closed_loop_trajectory(slam_dir / "closed_loop_trajectory.csv")


@pytest.fixture(scope="module")
def calib(aria_dir: Path) -> object:
    pytest.importorskip("projectaria_tools.core.data_provider")
    return aria.load_device_calibration(aria_dir / "aea" / "recording.vrs")


@pytest.fixture(scope="module")
def T_device_cpf(calib: object) -> np.ndarray:
    return aria.T_device_cpf_from_calibration(calib)


def _rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# --- raw trajectory ---------------------------------------------------------------------------

def test_closed_loop_trajectory_matches_sample(device_traj: aria.DeviceTrajectory) -> None:
    """11,517 poses at ~1 kHz over 11.4 s along a 7.67 m walk (data README)."""
    t = device_traj.timestamps_ns
    assert len(device_traj) == 11517
    assert t.dtype == np.int64 and np.all(np.diff(t) > 0)
    assert t[0] == 149_202_610_000  # first tracking_timestamp_us * 1000
    assert (t[-1] - t[0]) * 1e-9 == pytest.approx(11.4, abs=0.05)
    assert 950 < device_traj.fps < 1050
    path = np.linalg.norm(np.diff(device_traj.T_world_device[:, 4:], axis=0), axis=1).sum()
    assert path == pytest.approx(7.67, abs=0.02)
    q0 = device_traj.T_world_device[0, :4]  # CSV qx,qy,qz,qw reordered to w,x,y,z
    np.testing.assert_allclose(q0, [0.523916109, 0.500638545, 0.496952726, -0.477400195],
                               atol=1e-6)


def test_trajectory_agrees_with_projectaria_reader(
        slam_dir: Path, device_traj: aria.DeviceTrajectory) -> None:
    """Our CSV parse and projectaria_tools' reader give the same poses (quaternion order!)."""
    mps = pytest.importorskip("projectaria_tools.core.mps")
    ref = mps.read_closed_loop_trajectory(str(slam_dir / "closed_loop_trajectory.csv"))
    assert len(ref) == len(device_traj)
    for i in (0, 1234, len(ref) - 1):
        M = np.asarray(ref[i].transform_world_device.to_matrix())
        T = device_traj.T_world_device[i]
        np.testing.assert_allclose(_rotmat(T[:4]), M[:3, :3], atol=1e-6)
        np.testing.assert_allclose(T[4:], M[:3, 3], atol=1e-9)
        us = ref[i].tracking_timestamp.total_seconds() * 1e6
        assert device_traj.timestamps_ns[i] == pytest.approx(us * 1000, abs=1000)


def test_stride_subsampling_is_the_reference_rule(device_traj: aria.DeviceTrajectory) -> None:
    """Stride int(fps // 30) = 33, no interpolation: poses are a subset of the input."""
    sub = aria.subsample_stride(device_traj, 30.0)
    assert int(device_traj.fps // 30) == 33
    assert len(sub) == len(range(0, 11517, 33)) == 349
    np.testing.assert_array_equal(sub.T_world_device, device_traj.T_world_device[::33])
    rate = (len(sub) - 1) / ((sub.timestamps_ns[-1] - sub.timestamps_ns[0]) * 1e-9)
    assert 29.5 < rate < 31.0


def test_slerp_resampling_is_exactly_30_hz(device_traj: aria.DeviceTrajectory) -> None:
    """The slerp option gives uniform 30 Hz stamps and poses close to the raw ones."""
    res = aria.resample_slerp(device_traj, 30.0)
    d = np.diff(res.timestamps_ns)
    assert np.all(np.abs(d - 1e9 / 30) <= 1)
    assert res.timestamps_ns[0] == device_traj.timestamps_ns[0]
    assert res.timestamps_ns[-1] <= device_traj.timestamps_ns[-1]
    np.testing.assert_allclose(np.linalg.norm(res.T_world_device[:, :4], axis=1), 1.0)
    # At each new stamp, the nearest raw pose (<= 0.6 ms away) is within 2 mm.
    idx = np.clip(np.searchsorted(device_traj.timestamps_ns, res.timestamps_ns), 0,
                  len(device_traj) - 1)
    err = np.linalg.norm(res.T_world_device[:, 4:] - device_traj.T_world_device[idx, 4:], axis=1)
    assert err.max() < 2e-3


def test_slerp_matches_scipy() -> None:
    """Quaternion slerp agrees with scipy's (w,x,y,z vs x,y,z,w handled)."""
    from scipy.spatial.transform import Rotation, Slerp

    rng = np.random.default_rng(0)
    r = Rotation.random(2, random_state=1)
    s = rng.uniform(0, 1, 20)
    ours = np_se3.quat_slerp(np.roll(r.as_quat()[0], 1)[None], np.roll(r.as_quat()[1], 1)[None], s)
    ref = Slerp([0.0, 1.0], r)(s).as_quat()
    ref_wxyz = np.roll(ref, 1, axis=1)
    np.testing.assert_allclose(np.abs(np.sum(ours * ref_wxyz, axis=1)), 1.0, atol=1e-9)


# --- calibration ------------------------------------------------------------------------------

def test_T_device_cpf_is_plausible(T_device_cpf: np.ndarray, calib: object) -> None:
    """The CPF is a few cm from the device frame (left SLAM camera); the pose is a rotation."""
    assert T_device_cpf.shape == (7,)
    assert np.linalg.norm(T_device_cpf[:4]) == pytest.approx(1.0)
    assert 0.02 < np.linalg.norm(T_device_cpf[4:]) < 0.12
    M = np.asarray(calib.get_transform_device_cpf().to_matrix())
    np.testing.assert_allclose(_rotmat(T_device_cpf[:4]), M[:3, :3], atol=1e-9)
    np.testing.assert_allclose(T_device_cpf[4:], M[:3, 3], atol=1e-12)


def test_rgb_camera_calibration(calib: object, slam_dir: Path) -> None:
    """RGB extrinsics are close to MPS online calibration; the model is the Aria fisheye."""
    T_dc = aria.T_device_camera_from_calibration(calib, "camera-rgb")
    assert np.linalg.norm(T_dc[4:]) < 0.05
    cam = aria.camera_calibration(calib, "camera-rgb")
    assert list(cam.get_image_size()) == [1408, 1408]
    assert "FISHEYE" in str(cam.get_model_name()).upper()
    _, online = aria.read_online_camera_extrinsics(slam_dir / "online_calibration.jsonl")
    # Different devices (the VRS is another recording), same hardware design.
    assert np.linalg.norm(online[0, 4:] - T_dc[4:]) < 0.01
    assert abs(np.dot(online[0, :4], T_dc[:4])) > np.cos(np.deg2rad(5) / 2)
    with pytest.raises(ValueError, match="no camera"):
        aria.camera_calibration(calib, "camera-nope")


def test_se3_helpers_against_matrices() -> None:
    """compose/inverse/from_matrix agree with 4x4 algebra."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)

    def pose(seed: int) -> np.ndarray:
        q = np.roll(Rotation.random(random_state=seed).as_quat(), 1)
        return np.concatenate([q, rng.normal(size=3)])

    def mat(T: np.ndarray) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = _rotmat(T[:4])
        M[:3, 3] = T[4:]
        return M

    a, b = pose(1), pose(2)
    np.testing.assert_allclose(mat(np_se3.se3_compose(a, b)), mat(a) @ mat(b), atol=1e-12)
    np.testing.assert_allclose(mat(np_se3.se3_inverse(a)), np.linalg.inv(mat(a)), atol=1e-12)
    np.testing.assert_allclose(mat(np_se3.pose_from_matrix(mat(a))), mat(a), atol=1e-12)
    R180 = np.diag([1.0, -1.0, -1.0])  # 180 deg about x: the branchy case
    np.testing.assert_allclose(np_se3.matrix_to_quat(R180), [0, 1, 0, 0], atol=1e-12)


# --- CPF trajectory ---------------------------------------------------------------------------

def test_cpf_trajectory(slam_dir: Path, T_device_cpf: np.ndarray,
                        device_traj: aria.DeviceTrajectory) -> None:
    """T_world_cpf = T_world_device · T_device_cpf at ~30 Hz over 11.4 s; floor below head."""
    cpf = aria.load_cpf_trajectory(slam_dir, T_device_cpf)
    assert len(cpf) == 349 and 29.5 < cpf.rate_hz < 31.0
    assert cpf.duration_s == pytest.approx(11.36, abs=0.05)
    assert 7.5 < cpf.path_length_m() < 8.2  # CPF swings a little more than the device
    back = np_se3.se3_compose(cpf.T_world_cpf, np_se3.se3_inverse(T_device_cpf)[None])
    np.testing.assert_allclose(back[:, 4:], device_traj.T_world_device[::33, 4:], atol=1e-9)
    dist = np.linalg.norm(cpf.T_world_cpf[:, 4:] - device_traj.T_world_device[::33, 4:], axis=1)
    np.testing.assert_allclose(dist, np.linalg.norm(T_device_cpf[4:]), atol=1e-9)
    head = np.median(device_traj.T_world_device[:, 6])
    assert 1.4 < head - cpf.floor_z < 1.8
    again = aria.load_cpf_trajectory(slam_dir, T_device_cpf)
    np.testing.assert_array_equal(again.T_world_cpf, cpf.T_world_cpf)
    assert again.floor_z == cpf.floor_z
    slerp = aria.load_cpf_trajectory(slam_dir, T_device_cpf, resample="slerp")
    assert slerp.rate_hz == pytest.approx(30.0, abs=1e-6)


def test_cpf_trajectory_npz_round_trip(tmp_path: Path) -> None:
    """save/load keeps every value bit for bit, under the documented keys."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    T = np.concatenate([q / np.linalg.norm(q, axis=1, keepdims=True), rng.normal(size=(5, 3))],
                       axis=1)
    traj = CpfTrajectory(np.arange(5, dtype=np.int64) * 33_000_000, T, -1.5)
    path = traj.save(tmp_path / "traj.npz")
    with np.load(path) as data:
        assert sorted(data.files) == sorted(["timestamps_ns", "Ts_world_cpf", "floor_z"])
    back = CpfTrajectory.load(path)
    np.testing.assert_array_equal(back.timestamps_ns, traj.timestamps_ns)
    np.testing.assert_array_equal(back.T_world_cpf, traj.T_world_cpf)
    assert back.floor_z == -1.5 and back.timestamps_ns.dtype == np.int64


def test_cpf_trajectory_validation(tmp_path: Path) -> None:
    """Malformed trajectories fail with messages that say what is wrong."""
    T = np.tile([1.0, 0, 0, 0, 0, 0, 0], (3, 1))
    t = np.array([0, 1, 2], dtype=np.int64)
    bad = T.copy()
    bad[1, 5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        CpfTrajectory(t, bad, 0.0)
    with pytest.raises(ValueError, match="strictly increasing at index 2"):
        CpfTrajectory(np.array([0, 5, 5], dtype=np.int64), T, 0.0)
    with pytest.raises(ValueError, match=r"shape \(T, 7\)"):
        CpfTrajectory(t, T[:, :6], 0.0)
    with pytest.raises(ValueError, match="3 poses but timestamps_ns has 2"):
        CpfTrajectory(t[:2], T, 0.0)
    with pytest.raises(ValueError, match="int64"):
        CpfTrajectory(t.astype(np.float64), T, 0.0)
    with pytest.raises(ValueError, match="norm"):
        CpfTrajectory(t, T * 2.0, 0.0)
    with pytest.raises(ValueError, match="floor_z"):
        CpfTrajectory(t, T, float("nan"))
    np.savez(tmp_path / "x.npz", timestamps_ns=t, floor_z=0.0)
    with pytest.raises(ValueError, match="missing keys \\['Ts_world_cpf'\\]"):
        CpfTrajectory.load(tmp_path / "x.npz")


# --- floor ------------------------------------------------------------------------------------

def test_point_reader_and_filters(slam_dir: Path) -> None:
    """99,472 points; the two reference filters keep what their thresholds say."""
    pts = floor.read_points(floor.find_points_file(slam_dir))
    assert len(pts) == 99472 and pts.positions.shape == (99472, 3)
    strict = floor.filter_points_from_confidence(pts, *floor.FILTERED_THRESHOLDS)
    loose = floor.filter_points_from_confidence(pts, *floor.LESS_FILTERED_THRESHOLDS)
    assert 0 < len(strict) < len(loose) < len(pts)
    assert np.all(strict.inv_dist_std < 1e-4) and np.all(strict.dist_std < 5e-3)
    assert np.all(loose.inv_dist_std < 1e-3) and np.all(loose.dist_std < 0.05)


def test_floor_on_sample(slam_dir: Path, device_traj: aria.DeviceTrajectory) -> None:
    """
    The floor is 1.4-1.8 m under the median device height, the same for any seed.

    The sample's strict set has only 72 points, so the default falls back to the less-filtered
    set; the reference-exact fit climbs to a raised surface via its noise-cluster retry.
    """
    path = floor.find_points_file(slam_dir)
    head = float(np.median(device_traj.T_world_device[:, 6]))
    fit = floor.fit_floor(path, seed=0)
    assert fit.fallback and fit.thresholds == floor.LESS_FILTERED_THRESHOLDS
    assert 1.4 < head - fit.floor_z < 1.8
    assert floor.fit_floor(path, seed=0) == fit
    assert {floor.fit_floor(path, seed=s).floor_z for s in (1, 2, 3)} == {fit.floor_z}
    exact = floor.fit_floor(path, seed=0, min_points=0)
    assert not exact.fallback and exact.num_points == 72 and exact.noise_retries > 0
    assert head - exact.floor_z < 0.5  # the reference's answer on this sparse set


def test_ransac_quirks_on_synthetic_heights() -> None:
    """Trim slice, range-fraction candidates, noise-cluster retry, median of inliers."""
    rng = np.random.default_rng(1)
    floor_pts = rng.normal(0.0, 0.002, 400)
    walls = rng.uniform(0.1, 2.5, 2000)
    lonely = np.array([-0.60, -0.595])  # 2 points: a "noise cluster" below the floor
    z = np.concatenate([floor_pts, walls, lonely])
    rng.shuffle(z)
    got = floor.ransac_floor_z(z, seed=0)
    assert abs(got) < 0.003
    _, retries = floor._ransac(z, 0, 10_000, 0.01, 0.075, 3)
    assert retries >= 1
    assert floor.ransac_floor_z(z, seed=0) == got  # deterministic
    # n < 10000: only the largest value is trimmed, so a single high outlier is not used.
    z2 = np.concatenate([np.zeros(10), [100.0]])
    assert floor.ransac_floor_z(z2) == 0.0
    with pytest.raises(ValueError, match="NaN"):
        floor.ransac_floor_z(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="too few points"):
        floor.ransac_floor_z(np.array([0.0, 5.0]))


def test_static_tf_tree_lookup_between_siblings() -> None:
    """CPF → camera through their common parent equals the composed extrinsics; bad input fails."""
    from egoallo_ros.io.tf_tree import StaticTfTree

    rng = np.random.default_rng(3)

    def random_pose() -> np.ndarray:
        q = rng.normal(size=4)
        return np.concatenate([q / np.linalg.norm(q), rng.normal(size=3)])

    T_device_cpf, T_device_camera, T_world_device = random_pose(), random_pose(), random_pose()
    tree = StaticTfTree()
    tree.add("/aria_device", "aria_cpf", T_device_cpf)
    tree.add("aria_device", "aria_camera_rgb_optical", T_device_camera)
    want = np_se3.se3_compose(np_se3.se3_inverse(T_device_camera), T_device_cpf)
    got = tree.lookup("aria_camera_rgb_optical", "aria_cpf")
    assert got is not None
    p = rng.normal(size=3)
    assert np.allclose(np_se3.se3_compose(got, np.concatenate([[1.0, 0, 0, 0], p]))[4:],
                       np_se3.se3_compose(want, np.concatenate([[1.0, 0, 0, 0], p]))[4:])
    # A parent above the device changes nothing; a frame elsewhere is not connected.
    tree.add("world", "aria_device", T_world_device)
    assert np.allclose(tree.lookup("aria_camera_rgb_optical", "aria_cpf")[4:], want[4:])
    assert np.allclose(tree.lookup("aria_cpf", "aria_cpf"), [1, 0, 0, 0, 0, 0, 0])
    assert tree.lookup("aria_cpf", "map") is None
    with pytest.raises(ValueError, match="NaN"):
        tree.add("a", "b", np.full(7, np.nan))
    with pytest.raises(ValueError, match="bad transform"):
        tree.add("a", "a", T_device_cpf)
    tree.add("aria_cpf", "world", T_world_device)  # closes a cycle
    with pytest.raises(ValueError, match="cycle"):
        tree.lookup("aria_cpf", "map")
