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

"""Numpy twins of the torch geometry, float64, for the paths that need no autograd.

Those are the readers, message builders, nodes and the training-data pipeline: they run on the
CPU, mix with scipy, and a torch round-trip per message or per preprocessing step costs more
than the math. Same conventions as the rest of `egoallo_ros.geometry`: Hamilton wxyz
quaternions (w >= 0 where a matrix is converted), wxyz_xyz 7-vectors, `T_a_b` maps b to a;
everything broadcasts over leading dimensions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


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


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit wxyz quaternions (..., 4) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # xyzw
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=-1)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Wxyz quaternions (..., 4), normalized here, -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, 4)
    return Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix().reshape(q.shape[:-1] + (3, 3))


def so3_matrix_exp(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3)."""
    omega = np.asarray(omega, dtype=np.float64)
    flat = omega.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(omega.shape[:-1] + (3, 3))


def so3_matrix_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3), |ω| ≤ π, from rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def pose_from_matrix(T: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform to a wxyz_xyz 7-vector."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return np.concatenate([matrix_to_quat(T[:3, :3]), T[:3, 3]])


def se3_from_rt(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> wxyz_xyz (..., 7)."""
    return np.concatenate([matrix_to_quat(R), p], axis=-1)


def se3_to_rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wxyz_xyz (..., 7) -> rotation (..., 3, 3) and translation (..., 3)."""
    return quat_to_matrix(T[..., :4]), T[..., 4:]


def se3_relative(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_w_a^-1 T_w_b for wxyz_xyz arrays (..., 7)."""
    Ra, pa = se3_to_rt(T_w_a)
    Rb, pb = se3_to_rt(T_w_b)
    RaT = np.swapaxes(Ra, -1, -2)
    return se3_from_rt(RaT @ Rb, np.einsum("...ab,...b->...a", RaT, pb - pa))


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotations (..., 3, 3) taking directions a (..., 3) onto directions b (..., 3).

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
    return so3_matrix_exp(axis * angle)


def slerp_matrix(R0: np.ndarray, R1: np.ndarray, t: float) -> np.ndarray:
    """Geodesic interpolation between rotation matrices (..., 3, 3); t=0 gives R0."""
    rel = np.swapaxes(R0, -1, -2) @ R1
    return R0 @ so3_matrix_exp(t * so3_matrix_log(rel))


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


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray | float) -> np.ndarray:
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
