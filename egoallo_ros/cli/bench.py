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

"""`egoallo bench`: every performance figure of the estimator, measured side by side."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench`."""
    p = subparsers.add_parser(
        "bench", help="benchmark forward/sampler/guidance/streaming/offline (side by side)",
        description="Measure the denoiser forward per backend, the sampler per window, "
                    "guidance per LM iteration, streaming latency and real-time factor on the "
                    "demo bag, offline throughput and peak memory, in one run.")
    add_arguments(p)
    p.add_argument("--soak", type=float, default=None, metavar="SECONDS",
                   help="instead: the real Aria walk at 1 kHz through the real nodes over DDS "
                        "for SECONDS (output rate, latency, RSS over time, drops by cause)")
    p.add_argument("--dds-latency", type=float, default=None, metavar="SECONDS",
                   help="instead: that soak for SECONDS per streaming preset (stream_mode "
                        "windowed, then low_latency) in one run: latency p50/p95/max (pose "
                        "sent -> its joint state received), bursts, jitter, RTF, output rate, "
                        "foot skate, side by side")
    p.add_argument("--stream-modes", nargs="+", default=None, metavar="MODE",
                   choices=("windowed", "low_latency"),  # soak.DDS_LATENCY_MODES (no import)
                   help="with --dds-latency: these stream_modes only (default: both)")
    p.add_argument("--pose-layout", default="process",
                   choices=("process", "thread", "both"),  # soak.POSE_LAYOUTS, and both
                   help="with --soak/--dds-latency: the pose node in its own process (as "
                        "egoallo_bringup runs it), or on a thread of the estimator's process "
                        "(the earlier layout); 'both' (--dds-latency only): side by side")
    p.set_defaults(func=_bench)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options `egoallo bench` and bench/bench_all.py share."""
    p.add_argument("--json", default=None, metavar="FILE", help="write the report as JSON")
    p.add_argument("--quick", action="store_true",
                   help="few repetitions, a 5.5 s clip, no ONNX export, no compile (< 1 min)")
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="denoiser checkpoint (default: the shipped motion prior with "
                        "--model-config small, else random weights of --model-config; "
                        "timings do not depend on the weights)")
    p.add_argument("--model-config", default="small", choices=("tiny", "small", "official"),
                   help="config for random weights when there is no checkpoint")
    p.add_argument("--plot", default=None, metavar="PNG", help="write a plot")
    p.add_argument("--threads", type=int, default=None, help="torch/ONNX Runtime threads")
    p.add_argument("--no-onnx", action="store_true", help="skip ONNX Runtime")
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    p.add_argument("--no-guidance", action="store_true", help="skip the guidance timing")
    p.add_argument("--accuracy", nargs="+", default=None, metavar="NPZ",
                   help="cpf-from-bvh npz clips: MPJPE of the streaming settings vs the full "
                        "30-step offline sampler (needs a trained checkpoint to mean anything)")
    p.add_argument("--latency", action="store_true",
                   help="also measure the consumer-side latency (p50/p95/max, bursts, jitter, "
                        "RTF, foot skate) of the old streaming defaults and the low-latency "
                        "mode side by side (egoallo_ros/bench/latency.py; --checkpoint or the "
                        "shipped prior, eager, --threads or 1 thread)")
    p.add_argument("--latency-only", action="store_true",
                   help="run only the --latency comparison")
    p.add_argument("--latency-json", default=None, metavar="FILE",
                   help="write the --latency report as JSON")
    p.add_argument("--val-data", default=None, metavar="H5",
                   help="with --latency: MPJPE and foot skate of both modes and of the offline "
                        "30-step sampler (with and without post guidance) on held-out slices "
                        "of this training set (read only)")
    p.add_argument("--val-windows", type=int, default=4, metavar="N",
                   help="held-out slices for --val-data")
    p.add_argument("--val-length", type=int, default=256, metavar="FRAMES",
                   help="frames per held-out slice for --val-data")


def run_from_args(args: argparse.Namespace) -> int:
    """Build the settings from parsed options and run."""
    from egoallo_ros.bench import main_from_args

    if args.latency_only:
        return _latency(args)
    overrides = {"model_config": args.model_config, "threads": args.threads,
                 "onnx": not args.no_onnx, "guidance": not args.no_guidance}
    if args.no_compile:
        overrides["torch_compile"] = False
    if args.accuracy:
        overrides["accuracy_clips"] = tuple(Path(p) for p in args.accuracy)
    rc = main_from_args(args.json, args.quick, args.checkpoint, args.plot, **overrides)
    return _latency(args) if args.latency and rc == 0 else rc


def _latency(args: argparse.Namespace) -> int:
    """The old defaults beside the low-latency mode (`bench.latency`), as the node runs them."""
    import sys

    import torch

    from egoallo_ros.bench.latency import format_latency_table, run_latency_bench
    from egoallo_ros.bench.report import write_json
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.io.demo_data import DEMO_CPF
    from egoallo_ros.io.trajectory import CpfTrajectory
    from egoallo_ros.pipeline.estimate import load_default_denoiser

    torch.set_num_threads(args.threads or 1)
    denoiser = load_default_denoiser(args.checkpoint).eval()
    report = run_latency_bench(denoiser, BodyModel.load(), CpfTrajectory.load(DEMO_CPF),
                               val_data=args.val_data, val_windows=args.val_windows,
                               val_length=args.val_length,
                               log=lambda s: print(s, file=sys.stderr, flush=True))
    print(format_latency_table(report))
    if args.latency_json:
        print(f"wrote {write_json(report, args.latency_json)}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    if args.soak is not None or args.dds_latency is not None:
        return _soak(args)
    return run_from_args(args)


def _soak(args: argparse.Namespace) -> int:
    """`--soak` / `--dds-latency SECONDS`: print the report (and write it with --json)."""
    import json

    import os

    from egoallo_ros.io.demo_data import demo_bag
    from egoallo_ros.nodes import dds_env
    from egoallo_ros.soak import (
        DDS_LATENCY_MODES,
        format_dds_latency,
        POSE_LAYOUTS,
        run_dds_latency,
        run_soak,
    )

    soak = args.soak is not None
    seconds = args.soak if soak else args.dds_latency
    if not seconds > 0:
        raise ValueError(f"{'--soak' if soak else '--dds-latency'} needs a positive number of "
                         f"seconds, got {seconds}")
    if soak and args.pose_layout == "both":
        raise ValueError("--pose-layout both is for --dds-latency (--soak runs one layout)")
    dds_env.apply(os.environ, os.getpid(), force=False)  # the caller's own settings win
    # The real 1 kHz walk of the same recording when the shared Aria sample is there.
    csv = (Path(__file__).resolve().parents[3] / "shared" / "data" / "aria" / "mps_sample"
           / "trajectory" / "closed_loop_trajectory.csv")
    source = str(csv) if csv.is_file() else None
    log = lambda s: print(s, flush=True)  # noqa: E731
    if soak:
        report = run_soak(seconds, str(demo_bag()), source, log=log,
                          pose_layout=args.pose_layout)
    else:
        layouts = POSE_LAYOUTS if args.pose_layout == "both" else (args.pose_layout,)
        report = run_dds_latency(seconds, str(demo_bag()), source, log=log, layouts=layouts,
                                 modes=tuple(args.stream_modes or DDS_LATENCY_MODES))
    text = json.dumps(report, indent=1)
    print(text if soak else format_dds_latency(report))
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0
