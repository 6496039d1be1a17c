"""Time per LM iteration of the guidance: structured (banded) vs dense torch, same problem.

Each row builds one synthetic clip (`egoallo_ros.guidance.synthetic`: the shipped body model if
present), then times full LM iterations (linearize + solve + evaluate the proposal; tolerances
off so every iteration runs) and reports the best of `--repeats`. The dense LM shares the exact
residuals and Jacobian blocks but forms the (T·J·3)² normal matrix and factors it with
torch.linalg.cholesky; it only runs where that matrix is at most `--dense-max-vars` wide (it is
O(N²) memory and O(N³) time), and the table says where it was skipped.

    .venv/bin/python bench/bench_guidance.py                 # T = 32 … 1024, 3 modes
    .venv/bin/python bench/bench_guidance.py --T 128 1024 --json out/bench_guidance.json
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import json
import os
from pathlib import Path
import platform
import sys
import tempfile
import time

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.guidance.dense import solve_lm_dense  # noqa: E402
from egoallo_ros.guidance.optimizer import build_problem  # noqa: E402
from egoallo_ros.guidance.params import GuidanceParams  # noqa: E402
from egoallo_ros.guidance.solver import solve_lm  # noqa: E402
from egoallo_ros.guidance.synthetic import (  # noqa: E402
    clip_hand_observations,
    load_body_model,
    make_clip,
)

MODES = {
    "body": ("no_hands", "body only (63 vars/frame)"),
    "hands": ("hamer_wrist", "hands + wrist SE(3) (153 vars/frame)"),
    "reproj": ("hamer_reproj2", "hands + wrist + reprojection, post phase (153, coupled)"),
}


def _time_lm(run, iters: int, repeats: int) -> float:
    """Best-of-repeats seconds per LM iteration (the machine may be shared)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = run(iters)
        dt = time.perf_counter() - t0
        if result.iterations != iters:
            raise RuntimeError(f"LM stopped after {result.iterations} of {iters} iterations")
        best = min(best, dt / iters)
    return best


def bench_row(model, key: str, T: int, samples: int, iters: int, repeats: int,
              dense_max_vars: int, dense_iters: int) -> dict:
    mode, _ = MODES[key]
    clip = make_clip(model, T, S=samples, arm_noise=0.2, hand_noise=0.2)
    hands = clip_hand_observations(model, clip) if key != "body" else None
    params = replace(GuidanceParams.defaults(mode, "post"), cost_tolerance=0.0,
                     parameter_tolerance=0.0, gradient_tolerance=0.0)
    problem = build_problem(model, clip.T_world_cpf, clip.init, params, hands=hands)
    n_vars = T * problem.J * 3
    with torch.no_grad():
        solve_lm(problem, max_iters=1)  # warm-up (allocator, lazy tables)
        structured = _time_lm(lambda k: solve_lm(problem, max_iters=k), iters, repeats)
        # Split one iteration into its parts for the table.
        ev = problem.evaluate(problem.q_init)
        t0 = time.perf_counter()
        system = problem.linearize(ev)
        t1 = time.perf_counter()
        system.solve(torch.full((samples,), 0.1, dtype=problem.dtype))
        t2 = time.perf_counter()
        problem.evaluate(problem.q_init)
        t3 = time.perf_counter()
        dense, dense_note = None, ""
        if n_vars <= dense_max_vars:
            dense = _time_lm(lambda k: solve_lm_dense(problem, "structured", max_iters=k),
                             dense_iters, 1)
        else:
            dense_note = (f"skipped: N = {n_vars} > {dense_max_vars} "
                          f"(H alone {n_vars ** 2 * 4 * samples / 2 ** 30:.1f} GiB, "
                          f"~N³/3 = {n_vars ** 3 / 3e9:.0f} GFLOP per factorization)")
    return {
        "mode": key, "guidance_mode": mode, "T": T, "samples": samples,
        "vars_per_frame": problem.J * 3, "coupled_vars_per_frame": 3 * len(problem.coupled_joints),
        "structured_ms_per_iter": 1e3 * structured,
        "structured_us_per_frame_iter": 1e6 * structured / T,
        "linearize_ms": 1e3 * (t1 - t0), "solve_ms": 1e3 * (t2 - t1),
        "evaluate_ms": 1e3 * (t3 - t2),
        "dense_ms_per_iter": None if dense is None else 1e3 * dense,
        "dense_note": dense_note,
        "speedup_vs_dense": None if dense is None else dense / structured,
        "speedup_vs_reference_1s_at_T128": (1.0 * T / 128) / structured,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=int, nargs="+", default=[32, 128, 512, 1024])
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES))
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--iters", type=int, default=3, help="timed LM iterations per repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dense-max-vars", type=int, default=8100,
                    help="largest T·J·3 for the dense LM (8064 = body at T = 128)")
    ap.add_argument("--dense-iters", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        model = load_body_model(tmp)
    rows = []
    print(f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, load avg "
          f"{os.getloadavg()[0]:.1f}, S = {args.samples}, float32")
    header = (f"{'mode':7s} {'T':>5s} {'vars':>5s} {'coupled':>7s} {'ms/iter':>9s} "
              f"{'µs/frame':>9s} {'lin':>7s} {'solve':>7s} {'eval':>6s} {'dense ms/iter':>14s} "
              f"{'×dense':>7s} {'×ref':>6s}")
    print(header)
    print("-" * len(header))
    for key in args.modes:
        for T in args.T:
            r = bench_row(model, key, T, args.samples, args.iters, args.repeats,
                          args.dense_max_vars, args.dense_iters)
            rows.append(r)
            dense = "—" if r["dense_ms_per_iter"] is None else f"{r['dense_ms_per_iter']:.0f}"
            speed = "—" if r["speedup_vs_dense"] is None else f"{r['speedup_vs_dense']:.0f}"
            print(f"{key:7s} {T:5d} {r['vars_per_frame']:5d} {r['coupled_vars_per_frame']:7d} "
                  f"{r['structured_ms_per_iter']:9.1f} {r['structured_us_per_frame_iter']:9.0f} "
                  f"{r['linearize_ms']:7.1f} {r['solve_ms']:7.1f} {r['evaluate_ms']:6.1f} "
                  f"{dense:>14s} {speed:>7s} {r['speedup_vs_reference_1s_at_T128']:6.1f}",
                  flush=True)
    for r in rows:
        if r["dense_note"]:
            print(f"  dense {r['mode']} T={r['T']}: {r['dense_note']}")
    print("×ref: vs the reference's ~1 s per iteration at T = 128 (scaled linearly in T).")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"torch": torch.__version__, "threads": args.threads, "cpus": os.cpu_count(),
                "load_avg": os.getloadavg(), "samples": args.samples, "dtype": "float32"}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
