"""
Small numpy rotation helpers for the data pipeline (float64, batched over leading dims).

Why numpy and not `egoallo_ros.geometry` (torch): preprocessing runs once on the CPU over
~350k frames and mixes with scipy; numpy keeps it simple and fast. Conventions match the
geometry package: Hamilton `wxyz` quaternions with w >= 0, `wxyz_xyz` 7-vectors.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit wxyz quaternions (..., 4) with w >= 0."""
    shape = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # xyzw
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=-1)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(shape + (4,))


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Wxyz quaternions (..., 4) (normalized here) -> rotation matrices (..., 3, 3)."""
    shape = q.shape[:-1]
    q = q.reshape(-1, 4)
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix().reshape(shape + (3, 3))


def axis_angle_to_mat(aa: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3) -> rotation matrices (..., 3, 3)."""
    shape = aa.shape[:-1]
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(shape + (3, 3))


def mat_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle vectors (..., 3)."""
    shape = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(shape + (3,))


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """
    Minimal rotations (..., 3, 3) taking directions a (..., 3) onto directions b (..., 3).

    Antiparallel inputs rotate by pi about an axis perpendicular to a.
    """
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * b, axis=-1, keepdims=True)
    angle = np.arctan2(s, c)
    # Fallback axis for (anti)parallel vectors: any perpendicular of a.
    alt = np.cross(a, np.array([1.0, 0.0, 0.0]))
    alt2 = np.cross(a, np.array([0.0, 1.0, 0.0]))
    alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) > 1e-3, alt, alt2)
    axis = np.where(s > 1e-9, axis / np.maximum(s, 1e-12), alt / np.linalg.norm(
        alt, axis=-1, keepdims=True))
    return axis_angle_to_mat(axis * angle)


def slerp_mat(R0: np.ndarray, R1: np.ndarray, t: float) -> np.ndarray:
    """Geodesic interpolation between rotation matrices (..., 3, 3); t=0 gives R0."""
    rel = np.swapaxes(R0, -1, -2) @ R1
    return R0 @ axis_angle_to_mat(t * mat_to_axis_angle(rel))


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about +Y by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(np.shape(angle) + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 1, 1] = 1.0
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def se3_from_rt(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> wxyz_xyz (..., 7)."""
    return np.concatenate([mat_to_quat(R), p], axis=-1)


def se3_to_rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wxyz_xyz (..., 7) -> rotation (..., 3, 3) and translation (..., 3)."""
    return quat_to_mat(T[..., :4]), T[..., 4:]


def se3_relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_w_a^-1 T_w_b for wxyz_xyz arrays (..., 7)."""
    Ra, pa = se3_to_rt(T_w_a)
    Rb, pb = se3_to_rt(T_w_b)
    RaT = np.swapaxes(Ra, -1, -2)
    return se3_from_rt(RaT @ Rb, np.einsum("...ab,...b->...a", RaT, pb - pa))
