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

"""Time per LM iteration of the guidance: structured (banded) vs dense torch, same problem.

A thin script over `egoallo_ros.bench.guidance` (what each row measures is described there):
the table over clip lengths and modes, optionally as JSON.

    .venv/bin/python bench/bench_guidance.py                 # T = 32 … 1024, 3 modes
    .venv/bin/python bench/bench_guidance.py --T 128 1024 --json out/bench_guidance.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import sys
import tempfile

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.bench.guidance import bench_row, MODES  # noqa: E402
from egoallo_ros.guidance.synthetic import load_body_model  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Print the table; optionally write JSON."""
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
