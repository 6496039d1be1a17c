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

"""Streaming in simulated time: the variant's estimator fed at the recorded pacing."""

from __future__ import annotations

from dataclasses import replace
import math
from typing import Any

import numpy as np
import torch

from egoallo_ros.bench.settings import StreamVariant
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.pipeline.stream import StreamingEstimator, WindowRun


def make_estimator(variant: StreamVariant, backends: dict[str, Denoiser], body_model: Any,
                   seed: int = 0) -> StreamingEstimator:
    """A streaming estimator for `variant` (falls back to eager when its backend is absent).

    Sets torch's thread count to the variant's (the caller restores it).
    """
    model = backends.get(variant.backend, backends["eager"])
    if variant.threads:
        torch.set_num_threads(variant.threads)
        from egoallo_ros.model.onnx import OnnxDenoiser

        if isinstance(model, OnnxDenoiser):
            model = OnnxDenoiser(model.onnx_path, model.config, threads=variant.threads)
    return StreamingEstimator(model, body_model, replace(variant.stream, seed=seed))


def simulate_stream(estimator: StreamingEstimator, traj: CpfTrajectory,
                    poll_s: float = 0.01) -> dict[str, Any]:
    """Feed poses at their recorded pacing to one worker, as the estimator node does.

    Simulated time: pose i arrives at (stamp_i − stamp_0); the worker (polling every `poll_s`
    when idle) feeds each pose once it has arrived; a window occupies it for its measured wall
    time. When the stream ends the frames short of a hop are flushed (the node does so once
    its input has been idle for `idle_flush_s`; here the end is known at once), so every frame
    is emitted. A frame's latency is its emission time minus its pose's arrival, so it counts
    the wait for the hop, any backlog and the window itself. RTF = stream duration / total
    processing time.
    """
    stamps = np.asarray(traj.timestamps_ns, dtype=np.int64)
    arrival = (stamps - stamps[0]) * 1e-9
    estimator.set_floor_z(traj.floor_z)
    arrival_of = {int(s): float(a) for s, a in zip(stamps, arrival)}
    now = 0.0
    windows: list[WindowRun] = []
    latencies: list[float] = []

    def emitted(frames: list[Any]) -> None:
        nonlocal now
        if not frames or estimator.last_window is None:
            return
        windows.append(estimator.last_window)
        now += estimator.last_window.wall_s
        latencies.extend(now - arrival_of[f.timestamp_ns] for f in frames)

    for i in range(len(stamps)):
        if arrival[i] > now:
            now = math.ceil(arrival[i] / poll_s - 1e-9) * poll_s
        emitted(estimator.feed(int(stamps[i]), traj.T_world_cpf[i]))
    emitted(estimator.flush())
    duration = float(arrival[-1] - arrival[0]) + (float(np.median(np.diff(arrival)))
                                                  if len(arrival) > 1 else 0.0)
    busy = sum(w.wall_s for w in windows)
    busy_cpu = sum(w.cpu_s for w in windows)
    lat = np.asarray(latencies) if latencies else np.zeros(1)
    full = [w.wall_s for w in windows if w.buffer_fill == estimator.config.window + 1]
    return {
        "duration_s": duration, "poses": int(len(stamps)), "frames_emitted": len(latencies),
        "windows": len(windows), "processing_s": busy, "processing_cpu_s": busy_cpu,
        "rtf": duration / busy if busy > 0 else float("inf"),
        "rtf_cpu": duration / busy_cpu if busy_cpu > 0 else float("inf"),
        "latency_p50_s": float(np.percentile(lat, 50)),
        "latency_p95_s": float(np.percentile(lat, 95)),
        "latency_max_s": float(lat.max()),
        "window_wall_s_median": float(np.median([w.wall_s for w in windows]))
        if windows else None,
        "full_window_wall_s_median": float(np.median(full)) if full else None,
        "latencies_s": [float(v) for v in latencies],
        "window_wall_s": [w.wall_s for w in windows],
    }


def prefix_of(traj: CpfTrajectory, seconds: float | None) -> CpfTrajectory:
    if seconds is None:
        return traj
    stamps = np.asarray(traj.timestamps_ns)
    n = int(np.searchsorted(stamps, stamps[0] + seconds * 1e9)) + 1
    return CpfTrajectory(stamps[:n], traj.T_world_cpf[:n], traj.floor_z)
