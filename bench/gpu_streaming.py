"""Streaming latency of the official-size denoiser on one CUDA GPU (bf16 autocast), one run.

Runs, side by side on the same GPU: the forward of one 128-frame window in fp32 and under bf16
autocast, the bf16-vs-fp32 output difference, and the demo bag streamed at its recorded 30 Hz
pacing (simulated time, exactly as `egoallo bench` does on the CPU) with the cold 10-step
sampler and with the warm-started 4-step one. The sampler's arithmetic stays in fp32 on the CPU;
only the network runs on the GPU (the "device" backend), which moves ~0.25 MB per call.

Needs a CUDA build of torch 2.13 in the venv (the CPU wheel reports no GPU). Exits 2 with a
message when CUDA is not available.

    .venv/bin/python bench/gpu_streaming.py --json out/gpu_streaming.json
    .venv/bin/python bench/gpu_streaming.py --checkpoint path/to/official_run --json out/g.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.bench import DEMO_BAG, machine_info, simulate_stream, write_json  # noqa: E402
from egoallo_ros.model.backends import BackendOptions, Denoiser, open_denoiser  # noqa: E402
from egoallo_ros.model.config import NAMED_CONFIGS  # noqa: E402
from egoallo_ros.model.network import EgoDenoiser  # noqa: E402
from egoallo_ros.pipeline.stream import StreamConfig, StreamingEstimator  # noqa: E402


def _forward_ms(model: Denoiser, repeats: int) -> float:
    """Median ms of one (1, 128, D) forward, including the host↔device copies."""
    gen = torch.Generator().manual_seed(0)
    D = model.config.d_state
    x = torch.randn(1, 128, D, generator=gen)
    t = torch.full((1,), 500, dtype=torch.long)
    q = torch.nn.functional.normalize(torch.randn(1, 128, 4, generator=gen), dim=-1)
    P = torch.cat((q, torch.randn(1, 128, 3, generator=gen)), dim=-1)
    times = []
    with torch.inference_mode():
        for i in range(repeats + 3):
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            model(x, t, P, P, project_output_rotmats=False)
            torch.cuda.synchronize()
            if i >= 3:  # warm-up: cuBLAS handles, autotuning
                times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    """Measure and print; write --json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="denoiser checkpoint folder "
                    "(default: random weights of --config; timings do not depend on them)")
    ap.add_argument("--config", default="official", choices=sorted(NAMED_CONFIGS))
    ap.add_argument("--bag", default=str(DEMO_BAG))
    ap.add_argument("--hop", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    if not torch.cuda.is_available():
        print(f"gpu_streaming: CUDA is not available (torch {torch.__version__}, "
              f"built with CUDA {torch.version.cuda}); this benchmark needs an NVIDIA GPU and "
              "a CUDA build of torch", file=sys.stderr)
        return 2
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.io.bags import read_cpf_trajectory

    if args.checkpoint:
        from egoallo_ros.model.checkpoint import load_denoiser

        base = load_denoiser(args.checkpoint).eval()
        source = f"checkpoint {args.checkpoint}"
    else:
        torch.manual_seed(0)
        base = EgoDenoiser(NAMED_CONFIGS[args.config]).eval()
        source = f"random weights ({args.config})"
    params = sum(p.numel() for p in base.parameters())
    fp32 = open_denoiser("device", base, BackendOptions(device="cuda"))
    # Shares the same weights on the GPU.
    bf16 = open_denoiser("device", base,
                         BackendOptions(device="cuda", autocast_dtype=torch.bfloat16))
    report: dict = {"machine": machine_info(), "model": {"source": source, "params": params}}

    report["forward_ms"] = {"cuda_fp32": _forward_ms(fp32, args.repeats),
                            "cuda_bf16": _forward_ms(bf16, args.repeats)}
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(1, 128, base.config.d_state, generator=gen)
    q = torch.nn.functional.normalize(torch.randn(1, 128, 4, generator=gen), dim=-1)
    P = torch.cat((q, torch.randn(1, 128, 3, generator=gen)), dim=-1)
    t = torch.full((1,), 200, dtype=torch.long)
    with torch.inference_mode():
        diff = (bf16(x, t, P, P) - fp32(x, t, P, P)).abs().max().item()
    report["bf16_vs_fp32_max_abs_diff"] = diff

    traj = read_cpf_trajectory(args.bag)
    body_model = BodyModel.load()
    variants = {
        "bf16_cold10": (bf16, StreamConfig(hop=args.hop, steps=10, warm_start=False)),
        "bf16_warm4": (bf16, StreamConfig(hop=args.hop, steps=10, warm_steps=4,
                                          t_restart=400)),
        "fp32_cold10": (fp32, StreamConfig(hop=args.hop, steps=10, warm_start=False)),
    }
    report["streaming"] = {}
    for name, (model, cfg) in variants.items():
        warm = StreamingEstimator(model, body_model, cfg)
        for s, T in zip(traj.timestamps_ns[:40], traj.T_world_cpf[:40]):
            warm.feed(int(s), T)
        r = simulate_stream(StreamingEstimator(model, body_model, cfg), traj)
        r.pop("latencies_s")
        report["streaming"][name] = r
    main_r = report["streaming"]["bf16_cold10"]
    report.update(streaming_rtf=main_r["rtf"], latency_p50_s=main_r["latency_p50_s"],
                  latency_p95_s=main_r["latency_p95_s"])

    m = report["machine"]
    print(f"{m.get('gpu')}, torch {m['torch']}; {source}, {params / 1e6:.1f} M params")
    print(f"forward 128 frames: fp32 {report['forward_ms']['cuda_fp32']:.1f} ms, "
          f"bf16 {report['forward_ms']['cuda_bf16']:.1f} ms; bf16 vs fp32 max |Δ| {diff:.2e}")
    print(f"{'streaming':14s} {'RTF':>7s} {'p50 s':>7s} {'p95 s':>7s} {'max s':>7s} "
          f"{'window s':>9s}")
    for name, r in report["streaming"].items():
        print(f"{name:14s} {r['rtf']:7.2f} {r['latency_p50_s']:7.3f} {r['latency_p95_s']:7.3f} "
              f"{r['latency_max_s']:7.3f} {r['window_wall_s_median']:9.3f}")
    if args.json:
        print(f"wrote {write_json(report, args.json)}")
    else:
        print(json.dumps({k: report[k] for k in ("streaming_rtf", "latency_p50_s",
                                                 "latency_p95_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
