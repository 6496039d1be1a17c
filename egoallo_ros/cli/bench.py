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


def run_from_args(args: argparse.Namespace) -> int:
    """Build the settings from parsed options and run."""
    from egoallo_ros.bench import main_from_args

    overrides = {"model_config": args.model_config, "threads": args.threads,
                 "onnx": not args.no_onnx, "guidance": not args.no_guidance}
    if args.no_compile:
        overrides["torch_compile"] = False
    if args.accuracy:
        overrides["accuracy_clips"] = tuple(Path(p) for p in args.accuracy)
    return main_from_args(args.json, args.quick, args.checkpoint, args.plot, **overrides)


def _bench(args: argparse.Namespace) -> int:
    if args.soak is not None:
        return _soak(args)
    return run_from_args(args)


def _soak(args: argparse.Namespace) -> int:
    """`--soak SECONDS`: print the soak report as JSON (and write it with --json)."""
    import json

    from egoallo_ros.cli.demo import DEMO_BAG, ensure_loopback_env
    from egoallo_ros.soak import run_soak

    if not args.soak > 0:
        raise ValueError(f"--soak needs a positive number of seconds, got {args.soak}")
    ensure_loopback_env()
    # The real 1 kHz walk of the same recording when the shared Aria sample is there.
    csv = (Path(__file__).resolve().parents[3] / "shared" / "data" / "aria" / "mps_sample"
           / "trajectory" / "closed_loop_trajectory.csv")
    report = run_soak(args.soak, str(DEMO_BAG), str(csv) if csv.is_file() else None,
                      log=lambda s: print(s, flush=True))
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0
