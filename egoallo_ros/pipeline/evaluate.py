"""Evaluation on held-out training-set clips, as the reference's body-metrics script does it.

Deterministic slices of L+1 frames; N+1 CPF poses give predictions for the last L frames, which
are compared with the ground truth posed from the stored root, rotations and betas. The floor
of the training data is at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from egoallo_ros.body.model import BodyModel
from egoallo_ros.diffusion.sampler import sample, SamplerConfig
from egoallo_ros.guidance.optimizer import make_guidance
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.pipeline.estimate import pose_bodies
from egoallo_ros.pipeline.metrics import body_metrics


@dataclass(frozen=True)
class EvalConfig:
    """Which slices to score and how to sample them."""

    length: int = 128
    max_windows: int = 64
    steps: int = 30
    variant: int = 0
    seed: int = 0


def deterministic_slices(lengths: np.ndarray, length: int,
                         max_windows: int) -> list[tuple[int, int]]:
    """(sequence index, start) pairs: one slice per long-enough sequence, then more from each.

    Starts follow the reference's deterministic rule start = (k·L) mod (n − L).
    """
    out: list[tuple[int, int]] = []
    k = 0
    eligible = [i for i, n in enumerate(lengths) if n >= length + 1]
    while eligible and len(out) < max_windows:
        for i in eligible:
            span = int(lengths[i]) - (length + 1)
            out.append((i, (k * length) % span if span > 0 else 0))
            if len(out) >= max_windows:
                break
        k += 1
    return out


def evaluate_on_set(denoiser: EgoDenoiser, body_model: BodyModel, data_path: str | Path,
                    split: str = "val", config: EvalConfig = EvalConfig(),
                    guidance_post: bool = True) -> dict[str, float]:
    """Mean metrics (and their standard errors) over deterministic held-out slices.

    `guidance_post` runs the body-only LM guidance after sampling, as the reference's eval does.
    """
    from egoallo_ros.motion.dataset import TrainingSet

    data = TrainingSet(data_path, split=split)
    seqs = data.indices
    slices = deterministic_slices(data.sequence_lengths, config.length, config.max_windows)
    if not slices:
        raise ValueError(f"no {split} sequence has {config.length + 1} frames")
    generator = torch.Generator().manual_seed(config.seed)
    per_window: list[dict[str, float]] = []
    for j, start in slices:
        w = data.window(int(seqs[j]), config.variant, start, config.length + 1)
        Ts_world_cpf = torch.as_tensor(w["T_world_cpf"], dtype=torch.float32)
        guidance = None
        if guidance_post:
            stamps = np.arange(config.length + 1, dtype=np.int64) * 33_333_333
            trajectory = CpfTrajectory(stamps, w["T_world_cpf"].astype(np.float64), 0.0)
            guidance = make_guidance(body_model, trajectory, mode="no_hands")
        state = sample(denoiser, Ts_world_cpf, 0.0, 1, SamplerConfig(steps=config.steps),
                       generator, guidance=guidance, guidance_post=guidance_post)
        with torch.inference_mode():
            pred = pose_bodies(body_model, state, Ts_world_cpf[1:]).joints_world()[0].numpy()
            gt_posed = body_model.with_shape(torch.as_tensor(w["betas"])[None]).with_pose(
                torch.as_tensor(w["T_world_root"][1:]),
                torch.cat((torch.as_tensor(w["body_quats"][1:]),
                           torch.as_tensor(w["hand_quats"][1:])), dim=-2))
            gt = gt_posed.joints_world().numpy()
        per_window.append(body_metrics(pred, gt, floor_z=0.0))
    summary: dict[str, float] = {}
    for key in per_window[0]:
        values = np.array([m[key] for m in per_window])
        summary[key] = float(values.mean())
        summary[key + "_sem"] = float(values.std() / np.sqrt(len(values)))
    summary["windows"] = len(per_window)
    summary["length"] = config.length
    return summary
