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

"""
Project Aria MPS and VRS inputs: device trajectory, calibration, CPF trajectory.

Conventions: poses are wxyz_xyz 7-vectors (quaternion w, x, y, z; translation in metres),
``T_a_b`` maps b coordinates to a; timestamps are int64 nanoseconds of device (tracking) time.
``T_world_cpf = T_world_device · T_device_cpf``; the Aria device frame is the left SLAM camera.

The MPS CSV is parsed here with pandas (exact columns checked against the real file); the VRS
factory calibration needs ``projectaria_tools`` (imported lazily so the CSV path works without
it). SE(3) maths is a few numpy lines local to this module: this io layer stays numpy-only,
while ``egoallo_ros.geometry`` is torch.

Rate: closed-loop poses are about 1 kHz. The reference subsamples with a stride of
``int(fps // 30)`` (fps = number of poses / duration; 33 here, so about 30.3 Hz) and no
interpolation: :func:`subsample_stride`. :func:`resample_slerp` gives an exact rate instead
(linear translation, slerp rotation at uniform stamps).
"""

from __future__ import annotations

from dataclasses import dataclass
import json
from pathlib import Path
from typing import Any, Literal

import numpy as np

from egoallo_ros.geometry.numpy_se3 import pose_from_matrix, quat_slerp, se3_compose
from egoallo_ros.io.floor import estimate_floor_z, find_points_file
from egoallo_ros.io.trajectory import CpfTrajectory, validate_poses, validate_timestamps

TRAJECTORY_COLUMNS = ("tracking_timestamp_us", "tx_world_device", "ty_world_device",
                      "tz_world_device", "qw_world_device", "qx_world_device",
                      "qy_world_device", "qz_world_device")

# --- trajectory ------------------------------------------------------------------------------


@dataclass
class DeviceTrajectory:
    """MPS device poses: ``T_world_device`` (N, 7) wxyz_xyz at ``timestamps_ns`` (N,)."""

    timestamps_ns: np.ndarray
    T_world_device: np.ndarray

    def __post_init__(self) -> None:
        validate_timestamps(self.timestamps_ns)
        validate_poses(self.T_world_device, "T_world_device")
        if self.T_world_device.shape[0] != self.timestamps_ns.shape[0]:
            raise ValueError("T_world_device and timestamps_ns differ in length")

    def __len__(self) -> int:
        return int(self.timestamps_ns.shape[0])

    @property
    def fps(self) -> float:
        """Pose rate as the reference computes it: number of poses / (last - first) stamp."""
        return pose_rate(self.timestamps_ns)


def pose_rate(timestamps_ns: np.ndarray) -> float:
    """The reference's rate of a pose stream: number of poses / (last - first) stamp, Hz."""
    t = timestamps_ns
    return len(t) / ((t[-1] - t[0]) * 1e-9)


