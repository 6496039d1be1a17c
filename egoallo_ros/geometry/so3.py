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

"""Batched SO(3) on torch tensors, in the reference's conventions.

Quaternions are Hamilton `wxyz`; every function broadcasts over leading dimensions. The tangent
space is the axis-angle vector ω (3,), with `exp`/`log` as the maps between the two.
"""

from __future__ import annotations

import torch
from torch import Tensor

_EPS = 1e-8


def identity_quat(*shape: int, dtype: torch.dtype = torch.float32,
                  device: torch.device | str | None = None) -> Tensor:
    """Identity rotations, shape (*shape, 4)."""
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def quat_normalize(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4), with w ≥ 0 so that each rotation has one representative."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True).clamp_min(_EPS)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product q1 ⊗ q2 (..., 4): the rotation that applies q2 first, then q1."""
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ),
        dim=-1,
    )


def quat_inverse(q: Tensor) -> Tensor:
    """Inverse of unit quaternions (..., 4): the conjugate."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_apply(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    uv = torch.linalg.cross(u, v, dim=-1)
    return v + 2.0 * (w * uv + torch.linalg.cross(u, uv, dim=-1))


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4); q is normalized first."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True).clamp_min(_EPS)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: Tensor) -> Tensor:
    """Unit quaternions (..., 4), w ≥ 0, from rotation matrices (..., 3, 3).

    Uses the largest of the four squared components as the pivot (Shepperd's method), so it stays
    accurate near 180° where the trace formula divides by ~0.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4·q_i² for each component; the largest one is safe to divide by.
    sq = torch.stack(
        (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22),
        dim=-1,
    )
    r21_m_r12 = m[..., 2, 1] - m[..., 1, 2]
    r02_m_r20 = m[..., 0, 2] - m[..., 2, 0]
    r10_m_r01 = m[..., 1, 0] - m[..., 0, 1]
    r10_p_r01 = m[..., 1, 0] + m[..., 0, 1]
    r02_p_r20 = m[..., 0, 2] + m[..., 2, 0]
    r21_p_r12 = m[..., 2, 1] + m[..., 1, 2]
    candidates = torch.stack(
        (
            torch.stack((sq[..., 0], r21_m_r12, r02_m_r20, r10_m_r01), dim=-1),
            torch.stack((r21_m_r12, sq[..., 1], r10_p_r01, r02_p_r20), dim=-1),
            torch.stack((r02_m_r20, r10_p_r01, sq[..., 2], r21_p_r12), dim=-1),
            torch.stack((r10_m_r01, r02_p_r20, r21_p_r12, sq[..., 3]), dim=-1),
        ),
        dim=-2,
    )
    best = sq.argmax(dim=-1, keepdim=True)
    q = torch.gather(candidates, -2, best[..., None].expand(best.shape[:-1] + (1, 4)))[..., 0, :]
    return quat_normalize(q)


def skew(v: Tensor) -> Tensor:
    """Cross-product matrices [v]× (..., 3, 3) from vectors (..., 3): [v]× u = v × u."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), dim=-1).reshape(v.shape[:-1] + (3, 3))


def so3_exp(omega: Tensor) -> Tensor:
    """Quaternions (..., 4) from axis-angle vectors ω (..., 3)."""
    theta_sq = (omega * omega).sum(-1, keepdim=True)
    theta = torch.sqrt(theta_sq.clamp_min(_EPS * _EPS))
    small = theta_sq < 1e-8
    half = 0.5 * theta
    # Taylor expansions keep the gradient finite at ω = 0.
    real = torch.where(small, 1.0 - theta_sq / 8.0, torch.cos(half))
    imag_scale = torch.where(small, 0.5 - theta_sq / 48.0, torch.sin(half) / theta)
    return torch.cat((real, imag_scale * omega), dim=-1)


def so3_log(q: Tensor) -> Tensor:
    """Axis-angle vectors ω (..., 3), |ω| ≤ π, from unit quaternions (..., 4)."""
    q = torch.where(q[..., :1] < 0, -q, q)
    w = q[..., :1].clamp(-1.0, 1.0)
    v = q[..., 1:]
    norm_v = torch.linalg.norm(v, dim=-1, keepdim=True)
    small = norm_v < 1e-6
    # atan2 is accurate for every angle, including near π where acos(w) is not.
    scale = torch.where(
        small,
        2.0 / w.clamp_min(_EPS) * (1.0 - norm_v * norm_v / (3.0 * w * w).clamp_min(_EPS)),
        2.0 * torch.atan2(norm_v, w) / norm_v.clamp_min(_EPS),
    )
    return scale * v


def so3_matrix_exp(omega: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3)."""
    return quat_to_matrix(so3_exp(omega))


def project_to_so3(M: Tensor) -> Tensor:
    """Nearest rotation (Frobenius) to each 3×3 matrix (..., 3, 3), via SVD with a det fix."""
    U, _, Vh = torch.linalg.svd(M)
    det = torch.linalg.det(U @ Vh)
    D = torch.ones_like(M[..., 0])
    D[..., 2] = det.sign().where(det != 0, torch.ones_like(det))
    return (U * D[..., None, :]) @ Vh


def slerp(q0: Tensor, q1: Tensor, t: Tensor | float) -> Tensor:
    """Spherical interpolation between unit quaternions (..., 4) at fraction t (..., ) or scalar.

    Takes the short path (flips q1 when the dot product is negative).
    """
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device)
    if t.dim() < q0.dim():
        t = t[..., None]
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-6
    w0 = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * theta) / sin_theta.clamp_min(_EPS))
    w1 = torch.where(near, t, torch.sin(t * theta) / sin_theta.clamp_min(_EPS))
    return quat_normalize(w0 * q0 + w1 * q1)


def rot_z(psi: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) about +Z by angles ψ (...)."""
    c, s = torch.cos(psi), torch.sin(psi)
    zero, one = torch.zeros_like(psi), torch.ones_like(psi)
    return torch.stack((c, -s, zero, s, c, zero, zero, zero, one), dim=-1).reshape(
        psi.shape + (3, 3)
    )


def forward_yaw(R_world_frame: Tensor) -> Tensor:
    """Yaw ψ (...) of a frame's +Z (forward) axis in the world's x/y plane: atan2(f_y, f_x).

    This is the heading the invariant conditioning removes; it is defined for any orientation
    whose forward axis is not vertical.
    """
    f = R_world_frame[..., :, 2]
    return torch.atan2(f[..., 1], f[..., 0])


def yaw_quat(psi: Tensor) -> Tensor:
    """Quaternions (..., 4) of rotations about +Z by ψ (...)."""
    half = 0.5 * psi
    zero = torch.zeros_like(psi)
    return torch.stack((torch.cos(half), zero, zero, torch.sin(half)), dim=-1)


__all__ = [
    "identity_quat", "quat_normalize", "quat_multiply", "quat_inverse", "quat_apply",
    "quat_to_matrix", "matrix_to_quat", "so3_exp", "so3_log", "so3_matrix_exp",
    "project_to_so3", "skew", "slerp", "rot_z", "forward_yaw", "yaw_quat",
]
