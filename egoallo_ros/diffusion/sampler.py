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

"""DDIM-style sampling with MultiDiffusion windows, as the reference's stitching sampler does it.

N+1 CPF poses give N output frames: frame i is conditioned on the relative motion (i → i+1) and
on the absolute pose i+1. One implementation serves both drivers: offline (whole sequences) and
streaming (a 128-frame buffer whose first frames are pinned to the previous window's result).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

from egoallo_ros.diffusion.schedule import NoiseSchedule, quadratic_ts
from egoallo_ros.geometry.so3 import project_to_so3
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.conditioning import relative_cpf_motion
from egoallo_ros.model.state import DenoiseState

#: Guidance hook: (x̂₀ state (S, N, …), phase) → guided state. Betas and contacts pass through.
GuidanceFn = Callable[[DenoiseState, Literal["inner", "post"]], DenoiseState]


@dataclass(frozen=True)
class SamplerConfig:
    """Sampling settings; defaults reproduce the reference exactly."""

    steps: int = 30
    window: int = 128
    overlap: int = 32
    #: σ_t = sigma_factor · (one-step DDPM posterior std at t).
    sigma_factor: float = 0.8
    #: The reference's ε-estimate denominator is √(1 − ᾱ_t + 0.1).
    eps_denominator_pad: float = 0.1

    def __post_init__(self) -> None:
        """Reject windows that cannot tile a sequence."""
        if not 0 <= self.overlap < self.window:
            raise ValueError(f"overlap must be in [0, window), got {self.overlap}")
        if self.steps < 1:
            raise ValueError("steps must be ≥ 1")


def window_starts(num_frames: int, window: int, overlap: int) -> list[int]:
    """Window starts 0, stride, 2·stride, … < N (the last windows are truncated at N)."""
    return list(range(0, num_frames, window - overlap))


def blend_weights(num_frames: int, overlap: int) -> Tensor:
    """c[i] = min(overlap, i+1, N−i)/overlap over the whole sequence (N,), float32.

    Each window uses the prefix c[0 : length], indexed locally, as the reference does.
    """
    i = torch.arange(num_frames)
    ramp = max(overlap, 1)
    return torch.minimum(torch.minimum(torch.full_like(i, ramp), i + 1), num_frames - i) / ramp


@torch.inference_mode()
def denoise_windows(model: Denoiser, x_t: Tensor, t: int, T_world_cpf_shifted: Tensor,
                    T_cpf_tm1_cpf_t: Tensor, config: SamplerConfig) -> Tensor:
    """x̂₀ (S, N, D) blended over windows; full-length windows share one batched forward.

    Args:
        x_t: (S, N, D) noisy states.
        T_world_cpf_shifted: (N, 7) floor-relative CPF poses of the output frames.
        T_cpf_tm1_cpf_t: (N, 7) relative CPF motion into each output frame.
    """
    S, N, D = x_t.shape
    starts = window_starts(N, config.window, config.overlap)
    c = blend_weights(N, config.overlap).to(x_t)
    x_0_hat = torch.zeros_like(x_t)
    weight_sum = torch.zeros(N, dtype=x_t.dtype, device=x_t.device)
    by_length: dict[int, list[int]] = {}
    for s in starts:
        by_length.setdefault(min(s + config.window, N) - s, []).append(s)
    for length, group in by_length.items():
        xs = torch.cat([x_t[:, s:s + length] for s in group], dim=0)
        poses = torch.stack([T_world_cpf_shifted[s:s + length] for s in group])
        rel = torch.stack([T_cpf_tm1_cpf_t[s:s + length] for s in group])
        poses = poses.repeat_interleave(S, dim=0)
        rel = rel.repeat_interleave(S, dim=0)
        tt = torch.full((xs.shape[0],), t, dtype=torch.long, device=x_t.device)
        out = model(xs, tt, poses, rel, project_output_rotmats=False)
        w = c[:length]
        for k, s in enumerate(group):
            x_0_hat[:, s:s + length] += w[:, None] * out[k * S:(k + 1) * S]
            weight_sum[s:s + length] += w
    return x_0_hat / weight_sum[:, None]


def _unpack_projected(x: Tensor, include_hands: bool, start: int) -> DenoiseState:
    """`DenoiseState.unpack` with the body rotations of frames `start:` SVD-projected.

    The pinned frames before `start` are published states, already rotations: projecting them
    again would only cost time (an SVD per joint per frame, a window's worth every step).
    """
    state = DenoiseState.unpack(x, include_hands)
    if start <= 0:
        return replace(state, body_rotmats=project_to_so3(state.body_rotmats))
    body = state.body_rotmats
    return replace(state, body_rotmats=torch.cat((body[:, :start],
                                                  project_to_so3(body[:, start:])), dim=1))


@torch.inference_mode()
def sample(
    model: Denoiser,
    Ts_world_cpf: Tensor,
    floor_z: float,
    num_samples: int = 1,
    config: SamplerConfig = SamplerConfig(),
    generator: torch.Generator | None = None,
    guidance: GuidanceFn | None = None,
    guidance_inner: bool = False,
    guidance_post: bool = False,
    x_0_prefix: Tensor | None = None,
    progress: Callable[[int, int], None] | None = None,
    ts: Sequence[int] | None = None,
    x_t_init: Tensor | None = None,
    seam_decay: float = 0.0,
) -> DenoiseState:
    """Sample S trajectories of N frames from N+1 CPF poses.

    Args:
        Ts_world_cpf: (N+1, 7) world CPF poses, unshifted.
        floor_z: floor height; subtracted from z for the network's conditioning only.
        x_0_prefix: (S, P, D) packed states already published for the first P frames (streaming):
            at every step x̂₀ on those frames is replaced by them (inpainting), so the new frames
            continue the published ones without a jump.
        progress: called with (step index, number of steps) after each step.
        ts: descending noise levels ending at 0 (default: `quadratic_ts(config.steps)`); with
            `x_t_init` (S, N, D), sampling starts from that state at level ts[0] instead of
            from pure noise (warm starts, see `diffusion/fast.py`).
        seam_decay: with `x_0_prefix`, each step's x̂₀ of the frame k after the prefix is moved
            by seam_decay^(k+1) times the network's miss on the last pinned frame (pinned −
            predicted), so the new frames continue the pinned ones without a step at the seam
            and fall back to the network's own estimate further on. 0: off (plain inpainting).

    Returns:
        DenoiseState with shapes (S, N, …); betas are per frame (not averaged).
    """
    device = Ts_world_cpf.device
    dtype = torch.float32
    Ts_world_cpf = Ts_world_cpf.to(dtype)
    N = Ts_world_cpf.shape[0] - 1
    if N < 1:
        raise ValueError("need at least 2 CPF poses (N+1 poses give N frames)")
    shifted = Ts_world_cpf.clone()
    shifted[:, 6] -= floor_z
    T_rel = relative_cpf_motion(Ts_world_cpf)
    shifted = shifted[1:]
    D = model.config.d_state
    include_hands = model.config.include_hands

    schedule = NoiseSchedule.cosine(model.config.max_t)
    alpha_bar = schedule.alpha_bar.to(device)
    betas = schedule.betas.to(device)
    ts = list(ts) if ts is not None else quadratic_ts(config.steps, schedule.max_t)
    if ts[-1] != 0 or any(a <= b for a, b in zip(ts, ts[1:])):
        raise ValueError(f"noise levels must descend to 0, got {ts}")

    if x_0_prefix is not None and x_0_prefix.shape[1] > N:
        raise ValueError(f"prefix of {x_0_prefix.shape[1]} frames is longer than the "
                         f"{N}-frame window")

    x_t = torch.randn((num_samples, N, D), generator=generator, device=device, dtype=dtype)
    if x_t_init is not None:
        x_t = x_t_init.to(device=device, dtype=dtype)
    pinned = 0 if x_0_prefix is None else x_0_prefix.shape[1]
    for i in range(len(ts) - 1):
        t, t_next = ts[i], ts[i + 1]
        x_0_hat = denoise_windows(model, x_t, t, shifted, T_rel, config)
        if x_0_prefix is not None:
            if seam_decay > 0 and 0 < pinned < N:
                miss = x_0_prefix[:, -1] - x_0_hat[:, pinned - 1]
                fade = seam_decay ** torch.arange(1, N - pinned + 1, device=device, dtype=dtype)
                x_0_hat[:, pinned:] += fade[None, :, None] * miss[:, None]
            x_0_hat[:, :pinned] = x_0_prefix
        state = _unpack_projected(x_0_hat, include_hands, pinned)
        if guidance is not None and guidance_inner:
            state = guidance(state, "inner")
        x_0_hat = state.pack()

        ab_t, ab_next = alpha_bar[t], alpha_bar[t_next]
        # σ is the one-step posterior std at t; the step into t = 0 adds no noise (for the
        # reference's 30 steps that is already so, since σ_1 = 0).
        sigma = config.sigma_factor * torch.sqrt(
            (1 - alpha_bar[t - 1]) / (1 - ab_t) * betas[t]) if t_next > 0 else ab_t * 0
        eps_hat = (x_t - ab_t.sqrt() * x_0_hat) / torch.sqrt(1 - ab_t + config.eps_denominator_pad)
        dir_coeff = torch.sqrt((1 - ab_next - sigma ** 2).clamp_min(0.0))
        noise = torch.randn(x_t.shape, generator=generator, device=device, dtype=dtype)
        x_t = (ab_next.sqrt() * x_0_hat + dir_coeff * eps_hat + sigma * noise).to(dtype)
        if progress is not None:
            progress(i + 1, len(ts) - 1)
    # The last step has ᾱ = 1 and σ = 0, so x_t is exactly the last (projected) x̂₀.
    state = _unpack_projected(x_t, include_hands, pinned)
    if guidance is not None and guidance_post:
        state = guidance(state, "post")
    return state
