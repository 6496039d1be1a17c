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

"""Per-frame latency of the hand pipeline on this CPU: rectify, MediaPipe detect, hand fit.

A thin script over `egoallo_ros.bench.hands` on the real Aria VRS frames (shared data), and the
fit alone for batches of synthetic hands.

    .venv/bin/python bench/bench_hands.py
    .venv/bin/python bench/bench_hands.py --repeats 3 --json out/bench_hands.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import sys

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.bench.hands import bench_fit, bench_frames  # noqa: E402

DEFAULT_VRS = Path(__file__).resolve().parents[2] / "shared/data/aria/aea/recording.vrs"


def main(argv: list[str] | None = None) -> int:
    """Run and print the table; optionally write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vrs", type=Path, default=DEFAULT_VRS)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 2, 8])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = bench_fit(args.batches, args.repeats)
    if args.vrs.is_file():
        try:
            rows.update(bench_frames(args.vrs, args.repeats))
        except ImportError as exc:
            print(f"skipping detection: {exc}")
    else:
        print(f"skipping detection: no {args.vrs}")
    print(f"{'stage':28s} {'median ms':>10s} {'best ms':>9s} {'n':>4s}")
    for k, v in rows.items():
        extra = f"  ({v['per_hand_ms']:.1f} ms/hand)" if "per_hand_ms" in v else ""
        print(f"{k:28s} {v['median_ms']:10.1f} {v['best_ms']:9.1f} {v['n']:4d}{extra}")
    meta = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "load_avg_1m": os.getloadavg()[0]}
    print(f"cpu cores {meta['cores']}, torch threads {meta['torch_threads']}, "
          f"1-min load {meta['load_avg_1m']:.1f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
