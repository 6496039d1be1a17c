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

"""Latency as a teleoperation consumer feels it, for the old streaming defaults and `LOW_LATENCY`.

Why its own module: `bench.streaming`'s figures describe throughput (RTF) and the hop-wide
wait; a consumer also cares whether frames come one by one or in bursts, how evenly they come
and whether the streamed bodies are as good as offline ones. Measured in process, side by side
in one run (so the ratios hold on a loaded machine):

- poses are fed at their recorded 30 Hz cadence in simulated time: pose i arrives at
  stamp_i − stamp_0; the worker (polling every `poll_s` when idle, as the estimator node does)
  feeds it once it has arrived, and each `feed` occupies it for its measured wall time;
- a frame is *returned* when the `feed` (or the final `flush`) that produced it returns; its
  latency is that time minus its pose's arrival;
- the stream's first window (`StreamConfig.first_window` frames buffered) is its start-up:
  `startup_s` (first pose's arrival → its first frame) and `first_frames` (what that window
  returned) are reported on their own, and the latency, burst and jitter figures are those of
  the frames after it, the stream's steady state;
- `max_burst_frames`: most frames one later `feed` returned (`flush_frames`: what the final
  flush returned, the provisional frames of the end of the stream); `output_jitter_ms`: std of
  the intervals between consecutive returned frames (frames of one call count as 0 ms apart);
- `streaming_rtf`: stream duration / time spent in `feed` and `flush` (`_cpu`: their CPU
  time, which a loaded machine inflates less);
- `seam_step_mm` / `inner_step_mm`: median joint displacement between consecutive frames
  across a window boundary and within one (a jump at the seams would show as a gap);
- accuracy on held-out training-set slices: MPJPE against the mocap and foot skate of each
  setting, beside the offline 30-step sampler with and without post guidance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
import math
from pathlib import Path
import time
from typing import Any

import numpy as np
import torch

from egoallo_ros.body.model import BodyModel
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.pipeline.stream import (
    FrameEstimate,
    LOW_LATENCY,
    StreamConfig,
    StreamingEstimator,
    WindowRun,
)


@dataclass(frozen=True)
class LatencyVariant:
    """One streaming setting to compare."""

    name: str
    stream: StreamConfig


#: The old defaults (the estimator node's today) beside the low-latency preset, both with body
#: guidance in the way each can afford: none for the old defaults (their node default), live.
LATENCY_VARIANTS: tuple[LatencyVariant, ...] = (
    LatencyVariant("hop16_default", StreamConfig()),
    LatencyVariant("low_latency", LOW_LATENCY),
)


def simulate_consumer(estimator: StreamingEstimator, traj: CpfTrajectory,
                      poll_s: float = 0.01) -> tuple[dict[str, Any], list[FrameEstimate]]:
    """Feed `traj` at its recorded cadence; the consumer-side figures and every frame returned.

    Frames are checked as they come: each stamp must be an input stamp, in order, never twice.
    """
    stamps = np.asarray(traj.timestamps_ns, dtype=np.int64)
    arrival = (stamps - stamps[0]) * 1e-9
    arrival_of = {int(s): float(a) for s, a in zip(stamps, arrival)}
    estimator.set_floor_z(traj.floor_z)
    now = busy = busy_cpu = 0.0
    returned: list[float] = []
    latencies: list[float] = []
    bursts: list[int] = []
    frames: list[FrameEstimate] = []
    runs: list[WindowRun] = []

    def call(fn: Callable[[], list[FrameEstimate]]) -> int:
        nonlocal now, busy, busy_cpu
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        dt = time.perf_counter() - t0
        busy_cpu += time.process_time() - c0
        now += dt
        busy += dt
        if out:
            bursts.append(len(out))
            if estimator.last_window is not None:
                runs.append(estimator.last_window)
        for f in out:
            if frames and f.timestamp_ns <= frames[-1].timestamp_ns:
                raise AssertionError(f"frame {f.timestamp_ns} returned out of order or twice")
            frames.append(f)
            returned.append(now)
            latencies.append(now - arrival_of[f.timestamp_ns])
        return len(out)

    for i in range(len(stamps)):
        if arrival[i] > now:
            now = math.ceil(arrival[i] / poll_s - 1e-9) * poll_s if poll_s > 0 else arrival[i]
        call(lambda: estimator.feed(int(stamps[i]), traj.T_world_cpf[i]))
    flushed = call(estimator.flush)
    if flushed:
        bursts.pop()
    first = bursts.pop(0) if bursts else 0
    startup_s = returned[0] - float(arrival[0]) if returned else float("nan")
    duration = float(arrival[-1] - arrival[0]) + (float(np.median(np.diff(arrival)))
                                                  if len(arrival) > 1 else 0.0)
    lat = np.asarray(latencies[first:]) if latencies[first:] else np.zeros(1)
    joints = np.stack([f.joints_world for f in frames]) if frames else np.zeros((0, 52, 3))
    step = np.linalg.norm(np.diff(joints, axis=0), axis=-1).mean(-1) * 1e3  # (F-1,) mm
    seam = np.diff([f.window_index for f in frames]) != 0
    full = [w.wall_s for w in runs if w.buffer_fill == estimator.config.window + 1]
    result = {
        "poses": int(len(stamps)), "frames_returned": len(frames),
        "stamps_preserved": [f.timestamp_ns for f in frames] == [int(s) for s in stamps[1:]],
        "duration_s": duration, "processing_s": busy, "processing_cpu_s": busy_cpu,
        "streaming_rtf": duration / busy if busy > 0 else float("inf"),
        "streaming_rtf_cpu": duration / busy_cpu if busy_cpu > 0 else float("inf"),
        "latency_p50_s": float(np.percentile(lat, 50)),
        "latency_p95_s": float(np.percentile(lat, 95)),
        "latency_max_s": float(lat.max()),
        "startup_s": startup_s, "first_frames": first,
        "max_burst_frames": max(bursts, default=0), "flush_frames": flushed,
        "output_jitter_ms": float(np.std(np.diff(returned[first:])) * 1e3)
        if len(returned) - first > 2 else 0.0,
        "windows": len(bursts) + int(first > 0) + int(flushed > 0),
        "seam_step_mm": float(np.median(step[seam])) if seam.any() else None,
        "inner_step_mm": float(np.median(step[~seam])) if (~seam).any() else None,
        "window_wall_s_median": float(np.median([w.wall_s for w in runs])) if runs else None,
        "full_window_wall_s_median": float(np.median(full)) if full else None,
        "window_wall_s": [w.wall_s for w in runs],
        "latencies_s": [float(v) for v in latencies],
    }
    return result, frames


def streamed_joints(estimator: StreamingEstimator, traj: CpfTrajectory) -> np.ndarray:
    """World joints (N, 52, 3) of every frame, fed as fast as the estimator takes them."""
    estimator.set_floor_z(traj.floor_z)
    frames = [f for s, T in zip(traj.timestamps_ns, traj.T_world_cpf)
              for f in estimator.feed(int(s), T)]
    frames += estimator.flush()
    return np.stack([f.joints_world for f in frames])


def accuracy_on_val(denoiser: Denoiser, body_model: BodyModel, data_path: str | Path,
                    variants: tuple[LatencyVariant, ...], length: int = 256,
                    max_windows: int = 4, seed: int = 0) -> dict[str, Any]:
    """MPJPE (mm, all 22 points and per body part) and foot skate per setting, on val slices.

    Beside the streamed settings: the offline 30-step sampler without guidance (the accuracy
    reference) and with the reference's post guidance (the foot-skate reference). Slices of
    `length` + 1 poses from `evaluate.deterministic_slices`, at floor 0 as evaluation does.
    `seed`: the sampler seed of every setting, offline and streamed (it replaces each
    variant's own).
    """
    from egoallo_ros.diffusion.sampler import sample, SamplerConfig
    from egoallo_ros.guidance.optimizer import make_guidance
    from egoallo_ros.motion.dataset import TrainingSet
    from egoallo_ros.pipeline.baseline import window_joints
    from egoallo_ros.pipeline.estimate import pose_bodies
    from egoallo_ros.pipeline.evaluate import deterministic_slices
    from egoallo_ros.pipeline.metrics import acceleration_mm, foot_skate, mpjpe_mm, part_mpjpe_mm

    data = TrainingSet(data_path, split="val")
    slices = deterministic_slices(data.sequence_lengths, length, max_windows)
    rows: list[dict[str, Any]] = []
    for j, start in slices:
        seq = int(data.indices[j])
        w = data.window(seq, 0, start, length + 1)
        stamps = np.arange(length + 1, dtype=np.int64) * 33_333_333
        traj = CpfTrajectory(stamps, w["T_world_cpf"].astype(np.float64), 0.0)
        gt = window_joints(body_model, w, slice(1, None))
        Ts = torch.as_tensor(traj.T_world_cpf, dtype=torch.float32)
        row: dict[str, Any] = {"clip": f"{data.names[seq]}@{start}", "frames": length}
        preds: dict[str, np.ndarray] = {}
        for name, guided in (("offline_30", False), ("offline_30_post", True)):
            guidance = make_guidance(body_model, traj) if guided else None
            state = sample(denoiser, Ts, 0.0, 1, SamplerConfig(steps=30),
                           torch.Generator().manual_seed(seed), guidance=guidance,
                           guidance_post=guided)
            with torch.inference_mode():
                preds[name] = pose_bodies(body_model, state, Ts[1:]).joints_world()[0].numpy()
        for v in variants:
            preds[v.name] = streamed_joints(
                StreamingEstimator(denoiser, body_model, replace(v.stream, seed=seed)), traj)
        for name, pred in preds.items():
            row[name] = {"mpjpe_mm": mpjpe_mm(pred, gt), "foot_skate": foot_skate(pred),
                         "acceleration_mm": acceleration_mm(pred), **part_mpjpe_mm(pred, gt)}
        row["mocap_foot_skate"] = foot_skate(gt)
        row["mocap_acceleration_mm"] = acceleration_mm(gt)
        rows.append(row)
    names = ["offline_30", "offline_30_post", *(v.name for v in variants)]
    mean = {n: {k: float(np.mean([r[n][k] for r in rows])) for k in rows[0][n]}
            for n in names}
    ref = mean["offline_30"]["mpjpe_mm"]

    def se(values: list[float]) -> float | None:
        return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else None

    # Standard errors over the clips: of each mean, and of the paired difference to offline 30.
    stderr = {n: {"mpjpe_mm": se([r[n]["mpjpe_mm"] for r in rows]),
                  "foot_skate": se([r[n]["foot_skate"] for r in rows]),
                  "mpjpe_minus_offline_30_mm": se([r[n]["mpjpe_mm"] - r["offline_30"]["mpjpe_mm"]
                                                   for r in rows])}
              for n in names}
    return {"clips": rows, "mean": mean, "stderr": stderr,
            "mpjpe_vs_offline_30": {n: mean[n]["mpjpe_mm"] / ref - 1.0 for n in names},
            "mocap_foot_skate": float(np.mean([r["mocap_foot_skate"] for r in rows])),
            "mocap_acceleration_mm": float(np.mean([r["mocap_acceleration_mm"] for r in rows]))}


def run_latency_bench(denoiser: Denoiser, body_model: BodyModel, traj: CpfTrajectory,
                      variants: tuple[LatencyVariant, ...] = LATENCY_VARIANTS,
                      val_data: str | Path | None = None, val_windows: int = 4,
                      val_length: int = 256, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Every variant streamed over `traj` (after one warm-up stream), then accuracy if asked."""
    from egoallo_ros.pipeline.metrics import foot_skate

    out: dict[str, Any] = {"variants": {}, "threads": torch.get_num_threads()}
    warm = CpfTrajectory(traj.timestamps_ns[:40], traj.T_world_cpf[:40], traj.floor_z)
    for v in variants:
        simulate_consumer(StreamingEstimator(denoiser, body_model, v.stream), warm)
    for v in variants:
        result, frames = simulate_consumer(StreamingEstimator(denoiser, body_model, v.stream),
                                           traj)
        result["foot_skate"] = foot_skate(np.stack([f.joints_world for f in frames]))
        result["settings"] = {"window": v.stream.window, "hop": v.stream.hop,
                              "warm_steps": v.stream.warm_steps,
                              "t_restart": v.stream.t_restart, "guidance": v.stream.guidance,
                              "guidance_iters": v.stream.guidance_iters,
                              "lookahead": v.stream.lookahead,
                              "seam_decay": v.stream.seam_decay,
                              "sample_every": v.stream.sample_every}
        out["variants"][v.name] = result
        log(f"latency {v.name}: start-up {result['startup_s']:.3f} s "
            f"({result['first_frames']} frames), then p50 {result['latency_p50_s']:.3f} s, p95 "
            f"{result['latency_p95_s']:.3f} s, max {result['latency_max_s']:.3f} s, burst "
            f"{result['max_burst_frames']}, jitter {result['output_jitter_ms']:.1f} ms, "
            f"RTF {result['streaming_rtf']:.2f}")
    if val_data is not None:
        out["accuracy"] = accuracy_on_val(denoiser, body_model, val_data, variants,
                                          length=val_length, max_windows=val_windows)
        log("accuracy: " + ", ".join(
            f"{k} {v['mpjpe_mm']:.1f} mm (skate {v['foot_skate']:.3f})"
            for k, v in out["accuracy"]["mean"].items()))
    return out


def format_latency_table(report: dict[str, Any]) -> str:
    """The consumer-side figures as a plain-text table."""
    lines = [f"{'latency (in process)':22s} {'start s':>7s} {'p50 s':>6s} {'p95 s':>6s} "
             f"{'max s':>6s} {'burst':>5s} {'jitter ms':>9s} {'RTF':>5s} {'skate':>6s} "
             f"{'seam/inner mm':>13s}"]
    for name, r in report["variants"].items():
        seam = (f"{r['seam_step_mm']:.1f}/{r['inner_step_mm']:.1f}"
                if r["seam_step_mm"] is not None and r["inner_step_mm"] is not None
                else str(r["seam_step_mm"]))
        lines.append(f"{name:22s} {r['startup_s']:7.3f} {r['latency_p50_s']:6.3f} "
                     f"{r['latency_p95_s']:6.3f} "
                     f"{r['latency_max_s']:6.3f} {r['max_burst_frames']:5d} "
                     f"{r['output_jitter_ms']:9.1f} {r['streaming_rtf']:5.2f} "
                     f"{r['foot_skate']:6.3f} {seam:>13s}")
    acc = report.get("accuracy")
    if acc:
        def pm(value: float | None) -> str:
            return "" if value is None else f" ± {value:.1f}"

        lines.append("accuracy on val slices, MPJPE mm ± SE (vs offline 30) / foot skate: "
                     + ", ".join(f"{k} {v['mpjpe_mm']:.1f}{pm(acc['stderr'][k]['mpjpe_mm'])} "
                                 f"({acc['mpjpe_vs_offline_30'][k] * 100:+.1f} %) / "
                                 f"{v['foot_skate']:.3f}" for k, v in acc["mean"].items()))
    return "\n".join(lines)
