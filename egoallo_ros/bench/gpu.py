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

"""Streaming latency with the network on an accelerator (bf16 autocast), side by side with fp32.

Measured on one device: the forward of one 128-frame window in fp32 and under bf16 autocast,
the bf16-vs-fp32 output difference, and a trajectory streamed at its recorded pacing
(simulated time, exactly as `egoallo bench` does on the CPU) with the cold 10-step sampler and
with the warm-started 4-step one. The sampler's arithmetic stays in fp32 on the CPU; only the
network runs on the device (the "device" backend), which moves ~0.25 MB per call. Written for
CUDA; `device="cpu"` runs the same code (the test does, with a tiny model).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from egoallo_ros.bench.machine import machine_info
from egoallo_ros.bench.streaming import simulate_stream
from egoallo_ros.body.model import BodyModel
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import BackendOptions, Denoiser, open_denoiser
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.pipeline.stream import StreamConfig, StreamingEstimator


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def forward_ms(model: Denoiser, repeats: int, device: str, warmup: int = 3) -> float:
    """Median ms of one (1, 128, D) forward, including the host↔device copies."""
    gen = torch.Generator().manual_seed(0)
    D = model.config.d_state
    x = torch.randn(1, 128, D, generator=gen)
    t = torch.full((1,), 500, dtype=torch.long)
    q = torch.nn.functional.normalize(torch.randn(1, 128, 4, generator=gen), dim=-1)
    P = torch.cat((q, torch.randn(1, 128, 3, generator=gen)), dim=-1)
    times = []
    with torch.inference_mode():
        for i in range(repeats + warmup):
            _sync(device)
            t0 = time.perf_counter()
            model(x, t, P, P, project_output_rotmats=False)
            _sync(device)
            if i >= warmup:  # warm-up: cuBLAS handles, autotuning
                times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def device_streaming_report(base: EgoDenoiser, source: str, traj: CpfTrajectory,
                            body_model: BodyModel, device: str = "cuda", hop: int = 16,
                            repeats: int = 20) -> dict[str, Any]:
    """Measure fp32 and bf16 on `device`; the JSON-able report.

    Keys: `forward_ms`, `bf16_vs_fp32_max_abs_diff`, `streaming` per variant, and
    `streaming_rtf`/`latency_p50_s`/`latency_p95_s` of bf16 cold 10 steps. Moves `base` to
    `device` (both backends share its weights there).
    """
    params = sum(p.numel() for p in base.parameters())
    fp32 = open_denoiser("device", base, BackendOptions(device=device))
    bf16 = open_denoiser("device", base,
                         BackendOptions(device=device, autocast_dtype=torch.bfloat16))
    report: dict[str, Any] = {"machine": machine_info(),
                              "model": {"source": source, "params": params}}
    report["forward_ms"] = {f"{torch.device(device).type}_fp32": forward_ms(fp32, repeats, device),
                            f"{torch.device(device).type}_bf16": forward_ms(bf16, repeats, device)}
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(1, 128, base.config.d_state, generator=gen)
    q = torch.nn.functional.normalize(torch.randn(1, 128, 4, generator=gen), dim=-1)
    P = torch.cat((q, torch.randn(1, 128, 3, generator=gen)), dim=-1)
    t = torch.full((1,), 200, dtype=torch.long)
    with torch.inference_mode():
        diff = (bf16(x, t, P, P) - fp32(x, t, P, P)).abs().max().item()
    report["bf16_vs_fp32_max_abs_diff"] = diff
    variants = {
        "bf16_cold10": (bf16, StreamConfig(hop=hop, steps=10, warm_start=False)),
        "bf16_warm4": (bf16, StreamConfig(hop=hop, steps=10, warm_steps=4)),
        "fp32_cold10": (fp32, StreamConfig(hop=hop, steps=10, warm_start=False)),
    }
    report["streaming"] = {}
    for name, (model, cfg) in variants.items():
        warm = StreamingEstimator(model, body_model, cfg)
        for s, T in zip(traj.timestamps_ns[:40], traj.T_world_cpf[:40]):
            warm.feed(int(s), T)
        r = simulate_stream(StreamingEstimator(model, body_model, cfg), traj)
        r.pop("latencies_s")
        report["streaming"][name] = r
    main = report["streaming"]["bf16_cold10"]
    report.update(streaming_rtf=main["rtf"], latency_p50_s=main["latency_p50_s"],
                  latency_p95_s=main["latency_p95_s"])
    return report


def format_device_report(report: dict[str, Any]) -> str:
    """The report as a short plain-text table."""
    m = report["machine"]
    fw = list(report["forward_ms"].items())
    lines = [
        f"{m.get('gpu', 'no GPU')}, torch {m['torch']}; {report['model']['source']}, "
        f"{report['model']['params'] / 1e6:.1f} M params",
        "forward 128 frames: " + ", ".join(f"{k} {v:.1f} ms" for k, v in fw)
        + f"; bf16 vs fp32 max |Δ| {report['bf16_vs_fp32_max_abs_diff']:.2e}",
        f"{'streaming':14s} {'RTF':>7s} {'p50 s':>7s} {'p95 s':>7s} {'max s':>7s} "
        f"{'window s':>9s}",
    ]
    for name, r in report["streaming"].items():
        lines.append(f"{name:14s} {r['rtf']:7.2f} {r['latency_p50_s']:7.3f} "
                     f"{r['latency_p95_s']:7.3f} {r['latency_max_s']:7.3f} "
                     f"{r['window_wall_s_median']:9.3f}")
    return "\n".join(lines)
