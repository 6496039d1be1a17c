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

"""The cosine noise schedule and the quadratic 30-step sampling schedule of the reference."""

from __future__ import annotations

from dataclasses import dataclass
import math

import torch
from torch import Tensor


@dataclass(frozen=True)
class NoiseSchedule:
    """ᾱ_t for t = 0 … max_t (ᾱ_0 = 1), with β_t and α_t, as float64 tensors (max_t + 1,)."""

    alpha_bar: Tensor
    betas: Tensor
    alphas: Tensor

    @staticmethod
    def cosine(max_t: int = 1000, s: float = 0.008) -> "NoiseSchedule":
        """Nichol & Dhariwal's cosine schedule, β clipped to 0.999, computed in float64."""
        x = torch.linspace(0, 1, max_t + 1, dtype=torch.float64)
        f = torch.cos((x + s) / (1 + s) * math.pi / 2) ** 2
        alpha_bar = f / f[0]
        betas = torch.zeros_like(alpha_bar)
        betas[1:] = (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(0, 0.999)
        alphas = 1 - betas
        # ᾱ follows the clipped β, as the reference's cumulative product does.
        alpha_bar = torch.cumprod(alphas, dim=0)
        return NoiseSchedule(alpha_bar=alpha_bar, betas=betas, alphas=alphas)

    @property
    def max_t(self) -> int:
        """Number of noise levels."""
        return self.alpha_bar.shape[0] - 1


def quadratic_ts(steps: int = 30, max_t: int = 1000) -> list[int]:
    """Descending noise levels: squares of 0 … steps with the last replaced by max_t.

    For 30 steps: [1000, 841, 784, …, 4, 1, 0] (31 entries, 30 network calls). Other step counts
    stretch the same curve: levels (i·30/steps)² for i = 0 … steps.
    """
    ts = [round((i * 30 / steps) ** 2) for i in range(steps + 1)]
    ts[-1] = max_t
    out = sorted(set(ts), reverse=True)
    if len(out) != steps + 1 or steps < 1:
        raise ValueError(f"{steps} steps do not give distinct quadratic noise levels")
    return out
