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

"""Plots for evaluation and benchmarks (matplotlib Agg; PNG out, no display).

`plot_joint_errors` shows where and when a prediction goes wrong (the scalar MPJPE of
`egoallo evaluate` hides both); `plot_latency` shows the spread and the tail of per-call times,
which a mean hides too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from egoallo_ros.body.joints import FOOT_JOINTS_52, JOINT_NAMES

#: Joint groups drawn as lines over time (52-joint indices).
_GROUPS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("feet", FOOT_JOINTS_52),
    ("wrists", (20, 21)),
    ("knees", (4, 5)),
    ("head", (15,)),
)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def joint_errors_mm(pred_joints: np.ndarray, gt_joints: np.ndarray) -> np.ndarray:
    """Per-frame, per-joint world position error (T, J) in mm; inputs (T, J, 3)."""
    pred, gt = np.asarray(pred_joints, np.float64), np.asarray(gt_joints, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pred and gt joints must both be (T, J, 3), got {pred.shape} and "
                         f"{gt.shape}")
    return np.linalg.norm(pred - gt, axis=-1) * 1000.0


def plot_joint_errors(pred_joints: np.ndarray, gt_joints: np.ndarray, out_png: str | Path,
                      fps: float = 30.0, title: str | None = None) -> Path:
    """
    Per-joint error over time from pred and gt joints (T, 52, 3), world frame, to a PNG.

    Top: the 22-point mean (the MPJPE of `egoallo evaluate`, per frame) and a few joint groups.
    Bottom: a time × joint heat map of the 22 body points plus the mean of each hand.
    """
    plt = _pyplot()
    err = joint_errors_mm(pred_joints, gt_joints)
    T, J = err.shape
    t = np.arange(T) / fps
    rows = [err[:, j] for j in range(min(J, 22))]
    names = list(JOINT_NAMES[: len(rows)])
    if J >= 52:
        rows += [err[:, 22:37].mean(1), err[:, 37:52].mean(1)]
        names += ["left hand (mean)", "right hand (mean)"]
    heat = np.stack(rows)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 8.5), sharex=True,
                                   gridspec_kw={"height_ratios": [1, 2.2]})
    mean22 = err[:, : min(J, 22)].mean(1)
    ax0.plot(t, mean22, color="black", lw=2.0, label=f"22-point mean ({mean22.mean():.0f} mm)")
    for name, idx in _GROUPS:
        if max(idx) < J:
            g = err[:, list(idx)].mean(1)
            ax0.plot(t, g, lw=1.0, label=f"{name} ({g.mean():.0f} mm)")
    ax0.set_ylabel("error (mm)")
    ax0.set_ylim(bottom=0)
    ax0.grid(alpha=0.3)
    ax0.legend(fontsize=8, ncol=3, loc="upper left")
    ax0.set_title(title or f"per-joint position error, {T} frames")
    dt = 1.0 / fps
    im = ax1.imshow(heat, aspect="auto", interpolation="nearest", cmap="magma",
                    extent=(-dt / 2, t[-1] + dt / 2, len(names) - 0.5, -0.5),
                    vmin=0.0, vmax=max(1.0, float(np.percentile(heat, 99))))
    ax1.set_yticks(range(len(names)))
    ax1.set_yticklabels([f"{n}  {r.mean():.0f}" for n, r in zip(names, rows)], fontsize=7)
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("joint  (mean mm)")
    fig.colorbar(im, ax=ax1, label="error (mm)", fraction=0.04, pad=0.01)
    fig.tight_layout()
    return _save(fig, out_png)


def plot_latency(samples_s: Sequence[float], out_png: str | Path,
                 title: str | None = None) -> Path:
    """
    Latency histogram (ms) with median, p90 and p99 marked, and the samples in call order.

    The call-order panel shows warm-up and drift, which the histogram folds away.
    """
    plt = _pyplot()
    ms = np.asarray(list(samples_s), dtype=np.float64) * 1000.0
    if ms.size == 0 or not np.all(np.isfinite(ms)):
        raise ValueError("plot_latency needs at least one finite sample")
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4),
                                   gridspec_kw={"width_ratios": [1.6, 1]})
    bins = min(60, max(5, int(np.sqrt(ms.size)) * 2))
    # A few warm-up outliers would squash the bulk into one bar: clip the range, count them.
    hi = min(float(ms.max()), 1.5 * float(p99)) if ms.size >= 20 else float(ms.max())
    lo = max(0.0, float(ms.min()) - 0.05 * (hi - float(ms.min())))
    ax0.hist(ms, bins=bins, range=(lo, max(hi, lo + 1e-3)), color="tab:blue", alpha=0.8)
    beyond = int((ms > hi).sum())
    if beyond:
        ax0.text(0.98, 0.5, f"{beyond} sample(s) > {hi:.0f} ms\nnot shown (max {ms.max():.0f})",
                 transform=ax0.transAxes, ha="right", fontsize=8)
    for v, name, style in ((p50, "median", "-"), (p90, "p90", "--"), (p99, "p99", ":")):
        ax0.axvline(v, color="black", ls=style, lw=1.2, label=f"{name} {v:.1f} ms")
    ax0.set_xlabel("latency (ms)")
    ax0.set_ylabel("count")
    ax0.legend(fontsize=8)
    ax0.grid(alpha=0.3)
    ax0.set_title(title or f"latency, n = {ms.size}, mean {ms.mean():.1f} ms, "
                           f"max {ms.max():.1f} ms", fontsize=10)
    ax1.plot(np.arange(ms.size), ms, ".", ms=3, color="tab:blue")
    ax1.axhline(p50, color="black", lw=1.0)
    ax1.set_xlabel("call")
    ax1.set_ylabel("latency (ms)")
    ax1.set_ylim(bottom=0)
    ax1.grid(alpha=0.3)
    ax1.set_title("in call order", fontsize=10)
    fig.tight_layout()
    return _save(fig, out_png)


def _save(fig, out_png: str | Path) -> Path:
    from matplotlib import pyplot as plt

    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_learning_curve(curves: dict[str, list[tuple[int, float]]],
                        losses: dict[str, list[tuple[int, float]]],
                        baselines: dict[str, float], path: str | Path, title: str = "") -> Path:
    """MPJPE against optimizer step, one line per curve, the loss below, each baseline a line.

    `curves`: "run, split" → [(step, MPJPE mm)] (one color per run, train splits dashed);
    `losses`: run → [(step, training loss)] (smoothed here); `baselines`: split → the
    constant-body baseline's MPJPE (mm) on the same windows.
    """
    plt = _pyplot()
    fig, (ax, ax_loss) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True,
                                      gridspec_kw={"height_ratios": (2, 1)})
    runs = list(dict.fromkeys(label.rsplit(", ", 1)[0] for label in curves))
    cmap = plt.get_cmap("tab10")
    color = {run: cmap(i % 10) for i, run in enumerate(runs)}
    for label, points in curves.items():
        if not points:
            continue
        run, _, split = label.rpartition(", ")
        steps, values = zip(*sorted(points))
        train = split == "train"
        ax.plot(steps, values, "o--" if train else "o-", ms=4, color=color[run],
                alpha=0.6 if train else 1.0, label=None if train else run)
    for (split, value), gray in zip(sorted(baselines.items()), ("0.2", "0.55")):
        ax.axhline(value, color=gray, ls=":", lw=1.5, label=f"constant body, {split}")
    ax.plot([], [], "k-", label="val (solid)")
    ax.plot([], [], "k--", alpha=0.6, label="train (dashed)")
    ax.set_ylabel("MPJPE (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    if title:
        ax.set_title(title)
    for run, loss in losses.items():
        if not loss:
            continue
        steps_l, values_l = (np.asarray(v, np.float64) for v in zip(*sorted(loss)))
        k = max(1, len(values_l) // 30)
        smooth = np.convolve(values_l, np.ones(k) / k, mode="valid")
        ax_loss.plot(steps_l[k - 1:], smooth, lw=1, label=run, color=color.get(run))
    if losses:
        ax_loss.set_yscale("log")
        ax_loss.legend(fontsize=7)
    ax_loss.set_ylabel("training loss")
    ax_loss.set_xlabel("optimizer step")
    ax_loss.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)
