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

"""Conditioning on head motion: the paper's invariant parameterization and its ablations.

Every parameterization reads, per output frame t, the floor-relative CPF pose `T_world_cpf[t]`
and the relative motion `T_cpf_tm1_cpf_t[t] = T_world_cpf[t-1]⁻¹ · T_world_cpf[t]`, so N+1 poses
give N frames. "3×4" is the top of the homogeneous matrix [R | t], flattened row-major.
"""

from __future__ import annotations

import torch
from torch import Tensor

from egoallo_ros.geometry import forward_yaw, quat_to_matrix, rot_z, se3_compose, se3_inverse
from egoallo_ros.model.config import CondParam


def _three_by_four(R: Tensor, t: Tensor) -> Tensor:
    """[R00 R01 R02 t0 R10 … t2] (..., 12) from R (..., 3, 3) and t (..., 3)."""
    return torch.cat((R, t[..., None]), dim=-1).flatten(-2)


def fourier_encode(x: Tensor, freqs: int) -> Tensor:
    """[x, sin(x·2^k), cos(x·2^k)] channel-major, frequency-minor: (..., D) → (..., D·(1+2F))."""
    coeffs = 2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)
    scaled = (x[..., :, None] * coeffs).flatten(-2)
    return torch.cat((x, torch.sin(scaled), torch.cos(scaled)), dim=-1)


def make_cond_raw(
    cond_param: CondParam,
    T_world_cpf: Tensor,
    T_cpf_tm1_cpf_t: Tensor,
    include_canonicalized_cpf_rotation: bool = True,
    hand_positions_wrt_cpf: Tensor | None = None,
) -> Tensor:
    """The conditioning vector before Fourier encoding, (B, T, D).

    Args:
        T_world_cpf: (B, T, 7) CPF poses with the floor moved to z = 0.
        T_cpf_tm1_cpf_t: (B, T, 7) relative CPF motion into each frame.
        hand_positions_wrt_cpf: optional (B, T, 6) wrist positions in the CPF frame.
    """
    R_world_cpf = quat_to_matrix(T_world_cpf[..., :4])
    p_world_cpf = T_world_cpf[..., 4:]
    R_rel = quat_to_matrix(T_cpf_tm1_cpf_t[..., :4])
    p_rel = T_cpf_tm1_cpf_t[..., 4:]
    absolute = _three_by_four(R_world_cpf, p_world_cpf)
    relative = _three_by_four(R_rel, p_rel)

    if cond_param == "ours":
        # Relative motion + height + gravity-aware orientation with the heading removed: invariant
        # to yaw and to x/y translation of the whole trajectory, and to where the window starts.
        parts = [relative, p_world_cpf[..., 2:3]]
        if include_canonicalized_cpf_rotation:
            R_canon = rot_z(-forward_yaw(R_world_cpf)) @ R_world_cpf
            parts.append(R_canon.flatten(-2))
        cond = torch.cat(parts, dim=-1)
    elif cond_param == "absolute":
        cond = absolute
    elif cond_param == "canonicalized":
        # Canonicalize by the window's first frame: heading and all three position components.
        R0 = rot_z(-forward_yaw(R_world_cpf[..., :1, :, :]))
        R_c = R0 @ R_world_cpf
        p_c = (R0 @ (p_world_cpf - p_world_cpf[..., :1, :])[..., None])[..., 0]
        cond = _three_by_four(R_c, p_c)
    elif cond_param == "absrel":
        cond = torch.cat((absolute, relative), dim=-1)
    elif cond_param == "absrel_global_deltas":
        # R_world_cpf,t · translation(T_rel⁻¹) = p_{t-1} − p_t in world axes.
        delta = (R_world_cpf @ se3_inverse(T_cpf_tm1_cpf_t)[..., 4:, None])[..., 0]
        cond = torch.cat((absolute, R_rel.flatten(-2), delta), dim=-1)
    else:
        raise ValueError(f"unknown cond_param {cond_param!r}")

    if hand_positions_wrt_cpf is not None:
        cond = torch.cat((cond, hand_positions_wrt_cpf), dim=-1)
    return cond


def relative_cpf_motion(Ts_world_cpf: Tensor) -> Tensor:
    """T_cpf_tm1_cpf_t (..., N, 7) from N+1 poses (..., N+1, 7)."""
    return se3_compose(se3_inverse(Ts_world_cpf[..., :-1, :]), Ts_world_cpf[..., 1:, :])
