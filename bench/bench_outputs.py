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

"""Per-frame output cost of the estimator node: every message of one frame, as CDR bytes.

Side by side, interleaved: the rosbags builders serialized field by field
(`to_cdr(frame_outputs(...))`, what the node did before) and `ros_convert.FrameCdr` (its
patched templates, what the node does now), for all 159 transforms on /tf (`joint_tf`) and
with only the body and teleop frames (`publish_joint_tf: false`).

    .venv/bin/python bench/bench_outputs.py [--repeats 300] [--json out/outputs.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.io import ros_convert as rc  # noqa: E402
from egoallo_ros.pipeline.stream import FrameEstimate  # noqa: E402


def frame(rng: np.random.Generator) -> FrameEstimate:
    """One frame of arbitrary values (the cost does not depend on them)."""
    q = rng.normal(size=(53, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    p = rng.normal(size=(53, 3))
    T = np.concatenate([q, p], axis=-1)
    return FrameEstimate(1_700_000_000_000_000_000, T[0], T[1], q[2:], T[2:],
                         rng.normal(size=(52, 3)), np.zeros(16), np.zeros(21), 0)


def main() -> int:
    """Print (and optionally write) the median ms per frame of each way, per TF setting."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    f = frame(rng)
    names = rc.OutputNames()
    t0 = time.perf_counter()
    fast = rc.FrameCdr(names)
    init_ms = (time.perf_counter() - t0) * 1e3
    offsets = rc.shape_offsets(f)
    ways = {"builders": lambda jt: [rc.to_cdr(m) for m in rc.frame_outputs(
        f, names, offsets=offsets, joint_tf=jt).values()],
        "templates": lambda jt: list(fast(f, offsets=offsets, joint_tf=jt).values())}
    report: dict[str, object] = {"templates_init_ms": init_ms}
    for jt in (True, False):
        times: dict[str, list[float]] = {k: [] for k in ways}
        for way in ways.values():
            way(jt)  # warm-up (rosbags compiles its serializers on first use)
        for _ in range(args.repeats):
            for k, way in ways.items():
                t = time.perf_counter()
                way(jt)
                times[k].append(time.perf_counter() - t)
        med = {k: float(np.median(v) * 1e3) for k, v in times.items()}
        report[f"joint_tf_{jt}"] = {**{f"{k}_ms": v for k, v in med.items()},
                                    "speedup": med["builders"] / med["templates"]}
        print(f"joint_tf={jt}: builders {med['builders']:.3f} ms, templates "
              f"{med['templates']:.3f} ms per frame ({med['builders'] / med['templates']:.1f}x)")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
