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

from .floor import estimate_floor_z, find_points_file
from .trajectory import CpfTrajectory, validate_poses, validate_timestamps

TRAJECTORY_COLUMNS = ("tracking_timestamp_us", "tx_world_device", "ty_world_device",
                      "tz_world_device", "qw_world_device", "qx_world_device",
                      "qy_world_device", "qz_world_device")

# --- numpy SE(3) helpers (wxyz_xyz) ---------------------------------------------------------


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions, broadcast over leading dims."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_apply(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit wxyz quaternions ``q`` (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def se3_compose(T_a_b: np.ndarray, T_b_c: np.ndarray) -> np.ndarray:
    """Return ``T_a_c = T_a_b · T_b_c`` for wxyz_xyz poses (broadcast)."""
    q = quat_multiply(T_a_b[..., :4], T_b_c[..., :4])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    t = quat_apply(T_a_b[..., :4], T_b_c[..., 4:]) + T_a_b[..., 4:]
    return np.concatenate([q, t], axis=-1)


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Return the inverse of wxyz_xyz poses."""
    q_inv = T[..., :4] * np.array([1.0, -1.0, -1.0, -1.0])
    return np.concatenate([q_inv, -quat_apply(q_inv, T[..., 4:])], axis=-1)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit wxyz quaternion with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def pose_from_matrix(T: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform to a wxyz_xyz 7-vector."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return np.concatenate([quat_from_matrix(T[:3, :3]), T[:3, 3]])


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Shortest-path slerp between wxyz quaternions (..., 4) at fractions ``s`` (...)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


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
        return len(self) / ((self.timestamps_ns[-1] - self.timestamps_ns[0]) * 1e-9)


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
    df = pd.read_csv(path, usecols=lambda c: c in TRAJECTORY_COLUMNS)
    missing = [c for c in TRAJECTORY_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; is this an MPS trajectory CSV?")
    if len(df) == 0:
        raise ValueError(f"{path}: no poses")
    t_ns = df["tracking_timestamp_us"].to_numpy(np.int64) * 1000
    q = df[["qw_world_device", "qx_world_device", "qy_world_device",
            "qz_world_device"]].to_numpy(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)  # CSV rounding (9 decimals)
    t = df[["tx_world_device", "ty_world_device", "tz_world_device"]].to_numpy(np.float64)
    return DeviceTrajectory(t_ns, np.concatenate([q, t], axis=1))


def subsample_stride(traj: DeviceTrajectory, target_hz: float = 30.0) -> DeviceTrajectory:
    """Subsample like the reference: every ``int(fps // target_hz)``-th pose, no interpolation."""
    stride = max(1, int(traj.fps // target_hz))
    return DeviceTrajectory(traj.timestamps_ns[::stride], traj.T_world_device[::stride])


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
