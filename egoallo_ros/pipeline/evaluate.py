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

"""Evaluation on held-out training-set clips, as the reference's body-metrics script does it.

Deterministic slices of L+1 frames; N+1 CPF poses give predictions for the last L frames, which
are compared with the ground truth posed from the stored root, rotations and betas. The floor
of the training data is at z = 0. Beside the model's metrics it scores the constant-body
baseline (`pipeline.baseline`) on the same frames, the ratio model / baseline, the mean of the
S samples' joints, and the ground truth's own foot skate.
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
from egoallo_ros.pipeline.baseline import constant_body, window_joints
from egoallo_ros.pipeline.estimate import pose_bodies
from egoallo_ros.pipeline.metrics import body_metrics, foot_skate

#: Metrics whose ratio to the baseline is reported (lower is better for each).
RATIO_KEYS = ("mpjpe_mm", "mpjpe_legs_mm", "mpjpe_arms_mm", "mpjpe_torso_mm", "pa_mpjpe_mm")


@dataclass(frozen=True)
class EvalConfig:
    """Which slices to score and how to sample them."""

    length: int = 128
    max_windows: int = 64
    steps: int = 30
    variant: int = 0
    seed: int = 0
    #: Samples per window: metrics of the first (`…`) and of the samples' mean joints
    #: (`mean_of_samples/…`, only when samples > 1).
    samples: int = 1
    #: Only sequences whose name contains this (e.g. "walk"); empty: all.
    only: str = ""
    #: The post guidance's skating term (`guidance.params.SKATING`).
    skating: str = "horizontal"


def deterministic_slices(lengths: np.ndarray, length: int,
                         max_windows: int) -> list[tuple[int, int]]:
    """(sequence index, start) pairs: one slice per long-enough sequence, then more from each.

    Starts follow the reference's deterministic rule start = (k·L) mod (n − L). When there are
    more long-enough sequences than windows, the sequences are spread evenly over the split
    (its order is by name, so the first ones would all be the same motion).
    """
    out: list[tuple[int, int]] = []
    k = 0
    eligible = [i for i, n in enumerate(lengths) if n >= length + 1]
    if len(eligible) > max_windows:
        pick = np.linspace(0, len(eligible) - 1, max_windows).round().astype(int)
        eligible = [eligible[i] for i in pick]
    while eligible and len(out) < max_windows:
        for i in eligible:
            span = int(lengths[i]) - (length + 1)
            out.append((i, (k * length) % span if span > 0 else 0))
            if len(out) >= max_windows:
                break
        k += 1
    return out


def summarize(per_window: list[dict[str, float]]) -> dict[str, float]:
    """Means and standard errors (`…_sem`) of per-window metrics, and the baseline ratios."""
    summary: dict[str, float] = {}
    for key in per_window[0]:
        values = np.array([m[key] for m in per_window])
        summary[key] = float(values.mean())
        summary[key + "_sem"] = float(values.std() / np.sqrt(len(values)))
    for prefix in ("", "mean_of_samples/"):
        for key in RATIO_KEYS:
            if prefix + key in summary and "baseline/" + key in summary:
                summary["ratio/" + prefix + key] = (summary[prefix + key]
                                                    / max(summary["baseline/" + key], 1e-9))
    return summary


@dataclass(frozen=True)
class PairedDifference:
    """Model A minus model B, window by window, on the same slices (negative: A is better)."""

    mean_mm: float
    sem_mm: float
    #: Windows where A's error is lower.
    better: int
    windows: int

    @property
    def standard_errors(self) -> float:
        """How many standard errors A is better by (the shipping rule asks for more than 2)."""
        return -self.mean_mm / self.sem_mm if self.sem_mm > 0 else 0.0


def paired_difference(a: np.ndarray, b: np.ndarray) -> PairedDifference:
    """A − B from per-window errors (R_a, W) and (R_b, W), each first averaged over its runs.

    Runs are sampler seeds of the same slices: averaging them removes most of the sampling
    noise, so what is left is the spread over windows.
    """
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    if a.shape[1] != b.shape[1] or a.shape[1] < 2:
        raise ValueError(f"need the same windows (at least 2) for both, got {a.shape[1]} "
                         f"and {b.shape[1]}")
    d = a.mean(0) - b.mean(0)
    return PairedDifference(float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d))),
                            int((d < 0).sum()), len(d))


def evaluate_on_set(denoiser: EgoDenoiser, body_model: BodyModel, data_path: str | Path,
                    split: str = "val", config: EvalConfig = EvalConfig(),
                    guidance_post: bool = True,
                    mean_pose: np.ndarray | None = None) -> dict[str, float]:
    """Mean metrics (and their standard errors) over deterministic held-out slices.

    `guidance_post` runs the body-only LM guidance after sampling, as the reference's eval does.
    `mean_pose` (52, 3), the train split's mean pose in the CPF-yaw frame, adds the
    constant-body baseline (`baseline/…`) and the ratios model / baseline (`ratio/…`).
    """
    return report(score_windows(denoiser, body_model, data_path, split, config, guidance_post,
                                mean_pose), config)


def report(per_window: list[dict[str, float]], config: EvalConfig) -> dict[str, float]:
    """`summarize` plus how the windows were scored (windows, samples, length)."""
    summary = summarize(per_window)
    summary.update(windows=len(per_window), samples=config.samples, length=config.length)
    return summary


def score_windows(denoiser: EgoDenoiser, body_model: BodyModel, data_path: str | Path,
                  split: str = "val", config: EvalConfig = EvalConfig(),
                  guidance_post: bool = True,
                  mean_pose: np.ndarray | None = None) -> list[dict[str, float]]:
    """The metrics of each deterministic held-out slice (see `evaluate_on_set`), in order.

    Two models scored on the same slices can be compared window by window (paired).
    """
    from egoallo_ros.motion.dataset import TrainingSet

    data = TrainingSet(data_path, split=split)
    seqs = data.indices
    lengths = data.sequence_lengths
    if config.only:
        named = np.array([config.only in data.names[i] for i in seqs], dtype=bool)
        seqs, lengths = seqs[named], lengths[named]
    slices = deterministic_slices(lengths, config.length, config.max_windows)
    if not slices:
        which = f" whose name contains {config.only!r}" if config.only else ""
        raise ValueError(f"no {split} sequence{which} has {config.length + 1} frames")
    generator = torch.Generator().manual_seed(config.seed)
    per_window: list[dict[str, float]] = []
    for j, start in slices:
        w = data.window(int(seqs[j]), config.variant, start, config.length + 1)
        Ts_world_cpf = torch.as_tensor(w["T_world_cpf"], dtype=torch.float32)
        guidance = None
        if guidance_post:
            stamps = np.arange(config.length + 1, dtype=np.int64) * 33_333_333
            trajectory = CpfTrajectory(stamps, w["T_world_cpf"].astype(np.float64), 0.0)
            guidance = make_guidance(body_model, trajectory, mode="no_hands",
                                     skating=config.skating)
        state = sample(denoiser, Ts_world_cpf, 0.0, config.samples,
                       SamplerConfig(steps=config.steps), generator, guidance=guidance,
                       guidance_post=guidance_post)
        with torch.inference_mode():
            preds = pose_bodies(body_model, state, Ts_world_cpf[1:]).joints_world().numpy()
        gt = window_joints(body_model, w, slice(1, None))
        row = body_metrics(preds[0], gt, floor_z=0.0)
        if config.samples > 1:
            mean = body_metrics(preds.mean(0), gt, floor_z=0.0)
            row.update({"mean_of_samples/" + k: v for k, v in mean.items()})
        if mean_pose is not None:
            base = body_metrics(constant_body(mean_pose, w["T_world_cpf"][1:]), gt, floor_z=0.0)
            row.update({"baseline/" + k: v for k, v in base.items()})
        row["gt_foot_skate"] = foot_skate(gt)
        per_window.append(row)
    return per_window
