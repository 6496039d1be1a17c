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

"""Streamed accuracy of a prior on held-out slices, and two priors paired per slice.

The low-latency stream (the node's default) publishes each window's newest frames, so a prior
trained for it is judged there too, beside `egoallo evaluate-set`'s offline score:

    stream_accuracy.py score --data runs/bandai_train.h5 --checkpoint CKPT --out A.json
    stream_accuracy.py pair A.json B.json    # A − B per slice, mean ± SE, per setting

`--live-skate-weights W …` and `--seam-decays D …` score the stream at those live skating
weights or seam decays too (beside the preset's); `pair A.json A.json --setting
low_latency_skate50 low_latency` pairs two of them.

`score` runs `bench.latency.accuracy_on_val` (the offline 30-step sampler and the low-latency
stream, no DDS) on `--windows` deterministic val slices of `--length` frames.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import json
import math
from pathlib import Path
import sys


def _score(args: argparse.Namespace) -> int:
    import torch

    from egoallo_ros.bench.latency import accuracy_on_val, LatencyVariant
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.pipeline.estimate import load_default_denoiser
    from egoallo_ros.pipeline.stream import LOW_LATENCY

    torch.set_num_threads(1)
    denoiser = load_default_denoiser(args.checkpoint).eval()
    variants = [LatencyVariant("low_latency", LOW_LATENCY)]
    variants += [LatencyVariant(f"low_latency_skate{w:g}",
                                replace(LOW_LATENCY, live_skate_weight=w))
                 for w in args.live_skate_weights]
    variants += [LatencyVariant(f"low_latency_seam{d:g}", replace(LOW_LATENCY, seam_decay=d))
                 for d in args.seam_decays]
    report = accuracy_on_val(denoiser, BodyModel.load(), args.data, tuple(variants),
                             length=args.length, max_windows=args.windows, seed=args.seed)
    report["checkpoint"] = str(args.checkpoint)
    Path(args.out).write_text(json.dumps(report, indent=1))
    mocap = report["mocap_acceleration_mm"]
    for name, m in report["mean"].items():
        print(f"{name}: {m['mpjpe_mm']:.1f} mm, skate {m['foot_skate']:.2f}, acceleration "
              f"{m['acceleration_mm']:.2f} mm/frame² (mocap {mocap:.2f})")
    return 0


def _pair(args: argparse.Namespace) -> int:
    a, b = (json.loads(Path(p).read_text()) for p in (args.a, args.b))
    rows_b = {r["clip"]: r for r in b["clips"]}
    rows = [(r, rows_b[r["clip"]]) for r in a["clips"] if r["clip"] in rows_b]
    if len(rows) < 2:
        print("pair: fewer than 2 slices in common", file=sys.stderr)
        return 1
    out = {}
    names = ([(n, n) for n in a["mean"] if n in b["mean"]] if args.setting is None
             else [tuple(args.setting)])
    for name, name_b in names:
        for key in ("mpjpe_mm", "foot_skate", "acceleration_mm", "mpjpe_legs_mm",
                    "mpjpe_arms_mm"):
            if key not in rows[0][0][name]:
                continue
            d = [ra[name][key] - rb[name_b][key] for ra, rb in rows]
            mean = sum(d) / len(d)
            se = math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d))
            better = sum(x < 0 for x in d)
            out[f"{name}.{key}"] = {"a": sum(ra[name][key] for ra, _ in rows) / len(rows),
                                    "b": sum(rb[name_b][key] for _, rb in rows) / len(rows),
                                    "a_minus_b": mean, "se": se, "a_better": better,
                                    "n": len(d)}
            print(f"{name}.{key}: {out[f'{name}.{key}']['a']:.2f} vs "
                  f"{out[f'{name}.{key}']['b']:.2f}: {mean:+.2f} ± {se:.2f} "
                  f"(a better on {better}/{len(d)})")
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(required=True)
    p = sub.add_parser("score")
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: shipped)")
    p.add_argument("--windows", type=int, default=32)
    p.add_argument("--length", type=int, default=128)
    p.add_argument("--seed", type=int, default=0,
                   help="the sampler seed, offline and streamed (0: the files scored so far)")
    p.add_argument("--live-skate-weights", type=float, nargs="*", default=[],
                   help="also the low-latency stream with these live skating weights")
    p.add_argument("--seam-decays", type=float, nargs="*", default=[],
                   help="also the low-latency stream with these seam decays")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_score)
    p = sub.add_parser("pair")
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--setting", nargs=2, metavar=("A_NAME", "B_NAME"), default=None,
                   help="pair only A's setting A_NAME with B's B_NAME (default: every name "
                        "both have, each with itself)")
    p.add_argument("--out", default=None)
    p.set_defaults(func=_pair)
    args = parser.parse_args()
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
