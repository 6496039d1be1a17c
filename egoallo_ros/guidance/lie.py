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

"""Jacobians of the SO(3)/SE(3) logs that the analytic guidance linearization needs.

Conventions follow `egoallo_ros.geometry`: axis-angle tangents, SE(3) tangents ordered (v, ω).
With Jr/Jl the right/left Jacobians of exp, log(exp(φ)·exp(ε)) ≈ φ + Jr⁻¹(φ)·ε and
log(exp(ε)·exp(φ)) ≈ φ + Jl⁻¹(φ)·ε; those two inverses are all a rotation residual needs.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _inv_coeff(phi: Tensor) -> Tensor:
    """c(θ) = 1/θ² − (1 + cos θ)/(2θ sin θ) (...,), the [φ]×² coefficient of Jr⁻¹.

    Taylor near 0; the angle is clamped just below π where sin θ → 0 (residual angles there are
    a degenerate, sign-ambiguous case anyway).
    """
    theta_sq = (phi * phi).sum(-1)
    theta = torch.sqrt(theta_sq.clamp_min(1e-20)).clamp(max=3.14159)
    small = theta_sq < 1e-6
    safe = torch.where(small, torch.ones_like(theta), theta)
    exact = 1.0 / (safe * safe) - (1.0 + torch.cos(safe)) / (2.0 * safe * torch.sin(safe))
    return torch.where(small, 1.0 / 12.0 + theta_sq / 720.0, exact)


def so3_jr_inv(phi: Tensor) -> Tensor:
    """Jr⁻¹(φ) (..., 3, 3) = I + ½[φ]× + c(θ)[φ]×²."""
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + 0.5 * K + _inv_coeff(phi)[..., None, None] * (K @ K)


def so3_jl_inv(phi: Tensor) -> Tensor:
    """Jl⁻¹(φ) (..., 3, 3) = I − ½[φ]× + c(θ)[φ]×² (= Jr⁻¹(φ)ᵀ)."""
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - 0.5 * K + _inv_coeff(phi)[..., None, None] * (K @ K)


def _so3_jl(phi: Tensor) -> Tensor:
    """Jl(φ) (..., 3, 3) = I + a[φ]× + b[φ]×² with a = (1−cos θ)/θ², b = (θ − sin θ)/θ³."""
    theta_sq = (phi * phi).sum(-1)
    small = theta_sq < 1e-6
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    b = torch.where(small, 1.0 / 6.0 - theta_sq / 120.0,
                    (theta - torch.sin(theta)) / (theta * theta * theta))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_jr(phi: Tensor) -> Tensor:
    """Jr(φ) (..., 3, 3) = Jl(φ)ᵀ: exp(φ + ε) ≈ exp(φ)·exp(Jr(φ)·ε) (axis-angle variables)."""
    return _so3_jl(phi).transpose(-1, -2)


def se3_jl_inv(xi: Tensor) -> Tensor:
    """Jl⁻¹ (..., 6, 6) of SE(3) at xi = (v, ω) (..., 6): log(exp(ε)·exp(ξ)) ≈ ξ + Jl⁻¹·ε.

    Block form [[Jl⁻¹, −Jl⁻¹ Q Jl⁻¹], [0, Jl⁻¹]] with Jl the SO(3) left Jacobian of ω and Q the
    standard translation-rotation coupling block (series near θ = 0).
    """
    v, w = xi[..., :3], xi[..., 3:]
    V, W = skew(v), skew(w)
    theta_sq = (w * w).sum(-1)
    small = theta_sq < 1e-4
    th2 = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    th = torch.sqrt(th2)
    s, c = torch.sin(th), torch.cos(th)
    c1 = torch.where(small, 1.0 / 6.0 - theta_sq / 120.0, (th - s) / (th2 * th))
    c2 = torch.where(small, 1.0 / 24.0 - theta_sq / 720.0,
                     (th2 + 2.0 * c - 2.0) / (2.0 * th2 * th2))
    c3 = torch.where(small, 1.0 / 120.0 - theta_sq / 2520.0,
                     (2.0 * th - 3.0 * s + th * c) / (2.0 * th2 * th2 * th))
    WV, VW = W @ V, V @ W
    WVW = WV @ W
    Q = (0.5 * V + c1[..., None, None] * (WV + VW + WVW)
         + c2[..., None, None] * (W @ WV + VW @ W - 3.0 * WVW)
         + c3[..., None, None] * (WVW @ W + W @ WVW))
    Jinv = so3_jl_inv(w)
    out = torch.zeros(xi.shape[:-1] + (6, 6), dtype=xi.dtype, device=xi.device)
    out[..., :3, :3] = Jinv
    out[..., 3:, 3:] = Jinv
    out[..., :3, 3:] = -Jinv @ Q @ Jinv
    return out


# ------------------------------------------------------------------------------------------
# Few-kernel quaternion ops: the guidance is bound by per-op overhead at these tensor sizes,
# so products and matrices are written as one outer product plus one small matmul.


def _product_table() -> Tensor:
    """C (16, 4): (a ⊗ b)_k = Σ_ij C[4i + j, k] a_i b_j for wxyz Hamilton products."""
    C = torch.zeros(4, 4, 4, dtype=torch.float64)
    # (w1w2 − x1x2 − y1y2 − z1z2, w1x2 + x1w2 + y1z2 − z1y2, ...)
    terms = {
        0: ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),
        1: ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
        2: ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),
        3: ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)),
    }
    for k, lst in terms.items():
        for i, j, s in lst:
            C[i, j, k] = s
    return C.reshape(16, 4)


def _matrix_table() -> Tensor:
    """M (16, 9): R(q) flattened = vec(q qᵀ) @ M for unit wxyz quaternions."""
    M = torch.zeros(4, 4, 9, dtype=torch.float64)
    w, x, y, z = range(4)

    def put(entry: int, pairs: tuple[tuple[int, int, float], ...]) -> None:
        for i, j, s in pairs:
            M[i, j, entry] += s

    put(0, ((w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)))
    put(1, ((x, y, 2), (w, z, -2)))
    put(2, ((x, z, 2), (w, y, 2)))
    put(3, ((x, y, 2), (w, z, 2)))
    put(4, ((w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)))
    put(5, ((y, z, 2), (w, x, -2)))
    put(6, ((x, z, 2), (w, y, -2)))
    put(7, ((y, z, 2), (w, x, 2)))
    put(8, ((w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)))
    return M.reshape(16, 9)


def _skew_table() -> Tensor:
    """E (3, 9): [v]× flattened = v @ E."""
    E = torch.zeros(3, 3, 3, dtype=torch.float64)
    for i, a, b, s in ((2, 0, 1, -1), (1, 0, 2, 1), (2, 1, 0, 1), (0, 1, 2, -1), (1, 2, 0, -1),
                       (0, 2, 1, 1)):
        E[i, a, b] = s
    return E.reshape(3, 9)


_TABLES: dict[tuple[torch.dtype, torch.device], tuple[Tensor, Tensor, Tensor]] = {}


def _tables(ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    key = (ref.dtype, ref.device)
    if key not in _TABLES:
        _TABLES[key] = (_product_table().to(ref), _matrix_table().to(ref),
                        _skew_table().to(ref))
    return _TABLES[key]


def skew(v: Tensor) -> Tensor:
    """[v]× (..., 3, 3) for v (..., 3) as one small matmul (`geometry.skew` takes ten kernels)."""
    return (v @ _tables(v)[2]).reshape(v.shape[:-1] + (3, 3))


def qmul(a: Tensor, b: Tensor) -> Tensor:
    """a ⊗ b (..., 4), broadcasting, as one outer product and one (16 × 4) matmul."""
    C = _tables(a)[0]
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(outer.shape[:-2] + (16,)) @ C


def qconj(q: Tensor) -> Tensor:
    """Conjugate (= inverse for unit quaternions) (..., 4)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def q2m(q: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) (no normalization)."""
    M = _tables(q)[1]
    outer = q[..., :, None] * q[..., None, :]
    return (outer.reshape(outer.shape[:-2] + (16,)) @ M).reshape(q.shape[:-1] + (3, 3))
