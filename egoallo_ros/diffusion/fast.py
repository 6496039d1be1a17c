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

"""Faster sampling for streaming: warm starts from the previous window, and a device wrapper.

Why: a streamed window re-samples 128 frames of which all but the last `hop` were already
published (and are pinned by inpainting). Starting every window from pure noise at t = 1000
spends most network calls re-deriving what is known. A warm start instead builds x₀ from the
pinned frames, noises it to a moderate level `t_restart` (a partial-noise restart,
SDEdit-style) and runs a few DDIM steps from there. It is `sampler.sample` itself, started from
that state with a shorter noise schedule. The frames after the pinned ones start from the
previous window's own estimate of them where it made one (`x_0_guess`: the provisional frames
of a window with a lookahead), the rest hold the last frame known.

`sample_fast` has `sample`'s signature plus `fast=`, so a driver can switch between the two.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
import functools

import torch
from torch import Tensor

from egoallo_ros.diffusion.sampler import GuidanceFn, sample, SamplerConfig
from egoallo_ros.diffusion.schedule import NoiseSchedule, quadratic_ts
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.state import DenoiseState


@dataclass(frozen=True)
class FastSamplerConfig:
    """Warm-start settings; `steps` network calls per warm window, `cold_steps` without one."""

    steps: int = 4
    #: Noise level a warm window restarts from (of max_t = 1000; cosine ᾱ(400) ≈ 0.36).
    t_restart: int = 400
    #: Steps of a window with nothing to warm-start from (the first after a reset).
    cold_steps: int = 10
    warm_start: bool = True
    #: `sampler.sample`'s seam_decay: new frames take over the network's miss on the last
    #: pinned frame, fading by this factor per frame (0: plain inpainting).
    seam_decay: float = 0.0

    def __post_init__(self) -> None:
        """Reject schedules that cannot be built."""
        if self.steps < 1 or self.cold_steps < 1:
            raise ValueError("steps and cold_steps must be >= 1")
        if not 0.0 <= self.seam_decay < 1.0:
            raise ValueError(f"seam_decay must be in [0, 1), got {self.seam_decay}")
        if not 1 <= self.t_restart <= 1000:
            raise ValueError(f"t_restart must be in [1, 1000], got {self.t_restart}")


def restart_ts(steps: int, t_start: int) -> list[int]:
    """Descending levels t_start·((steps−i)/steps)² for i = 0 … steps, ending at 0.

    The quadratic spacing of the reference's schedule (dense near t = 0, where detail forms),
    compressed to start at `t_start`. Duplicates from rounding are dropped, so very small
    `t_start` may give fewer than `steps` calls.
    """
    ts = [round(t_start * ((steps - i) / steps) ** 2) for i in range(steps + 1)]
    out = sorted(set(ts), reverse=True)
    if out[-1] != 0:
        out.append(0)
    return out


def sample_fast(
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
    fast: FastSamplerConfig = FastSamplerConfig(),
    x_0_guess: Tensor | None = None,
) -> DenoiseState:
    """`sampler.sample`, warm-started from `x_0_prefix` when there is one.

    Args:
        model: any `Denoiser` backend (eager, ONNX Runtime, device).
        Ts_world_cpf: (N+1, 7) world CPF poses, unshifted.
        x_0_prefix: (S, P, D) published states of the first P frames; pinned at every step
            and, with `fast.warm_start`, the start point of all N frames (new ones hold the
            last known frame) noised to `fast.t_restart`.
        fast: warm-start settings; `config.steps` is ignored (its window and overlap are used).
        x_0_guess: (S, G, D) the previous window's samples of the G frames after the prefix
            (not pinned): with a warm start those frames start from them.

    Returns:
        DenoiseState with shapes (S, N, …).
    """
    warm = fast.warm_start and x_0_prefix is not None and x_0_prefix.shape[1] > 0
    if not warm:
        return sample(model, Ts_world_cpf, floor_z, num_samples, config, generator, guidance,
                      guidance_inner, guidance_post, x_0_prefix, progress,
                      ts=quadratic_ts(fast.cold_steps, model.config.max_t),
                      seam_decay=fast.seam_decay)
    assert x_0_prefix is not None
    N = Ts_world_cpf.shape[0] - 1
    P, D = x_0_prefix.shape[1], model.config.d_state
    if P > N:
        raise ValueError(f"prefix of {P} frames is longer than the {N}-frame window")
    ts = restart_ts(fast.steps, min(fast.t_restart, model.config.max_t))
    alpha_bar = NoiseSchedule.cosine(model.config.max_t).alpha_bar.to(torch.float32)
    prefix = x_0_prefix.to(device=Ts_world_cpf.device, dtype=torch.float32)
    known = prefix
    if x_0_guess is not None and x_0_guess.shape[1] > 0:
        G = min(x_0_guess.shape[1], N - P)
        guess = x_0_guess[:, :G].to(device=prefix.device, dtype=torch.float32)
        known = torch.cat((prefix, guess), dim=1)
    # Frames past what is known hold the last known frame; all frames are noised to ts[0].
    x_init = torch.cat((known, known[:, -1:].expand(num_samples, N - known.shape[1], D)), dim=1)
    noise = torch.randn(x_init.shape, generator=generator, device=x_init.device)
    ab0 = alpha_bar[ts[0]]
    x_t_init = ab0.sqrt() * x_init + (1 - ab0).sqrt() * noise
    return sample(model, Ts_world_cpf, floor_z, num_samples, config, generator, guidance,
                  guidance_inner, guidance_post, x_0_prefix, progress, ts=ts,
                  x_t_init=x_t_init, seam_decay=fast.seam_decay)


def fast_sampler(fast: FastSamplerConfig) -> Callable[..., DenoiseState]:
    """`sample_fast` with `fast` bound: a drop-in for `sample` in a streaming driver."""
    return functools.partial(sample_fast, fast=fast)
