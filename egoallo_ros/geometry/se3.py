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

"""Batched SE(3) as `wxyz_xyz` 7-vectors; `T_a_b` maps points in frame b into frame a.

The tangent order is (v, ω): translation part first, as in the reference's `SE3.log()`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from egoallo_ros.geometry.so3 import (
    matrix_to_quat,
    quat_apply,
    quat_inverse,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    skew,
    so3_exp,
    so3_log,
)


def identity_se3(*shape: int, dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None) -> Tensor:
    """Identity transforms, shape (*shape, 7)."""
    T = torch.zeros(*shape, 7, dtype=dtype, device=device)
    T[..., 0] = 1.0
    return T


def se3_from_rotation_translation(rotation: Tensor, translation: Tensor) -> Tensor:
    """7-vectors from quaternions (..., 4) or matrices (..., 3, 3) and translations (..., 3)."""
    if rotation.shape[-2:] == (3, 3):
        rotation = matrix_to_quat(rotation)
    batch = torch.broadcast_shapes(rotation.shape[:-1], translation.shape[:-1])
    return torch.cat((rotation.expand(batch + (4,)), translation.expand(batch + (3,))), dim=-1)


def se3_compose(T_a_b: Tensor, T_b_c: Tensor) -> Tensor:
    """T_a_c = T_a_b · T_b_c for 7-vectors (..., 7)."""
    q_ab, t_ab = T_a_b[..., :4], T_a_b[..., 4:]
    q_bc, t_bc = T_b_c[..., :4], T_b_c[..., 4:]
    return torch.cat((quat_multiply(q_ab, q_bc), quat_apply(q_ab, t_bc) + t_ab), dim=-1)


def se3_inverse(T_a_b: Tensor) -> Tensor:
    """T_b_a for 7-vectors (..., 7)."""
    q_inv = quat_inverse(T_a_b[..., :4])
    return torch.cat((q_inv, -quat_apply(q_inv, T_a_b[..., 4:])), dim=-1)


def se3_apply(T_a_b: Tensor, p_b: Tensor) -> Tensor:
    """Points p_a (..., 3) from points p_b (..., 3)."""
    return quat_apply(T_a_b[..., :4], p_b) + T_a_b[..., 4:]


def se3_to_matrix(T: Tensor) -> Tensor:
    """Homogeneous matrices (..., 4, 4) from 7-vectors (..., 7)."""
    M = torch.zeros(T.shape[:-1] + (4, 4), dtype=T.dtype, device=T.device)
    M[..., :3, :3] = quat_to_matrix(T[..., :4])
    M[..., :3, 3] = T[..., 4:]
    M[..., 3, 3] = 1.0
    return M


def se3_from_matrix(M: Tensor) -> Tensor:
    """7-vectors (..., 7) from homogeneous (..., 4, 4) or (..., 3, 4) matrices."""
    return torch.cat((matrix_to_quat(M[..., :3, :3]), M[..., :3, 3]), dim=-1)


def _left_jacobian_terms(omega: Tensor) -> tuple[Tensor, Tensor]:
    """Coefficients (a, b) of V = I + a·[ω]× + b·[ω]×², stable near θ = 0."""
    theta_sq = (omega * omega).sum(-1)
    theta = torch.sqrt(theta_sq.clamp_min(1e-16))
    small = theta_sq < 1e-8
    a = torch.where(
        small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / theta_sq.clamp_min(1e-16)
    )
    b = torch.where(
        small, 1.0 / 6.0 - theta_sq / 120.0,
        (theta - torch.sin(theta)) / (theta_sq * theta).clamp_min(1e-16),
    )
    return a, b


def se3_exp(xi: Tensor) -> Tensor:
    """7-vectors (..., 7) from tangent vectors (v, ω) (..., 6)."""
    v, omega = xi[..., :3], xi[..., 3:]
    a, b = _left_jacobian_terms(omega)
    K = skew(omega)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    V = eye + a[..., None, None] * K + b[..., None, None] * (K @ K)
    return torch.cat((so3_exp(omega), (V @ v[..., None])[..., 0]), dim=-1)


def se3_log(T: Tensor) -> Tensor:
    """Tangent vectors (v, ω) (..., 6) from 7-vectors (..., 7)."""
    omega = so3_log(quat_normalize(T[..., :4]))
    a, b = _left_jacobian_terms(omega)
    K = skew(omega)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    V = eye + a[..., None, None] * K + b[..., None, None] * (K @ K)
    v = torch.linalg.solve(V, T[..., 4:, None])[..., 0]
    return torch.cat((v, omega), dim=-1)


__all__ = [
    "identity_se3", "se3_from_rotation_translation", "se3_compose", "se3_inverse", "se3_apply",
    "se3_to_matrix", "se3_from_matrix", "se3_exp", "se3_log",
]
