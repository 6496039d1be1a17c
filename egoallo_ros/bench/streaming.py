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
from typing import Any

import numpy as np
import torch

from egoallo_ros.bench.latency import simulate_consumer
from egoallo_ros.bench.settings import StreamVariant
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.pipeline.stream import StreamingEstimator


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

    The simulation is `bench.latency.simulate_consumer` (pose i arrives at stamp_i − stamp_0,
    each `feed` occupies the worker for its measured time, the stream ends with a `flush`, so
    every frame is emitted); this gives its figures under the throughput names of the main
    bench. A frame's latency counts the wait for the hop, any backlog and the window itself.
    RTF = stream duration / total processing time.
    """
    r, _ = simulate_consumer(estimator, traj, poll_s)
    return {
        "duration_s": r["duration_s"], "poses": r["poses"], "frames_emitted": r["frames_returned"],
        "windows": r["windows"], "processing_s": r["processing_s"],
        "processing_cpu_s": r["processing_cpu_s"], "rtf": r["streaming_rtf"],
        "rtf_cpu": r["streaming_rtf_cpu"],
        **{k: r[k] for k in ("latency_p50_s", "latency_p95_s", "latency_max_s",
                             "window_wall_s_median", "full_window_wall_s_median",
                             "latencies_s", "window_wall_s")},
    }


def prefix_of(traj: CpfTrajectory, seconds: float | None) -> CpfTrajectory:
    if seconds is None:
        return traj
    stamps = np.asarray(traj.timestamps_ns)
    n = int(np.searchsorted(stamps, stamps[0] + seconds * 1e9)) + 1
    return CpfTrajectory(stamps[:n], traj.T_world_cpf[:n], traj.floor_z)
