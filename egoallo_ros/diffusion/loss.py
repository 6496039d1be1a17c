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

"""The training loss: per-term masked MSE on x̂₀, weighted to emulate ε-prediction."""

from __future__ import annotations

from dataclasses import dataclass
import math

import torch
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel

from egoallo_ros.body.model import BodyModel
from egoallo_ros.diffusion.schedule import NoiseSchedule
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.state import DenoiseState


@dataclass(frozen=True)
class LossConfig:
    """Term weights of the reference loss."""

    betas: float = 0.1
    body_rotmats: float = 1.0
    contacts: float = 0.1
    hand_rotmats: float = 0.01
    #: Lower bound on the hand term's denominator (guards tiny batches and mixed precision).
    hand_min_frames: int = 256
    #: The reference trains hands only on sequences whose hands move (AMASS often has none).
    #: Mocap without fingers, retargeted with a neutral hand pose, should still teach that
    #: pose; otherwise the hand outputs are never trained at all.
    hands_from_static_sequences: bool = False
    #: Weight of a joint-position term (not in the reference, 0 = off): squared error in m² of
    #: the pelvis and 21 body joints in the CPF frame, the positions an MPJPE scores. The
    #: rotation term weighs every joint alike; this one weighs each by how far its error
    #: moves the chain below the head (a spine lean swings the feet).
    joints: float = 0.0
    #: Weights across noise levels: "reference" emulates ε-prediction (`noise_level_weights`:
    #: 97 % of levels at 0.01, the few near t = 1 up to 1, so a batch that draws one is
    #: dominated by it); "uniform" gives every level the reference's floor of 0.01 (plain x₀
    #: regression: the same scale for most batches, no spikes, and as much weight on t = 1000,
    #: where the low-latency stream's single network call starts, as on any other level).
    noise_weighting: str = "reference"
    #: The `end_frames` newest valid frames of each window weigh `end_weight` times the others
    #: (not in the reference; 0 frames = off). The low-latency stream publishes a window's
    #: newest frames, where the error is highest; this spends more of the fit there.
    end_frames: int = 0
    end_weight: float = 1.0

    def __post_init__(self) -> None:
        """Reject an unknown noise weighting and a negative or non-finite end weighting."""
        if self.noise_weighting not in NOISE_WEIGHTINGS:
            raise ValueError(f"noise_weighting must be one of {NOISE_WEIGHTINGS}, "
                             f"got {self.noise_weighting!r}")
        if self.end_frames < 0:
            raise ValueError(f"end_frames must be >= 0, got {self.end_frames}")
        if not (self.end_weight > 0.0 and math.isfinite(self.end_weight)):
            raise ValueError(f"end_weight must be finite and > 0, got {self.end_weight}")


#: LossConfig.noise_weighting values.
NOISE_WEIGHTINGS = ("reference", "uniform")
#: The reference weights' floor, which "uniform" gives every noise level.
_WEIGHT_FLOOR = 0.01


@dataclass(frozen=True)
class TrainingBatch:
    """A batch of ground-truth windows.

    Shapes: `x_0` the packed state (B, T, 496); `T_world_cpf`, `T_cpf_tm1_cpf_t` (B, T, 7) with
    the floor at z = 0; `mask` (B, T) bool.
    """

    x_0: Tensor
    T_world_cpf: Tensor
    T_cpf_tm1_cpf_t: Tensor
    mask: Tensor


def noise_level_weights(schedule: NoiseSchedule) -> Tensor:
    """Weights w_t = 0.99·w̃_t/w̃_1 + 0.01, w̃_t = ᾱ_t/(1−ᾱ_t): (max_t + 1,) float32."""
    ab = schedule.alpha_bar
    w = ab / (1 - ab).clamp_min(1e-30)
    return ((1 - _WEIGHT_FLOOR) * w / w[1] + _WEIGHT_FLOOR).float()


def end_frame_weights(mask: Tensor, end_frames: int, end_weight: float) -> Tensor:
    """Per-frame loss weights (B, T): `end_weight` on the `end_frames` newest valid frames.

    `mask` (B, T) bool. Frames are counted back from each window's last valid frame, so padded
    windows weigh their own newest frames; invalid frames get 0.
    """
    maskf = mask.to(torch.float32)
    if end_frames == 0 or end_weight == 1.0:
        return maskf
    after = maskf.flip(-1).cumsum(-1).flip(-1) - maskf  # valid frames after each frame
    return maskf * torch.where(after < end_frames, end_weight, 1.0)


