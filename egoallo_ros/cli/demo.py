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

"""`egoallo demo`: replay the embedded Aria bag through the real nodes over DDS and record it.

The replay (bag player → pose node → estimator → recorder, loopback DDS, one process) is
`egoallo_ros.nodes.replay`; the recorder `egoallo_ros.nodes.recorder`. With `--hands` the image
node runs too (MediaPipe on the bag's RGB frames, into the estimator's hand guidance).

Outputs of the command: `estimate.mcap` (inputs and every output as they arrived; log time =
header stamp, the latched shape outputs at their window's first frame), `estimate.npz`
(`Estimate.to_npz_dict` keys, from the frames the node published) and `demo.png`
(`egoallo render` of the recording: the body on the floor under the head path).

Heavy imports (rclpy, torch, the renderer) happen inside the functions, so `egoallo --help` stays
fast.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import time

import numpy as np

from egoallo_ros.io.demo_data import DEMO_BAG, demo_bag
from egoallo_ros.nodes import dds_env


def demo_checkpoint(explicit: str | None = None) -> str:
    """The estimator's `checkpoint` parameter: `explicit`, else "" (the shipped motion prior).

    A missing shipped prior is an error, never a silent switch to random weights.
    """
    if explicit:
        return explicit
    from egoallo_ros.model.checkpoint import CONFIG_FILE
    from egoallo_ros.pipeline.estimate import DEFAULT_CHECKPOINT

    if not (DEFAULT_CHECKPOINT / CONFIG_FILE).is_file():
        raise FileNotFoundError(f"the shipped motion prior {DEFAULT_CHECKPOINT} is missing")
    return ""


# --- the command --------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `demo`."""
    p = subparsers.add_parser(
        "demo", help="replay the embedded Aria bag through the nodes over loopback DDS; record "
        "estimate.mcap, estimate.npz and render demo.png")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    p.add_argument("--bag", type=Path, default=DEMO_BAG, help="input bag (default: the demo)")
    p.add_argument("--checkpoint", default=None,
                   help="denoiser checkpoint (default: the shipped motion prior; "
                   "random:<tiny|small|official> = random weights, plumbing only)")
    p.add_argument("--body-model", default="", help="SMPL-H-layout npz (default: shipped)")
    p.add_argument("--steps", type=int, default=10, help="sampler steps per window")
    p.add_argument("--seed", type=int, default=0, help="sampler seed")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="give up when the graph has not drained S seconds after playing")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: the estimator shares small machines)")
    p.add_argument("--hands", action="store_true",
                   help="also run the image node on the bag's RGB frames (MediaPipe) and guide "
                   "the estimator with its hands (post guidance)")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    import torch

    dds_env.apply(os.environ, os.getpid(), force=False)  # the caller's own settings win
    torch.set_num_threads(max(1, args.threads))
    checkpoint = demo_checkpoint(args.checkpoint)
    if checkpoint.startswith("random:"):
        print(f"egoallo demo: {checkpoint} weights, so the body is plumbing, not an estimate",
              file=sys.stderr)
    bag = demo_bag() if args.bag == DEMO_BAG else args.bag
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    from egoallo_ros.nodes.replay import run_replay
    from egoallo_ros.pipeline.estimate import Estimate

    result = run_replay(bag, record=out / "estimate.mcap", checkpoint=checkpoint,
                        steps=args.steps, seed=args.seed, rate=args.rate,
                        body_model=args.body_model, timeout_s=args.timeout, hands=args.hands,
                        log=lambda s: print(s, file=sys.stderr))
    t_replay = time.perf_counter() - t0
    counts = result.recorded
    npz = Estimate.from_frames(result.frames).to_npz_dict()
    np.savez(out / "estimate.npz", allow_pickle=False, **npz)  # never a pickle in the file
    from egoallo_ros.body.joints import FOOT_JOINTS_52

    feet = npz["joints_world"][0][:, list(FOOT_JOINTS_52), 2].min(axis=1) - result.bag.floor_z
    from egoallo_ros.viz.render import render

    picture = render(out / "estimate.mcap", out / "demo.png")  # floor, points, RGB from the bag
    print(f"replayed {bag} in {t_replay:.1f} s: {result.cpf_published} CPF poses -> "
          f"{len(result.frames)} frames; lowest foot joint {np.median(feet):+.3f} m above the "
          f"floor (median)")
    print(f"wrote {out / 'estimate.mcap'} ({sum(counts.values())} messages), "
          f"{out / 'estimate.npz'}, {picture.path} ({picture.frames} {picture.mode} tiles) in "
          f"{time.perf_counter() - t0:.1f} s")
    for topic, n in sorted(counts.items()):
        print(f"  {topic}: {n}")
    if result.image_counts:
        print(f"image node: {result.image_counts}; estimator hands: "
              f"{ {k: v for k, v in result.estimator_counts.items() if k.startswith('hands')} }")
    return 0
