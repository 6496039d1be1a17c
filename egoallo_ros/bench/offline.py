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

"""Offline `estimate` throughput, and accuracy of the streaming variants against truth."""

from __future__ import annotations

from pathlib import Path
import time
from typing import Any

import numpy as np

from egoallo_ros.bench.settings import StreamVariant
from egoallo_ros.bench.streaming import make_estimator
from egoallo_ros.diffusion.sampler import SamplerConfig
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.pipeline.stream import StreamingEstimator


def ping_pong(traj: CpfTrajectory, length: int) -> CpfTrajectory:
    """`length` + 1 poses: the trajectory forwards, backwards, … (continuous; for timing)."""
    idx: list[int] = []
    n = len(traj.timestamps_ns)
    forward = True
    while len(idx) < length + 1:
        seq = range(n) if forward else range(n - 2, 0, -1)
        idx.extend(seq)
        forward = not forward
    idx = idx[:length + 1]
    stamps = traj.timestamps_ns[0] + np.arange(length + 1, dtype=np.int64) * 33_333_333
    return CpfTrajectory(stamps, traj.T_world_cpf[idx], traj.floor_z)


def bench_offline(backends: dict[str, Denoiser], body_model: Any, traj: CpfTrajectory,
                  lengths: tuple[int, ...], steps: int) -> list[dict[str, Any]]:
    """Offline `estimate` seconds and frames/s per sequence length and backend."""
    from egoallo_ros.pipeline.estimate import estimate

    rows = []
    for length in lengths:
        sub = ping_pong(traj, length)
        for name, m in backends.items():
            if name == "compile":
                continue  # compiled for B = 1, T = 128 only; the offline batch differs
            t0 = time.perf_counter()
            estimate(sub, m, body_model, sampler=SamplerConfig(steps=steps))
            dt = time.perf_counter() - t0
            rows.append({"backend": name, "frames": length, "steps": steps, "seconds": dt,
                         "frames_per_s": length / dt, "rtf": length / 30.0 / dt})
    return rows


def stream_frames(estimator: StreamingEstimator, traj: CpfTrajectory) -> dict[int, np.ndarray]:
    """Joints (52, 3) per stamp of every frame (the remainder flushed at the end)."""
    estimator.set_floor_z(traj.floor_z)
    frames = [f for s, T in zip(traj.timestamps_ns, traj.T_world_cpf)
              for f in estimator.feed(int(s), T)]
    frames += estimator.flush()
    return {f.timestamp_ns: f.joints_world for f in frames}


def bench_accuracy(model: EgoDenoiser, backends: dict[str, Denoiser], body_model: Any,
                   clips: tuple[Path, ...], variants: tuple[StreamVariant, ...],
                   max_frames: int = 600) -> dict[str, Any]:
    """MPJPE (mm) of the full 30-step offline sampler and of each streaming variant vs truth.

    Clips are `egoallo cpf-from-bvh` npz files (source world, floor at `floor_z`).
    """
    from egoallo_ros.pipeline.estimate import estimate
    from egoallo_ros.pipeline.metrics import mpjpe_mm

    per_clip = []
    for clip in clips:
        data = np.load(clip)
        n = min(len(data["timestamps_ns"]), max_frames + 1)
        traj = CpfTrajectory(data["timestamps_ns"][:n].astype(np.int64),
                             data["Ts_world_cpf"][:n].astype(np.float64),
                             float(data["floor_z"]))
        gt = data["joints_world"][1:n]
        row: dict[str, Any] = {"clip": Path(clip).name, "frames": n - 1}
        offline = estimate(traj, model, body_model, sampler=SamplerConfig(steps=30))
        row["offline_30"] = mpjpe_mm(offline.joints_world[0], gt)
        for v in variants:
            frames = stream_frames(make_estimator(v, backends, body_model), traj)
            pred = np.stack([frames[int(s)] for s in traj.timestamps_ns[1:]])
            row[v.name] = mpjpe_mm(pred, gt)
        per_clip.append(row)
    keys = ["offline_30", *(v.name for v in variants)]
    mean = {k: float(np.mean([r[k] for r in per_clip])) for k in keys}
    ref = mean["offline_30"]
    return {"clips": per_clip, "mean_mpjpe_mm": mean,
            "relative_to_offline_30": {k: mean[k] / ref - 1.0 for k in keys if ref > 0}}