def read_closed_loop_trajectory(path: Path | str) -> DeviceTrajectory:
    """
    Read an MPS ``closed_loop_trajectory.csv`` (``open_loop_trajectory.csv`` works too).

    Uses ``tracking_timestamp_us`` (device time) and ``t?/q?_world_device``; the other columns
    (velocities, gravity, quality, UTC) are ignored, as in the reference.
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MPS trajectory not found: {path}")
    try:  # pandas' parser errors and non-numeric cells say nothing of the file
        df = pd.read_csv(path, usecols=lambda c: c in TRAJECTORY_COLUMNS)
        missing = [c for c in TRAJECTORY_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"missing columns {missing}; is this an MPS trajectory CSV?")
        if len(df) == 0:
            raise ValueError("no poses")
        t_ns = df["tracking_timestamp_us"].to_numpy(np.int64) * 1000
        q = df[["qw_world_device", "qx_world_device", "qy_world_device",
                "qz_world_device"]].to_numpy(np.float64)
        t = df[["tx_world_device", "ty_world_device", "tz_world_device"]].to_numpy(np.float64)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    q = q / np.linalg.norm(q, axis=1, keepdims=True)  # CSV rounding (9 decimals)
    try:
        return DeviceTrajectory(t_ns, np.concatenate([q, t], axis=1))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def stride(timestamps_ns: np.ndarray, target_hz: float = 30.0) -> int:
    """The reference's subsampling stride ``int(fps // target_hz)`` (fps: `pose_rate`)."""
    return max(1, int(pose_rate(timestamps_ns) // target_hz))


def subsample_stride(traj: DeviceTrajectory, target_hz: float = 30.0) -> DeviceTrajectory:
    """Subsample like the reference: every `stride`-th pose, no interpolation."""
    step = stride(traj.timestamps_ns, target_hz)
    return DeviceTrajectory(traj.timestamps_ns[::step], traj.T_world_device[::step])


def resample_slerp(traj: DeviceTrajectory, rate_hz: float = 30.0) -> DeviceTrajectory:
    """Resample at exactly ``rate_hz`` from the first stamp (lerp translation, slerp rotation)."""
    if rate_hz <= 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    t = traj.timestamps_ns
    period_ns = 1e9 / rate_hz
    n = int(np.floor((t[-1] - t[0]) / period_ns)) + 1
    t_new = t[0] + np.round(np.arange(n) * period_ns).astype(np.int64)
    i1 = np.clip(np.searchsorted(t, t_new, side="right"), 1, len(t) - 1)
    i0 = i1 - 1
    s = np.clip((t_new - t[i0]) / (t[i1] - t[i0]).astype(np.float64), 0.0, 1.0)
    T = traj.T_world_device
    q = quat_slerp(T[i0, :4], T[i1, :4], s)
    p = T[i0, 4:] + s[:, None] * (T[i1, 4:] - T[i0, 4:])
    return DeviceTrajectory(t_new, np.concatenate([q, p], axis=1))


# --- calibration ----------------------------------------------------------------------------


def _sophus_to_pose(T: Any) -> np.ndarray:
    """projectaria_tools SE3 to wxyz_xyz (via the matrix, independent of quaternion order)."""
    return pose_from_matrix(np.asarray(T.to_matrix()))


def load_device_calibration(vrs_path: Path | str) -> Any:
    """Return the factory ``DeviceCalibration`` stored in a VRS recording (projectaria_tools)."""
    from projectaria_tools.core import data_provider

    vrs_path = Path(vrs_path)
    if not vrs_path.is_file():
        raise FileNotFoundError(f"VRS file not found: {vrs_path}")
    provider = data_provider.create_vrs_data_provider(str(vrs_path))
    if provider is None:
        raise ValueError(f"{vrs_path}: cannot open as an Aria VRS recording")
    calib = provider.get_device_calibration()
    if calib is None:
        raise ValueError(f"{vrs_path}: recording has no device calibration")
    return calib


def T_device_cpf_from_calibration(calib: Any) -> np.ndarray:
    """
    ``T_device_cpf`` (7,) from a DeviceCalibration (the reference's source of the CPF).

    MPS ``online_calibration.jsonl`` does not carry the CPF (only IMU and camera records), so
    the factory calibration of a VRS is needed.
    """
    return _sophus_to_pose(calib.get_transform_device_cpf())


def T_device_camera_from_calibration(calib: Any, label: str = "camera-rgb") -> np.ndarray:
    """``T_device_camera`` (7,) for a camera label (``camera-rgb``, ``camera-slam-left``...)."""
    cam = camera_calibration(calib, label)
    return _sophus_to_pose(cam.get_transform_device_camera())


def camera_calibration(calib: Any, label: str = "camera-rgb") -> Any:
    """Return the projectaria ``CameraCalibration`` (FisheyeRadTanThinPrism) of ``label``."""
    cam = calib.get_camera_calib(label)
    if cam is None:
        raise ValueError(f"no camera {label!r} in calibration "
                         f"(has {list(calib.get_camera_labels())})")
    return cam


def read_online_camera_extrinsics(path: Path | str, label: str = "camera-rgb",
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """
    ``(timestamps_ns, T_device_camera (N, 7))`` from MPS ``online_calibration.jsonl``.

    Each record's ``T_Device_Camera`` has ``Translation`` and ``UnitQuaternion`` as
    ``[w, [x, y, z]]``. The file has no CPF entry.
    """
    stamps, poses = [], []
    with Path(path).open() as f:
        for line in f:
            if not line.strip():
                continue
            rec = json.loads(line)
            for cam in rec.get("CameraCalibrations", []):
                if cam.get("Label") == label:
                    T = cam["T_Device_Camera"]
                    w, (x, y, z) = T["UnitQuaternion"]
                    q = np.array([w, x, y, z], dtype=np.float64)
                    poses.append(np.concatenate([q / np.linalg.norm(q), T["Translation"]]))
                    stamps.append(int(rec["tracking_timestamp_us"]) * 1000)
    if not poses:
        raise ValueError(f"{path}: no online calibration records for {label!r}")
    return np.asarray(stamps, dtype=np.int64), np.asarray(poses)


# --- CPF trajectory ---------------------------------------------------------------------------


def cpf_from_device(traj: DeviceTrajectory, T_device_cpf: np.ndarray,
                    floor_z: float) -> CpfTrajectory:
    """``T_world_cpf = T_world_device · T_device_cpf`` for every pose."""
    T = se3_compose(traj.T_world_device, np.asarray(T_device_cpf, dtype=np.float64)[None])
    return CpfTrajectory(traj.timestamps_ns.copy(), T, floor_z)


def load_cpf_trajectory(slam_dir: Path | str, T_device_cpf: np.ndarray,
                        resample: Literal["stride", "slerp", "none"] = "stride",
                        rate_hz: float = 30.0, floor_seed: int = 0,
                        floor_min_points: int = 1000) -> CpfTrajectory:
    """
    Load an MPS SLAM dir into a CPF trajectory with the reference's floor estimate.

    ``slam_dir`` holds ``closed_loop_trajectory.csv`` and the point cloud; ``T_device_cpf`` is
    (7,) wxyz_xyz, e.g. from :func:`T_device_cpf_from_calibration`. ``resample`` is
    ``'stride'`` (the reference), ``'slerp'`` (exactly ``rate_hz``) or ``'none'`` (~1 kHz).
    ``floor_seed`` seeds the floor RANSAC; below ``floor_min_points`` strictly filtered points
    the floor is fitted on the less-filtered set (0: the reference exactly; see
    ``floor.fit_floor``).
    """
    slam_dir = Path(slam_dir)
    traj = read_closed_loop_trajectory(slam_dir / "closed_loop_trajectory.csv")
    if resample == "stride":
        traj = subsample_stride(traj, rate_hz)
    elif resample == "slerp":
        traj = resample_slerp(traj, rate_hz)
    elif resample != "none":
        raise ValueError(f"resample must be 'stride', 'slerp' or 'none', got {resample!r}")
    floor_z = estimate_floor_z(find_points_file(slam_dir), seed=floor_seed,
                               min_points=floor_min_points)
    return cpf_from_device(traj, T_device_cpf, floor_z)


# --- MPS hand tracking: wrist and palm poses (§8.5) -------------------------------------------


@dataclass(frozen=True)
class WristPalmSamples:
    """MPS wrist/palm estimates in the device frame, per CSV row and side (0 left, 1 right).

    stamps_ns (M,); confidence (M, 2) (−1 = not tracked); wrist, palm (M, 2, 3) metres;
    palm_normal (M, 2, 3) unit, NaN where the file has no normals (v1 files).
    """

    stamps_ns: np.ndarray
    confidence: np.ndarray
    wrist: np.ndarray
    palm: np.ndarray
    palm_normal: np.ndarray


def read_wrist_and_palm_poses(path: Path | str) -> WristPalmSamples:
    """Read ``wrist_and_palm_poses.csv`` (v1, or v2 with normals) with pandas.

    Columns as MPS writes them (checked on the sample files): ``tracking_timestamp_us``,
    ``{left,right}_tracking_confidence``, ``t{x,y,z}_{side}_{wrist,palm}_device`` and in v2
    ``n{x,y,z}_{side}_palm_device``.
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"wrist and palm poses not found: {path}")
    df = pd.read_csv(path)
    if "tracking_timestamp_us" not in df.columns:
        raise ValueError(f"{path}: no tracking_timestamp_us column; not an MPS wrist/palm CSV")
    M = len(df)
    conf = np.full((M, 2), -1.0)
    wrist = np.zeros((M, 2, 3))
    palm = np.zeros((M, 2, 3))
    normal = np.full((M, 2, 3), np.nan)
    for s, side in enumerate(("left", "right")):
        col = f"{side}_tracking_confidence"
        if col not in df.columns:
            raise ValueError(f"{path}: missing column {col}")
        conf[:, s] = df[col].to_numpy(np.float64)
        for name, arr in (("wrist", wrist), ("palm", palm)):
            cols = [f"t{a}_{side}_{name}_device" for a in "xyz"]
            arr[:, s] = df[cols].to_numpy(np.float64)
        ncols = [f"n{a}_{side}_palm_device" for a in "xyz"]
        if all(c in df.columns for c in ncols):
            n = df[ncols].to_numpy(np.float64)
            norm = np.linalg.norm(n, axis=-1, keepdims=True)
            normal[:, s] = np.where(norm > 1e-9, n / np.where(norm > 1e-9, norm, 1.0), np.nan)
    order = np.argsort(df["tracking_timestamp_us"].to_numpy(np.int64), kind="stable")
    stamps = df["tracking_timestamp_us"].to_numpy(np.int64)[order] * 1000
    return WristPalmSamples(stamps, conf[order], wrist[order], palm[order], normal[order])