def diffusion_loss(model: EgoDenoiser | DistributedDataParallel, schedule: NoiseSchedule,
                   batch: TrainingBatch, config: LossConfig = LossConfig(),
                   generator: torch.Generator | None = None,
                   body_model: BodyModel | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """Total loss and its weighted terms for one batch (t ~ U{1..max_t} per sample).

    `model` may be wrapped in DDP (data-parallel training); its config is read from the module.
    `body_model` is needed by the joint-position term (`config.joints` > 0).
    """
    if config.joints > 0 and body_model is None:
        raise ValueError("the joint-position loss term needs a body model")
    include_hands = (model.module if isinstance(model, DistributedDataParallel)
                     else model).config.include_hands
    x_0, mask = batch.x_0, batch.mask
    B, T, _ = x_0.shape
    device = x_0.device
    t = torch.randint(1, schedule.max_t + 1, (B,), device=device, generator=generator)
    alpha_bar = schedule.alpha_bar.to(device=device, dtype=torch.float32)[t]
    eps = torch.randn(x_0.shape, device=device, generator=generator, dtype=x_0.dtype)
    x_t = alpha_bar.sqrt()[:, None, None] * x_0 + (1 - alpha_bar).sqrt()[:, None, None] * eps
    x_0_hat = model(x_t, t, batch.T_world_cpf, batch.T_cpf_tm1_cpf_t, mask=mask)

    w_t = (noise_level_weights(schedule).to(device)[t] if config.noise_weighting == "reference"
           else torch.full((B,), _WEIGHT_FLOOR, device=device))
    pred = DenoiseState.unpack(x_0_hat, include_hands)
    gt = DenoiseState.unpack(x_0, include_hands)
    maskf = mask.to(x_0.dtype)
    frame_w = end_frame_weights(mask, config.end_frames, config.end_weight).to(x_0.dtype)

    def masked(err: Tensor, frame_mask: Tensor, denom: Tensor) -> Tensor:
        # err (B, T, d) → Σ_b w_b Σ_t m_bt mean_d(err) / denom
        return (w_t * (frame_mask * err.mean(-1)).sum(-1)).sum() / denom

    denom = frame_w.sum().clamp_min(1.0)
    beta_coeffs = 1.0 / torch.arange(1, 17, device=device, dtype=x_0.dtype)
    terms = {
        "betas": masked((pred.betas - gt.betas) ** 2 * beta_coeffs, frame_w, denom),
        "body_rotmats": masked((pred.body_rotmats - gt.body_rotmats).flatten(-3) ** 2,
                               frame_w, denom),
        "contacts": masked((pred.contacts - gt.contacts) ** 2, frame_w, denom),
    }
    if pred.hand_rotmats is not None and gt.hand_rotmats is not None:
        # Only sequences whose hands move: static (unknown) hands teach nothing.
        hands = gt.hand_rotmats.flatten(-3)
        moving = ((maskf[..., None] * (hands - hands[:, :1]).abs()).sum((1, 2)) > 1e-5)
        if config.hands_from_static_sequences:
            moving = torch.ones_like(moving)
        hand_mask = frame_w * moving[:, None].to(frame_w.dtype)
        hand_denom = hand_mask.sum().clamp_min(float(config.hand_min_frames))
        terms["hand_rotmats"] = masked(
            (pred.hand_rotmats.flatten(-3) - hands) ** 2, hand_mask, hand_denom)
    if config.joints > 0 and body_model is not None:
        # One shape per window (the mean over its valid frames): β is constant per sequence.
        def window_betas(betas: Tensor) -> Tensor:
            return ((maskf[..., None] * betas).sum(1)
                    / maskf.sum(1, keepdim=True).clamp_min(1.0))[:, None]

        joints_pred = body_model.with_shape(window_betas(pred.betas)).body_joints_in_cpf(
            pred.body_rotmats)
        joints_gt = body_model.with_shape(window_betas(gt.betas)).body_joints_in_cpf(
            gt.body_rotmats)
        terms["joints"] = masked((joints_pred - joints_gt).flatten(-2) ** 2, frame_w, denom)
    weighted = {k: getattr(config, k) * v for k, v in terms.items()}
    total = torch.stack(list(weighted.values())).sum()
    return total, weighted
