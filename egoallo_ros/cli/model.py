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

"""`egoallo train`, `egoallo estimate` and `egoallo evaluate`: the motion prior's offline jobs."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from egoallo_ros.guidance.params import SKATING
from egoallo_ros.model.config import NAMED_CONFIGS


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the motion-prior subcommands."""
    p = subparsers.add_parser("train", help="train the motion prior on a prepared training set")
    p.add_argument("--data", required=True, help="training set from `egoallo prepare-data`")
    p.add_argument("--out", required=True, help="experiment dir (resumed if it has checkpoints)")
    p.add_argument("--config", default="small", choices=sorted(NAMED_CONFIGS))
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup-steps", type=int, default=1000)
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                   help="after warm-up: constant (the reference) or cosine decay to --steps")
    p.add_argument("--min-lr-ratio", type=float, default=0.05,
                   help="cosine: the final LR as a fraction of --lr")
    p.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="keep an EMA of the weights in OUT/ema/ (e.g. 0.999; 0: off)")
    p.add_argument("--init", default=None,
                   help="start a new run from this checkpoint (weights, step, its EMA); the "
                        "schedule warms up again from its step")
    p.add_argument("--keep", type=int, default=3, help="checkpoints kept (0: all)")
    p.add_argument("--steps", type=int, default=1_000_000, help="stop at this optimizer step")
    p.add_argument("--minutes", type=float, default=math.inf, help="stop after this long")
    p.add_argument("--checkpoint-every", type=int, default=500)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--no-resume", action="store_true")
    p.add_argument("--no-shape", action="store_true",
                   help="NoShape ablation: train with the mean shape (β = 0) as the β target")
    p.add_argument("--joint-loss", type=float, default=0.0, metavar="WEIGHT",
                   help="add a joint-position term (body joints in the CPF frame, m²) with "
                        "this weight; 0: the reference's loss")
    p.add_argument("--time-warp", type=float, default=0.0, metavar="W",
                   help="replay training windows at speeds in [1-W, 1+W] (tempo augmentation, "
                        "e.g. 0.2); 0: as recorded")
    p.add_argument("--noise-weighting", default="reference",
                   help="loss weights across noise levels: reference (ε-emulating) or uniform "
                        "(every level at the reference's floor, 0.01)")
    p.add_argument("--end-frames", type=int, default=0, metavar="K",
                   help="weigh each window's K newest frames --end-weight times the others "
                        "(what the low-latency stream publishes); 0: every frame alike")
    p.add_argument("--end-weight", type=float, default=1.0, metavar="E")
    p.add_argument("--dropout", type=float, default=None, metavar="P",
                   help="dropout while training (e.g. 0.1 to fine-tune weights trained "
                        "without); the checkpoint's config keeps its own; default: the config's")
    p.set_defaults(func=_train)

    p = subparsers.add_parser("export-checkpoint",
                              help="copy a checkpoint as fp16 (how the shipped one is made)")
    p.add_argument("source", help="checkpoint dir or experiment dir (its latest step)")
    p.add_argument("--out", required=True, help="experiment dir to write (official layout)")
    p.set_defaults(func=_export_checkpoint)

    p = subparsers.add_parser("estimate", help="estimate bodies for a head trajectory")
    p.add_argument("input", help="MPS closed_loop_trajectory.csv, a trajectory .npz, or a bag")
    p.add_argument("--out", required=True, help="output .npz (official keys + joints_world)")
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: shipped)")
    p.add_argument("--body-model", default=None, help="SMPL-H-layout npz (default: shipped)")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--guidance", choices=("off", "post", "inner"), default="off")
    p.add_argument("--samples", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--floor-z", type=float, default=None, help="override the floor height")
    p.add_argument("--vrs", default=None, help="VRS file for T_device_cpf (MPS input)")
    p.add_argument("--hands", default=None,
                   help="hand observations from `egoallo detect-hands` (hands.npz)")
    p.add_argument("--mps-hands", default=None, metavar="CSV|BAG",
                   help="Aria MPS wrist_and_palm_poses(_v2).csv (needs --vrs) or a bag from "
                        "aria-to-bag: confident wrists guide the body (--guidance post|inner)")
    p.add_argument("--guidance-mode", default=None,
                   help="no_hands, aria_wrist_only, aria_hamer, hamer_wrist, hamer_reproj2, … "
                        "(default: aria_wrist_only with --mps-hands, aria_hamer with both, "
                        "hamer_wrist with --hands, else no_hands)")
    p.set_defaults(func=_estimate)

    p = subparsers.add_parser("evaluate-set",
                              help="score a checkpoint on held-out clips of a training set")
    p.add_argument("--data", required=True, help="training set from `egoallo prepare-data`")
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: shipped)")
    p.add_argument("--body-model", default=None)
    p.add_argument("--lengths", type=int, nargs="+", default=[32, 128])
    p.add_argument("--windows", type=int, default=64)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--guidance", choices=("off", "post"), default="post")
    p.add_argument("--samples", type=int, default=1,
                   help="samples per window (>1 also scores the mean of the samples)")
    p.add_argument("--only", default="", metavar="TEXT",
                   help="only clips whose name contains TEXT (e.g. walk)")
    p.add_argument("--skating", choices=tuple(SKATING), default="horizontal",
                   help="the post guidance's skating term: this project's default or the "
                        "reference's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the JSON here too")
    p.set_defaults(func=_evaluate_set)

    p = subparsers.add_parser("compare",
                              help="paired difference of two models' evaluate-set results")
    p.add_argument("--a", nargs="+", required=True, metavar="JSON",
                   help="model A's `evaluate-set --out` files (one per sampler seed)")
    p.add_argument("--b", nargs="+", required=True, metavar="JSON",
                   help="model B's, on the same slices")
    p.add_argument("--length", type=int, default=128)
    p.add_argument("--out", default=None, help="write the JSON here too")
    p.set_defaults(func=_compare)

    p = subparsers.add_parser("mean-pose",
                              help="the constant-body baseline's pose from a training set")
    p.add_argument("--data", required=True, help="training set from `egoallo prepare-data`")
    p.add_argument("--split", default="train")
    p.add_argument("--body-model", default=None)
    p.add_argument("--out", required=True, help="JSON file (the shipped one: "
                   "egoallo_ros/assets/constant_body.json)")
    p.set_defaults(func=_mean_pose)

    p = subparsers.add_parser("learning-curve",
                              help="val and train MPJPE of every checkpoint of training runs")
    p.add_argument("runs", nargs="+", help="experiment dirs (their checkpoints_*/; results are "
                   "cached in each as eval_<split>_<step>.json)")
    p.add_argument("--data", required=True, help="training set from `egoallo prepare-data`")
    p.add_argument("--body-model", default=None)
    p.add_argument("--length", type=int, default=128)
    p.add_argument("--windows", type=int, default=16)
    p.add_argument("--splits", nargs="+", default=["val", "train"])
    p.add_argument("--every", type=int, default=1,
                   help="skip checkpoints closer than this many steps to the last one scored")
    p.add_argument("--previous", default=None,
                   help="JSON of an earlier curve whose points are kept (runs whose checkpoints "
                   "are gone); its baselines must match these windows'")
    p.add_argument("--out", required=True, help="PNG of the curve (JSON of the points beside)")
    p.set_defaults(func=_learning_curve)

    p = subparsers.add_parser("evaluate", help="score a prediction against ground truth")
    p.add_argument("--pred", required=True, help="npz from `egoallo estimate`")
    p.add_argument("--gt", required=True, help="npz from `egoallo cpf-from-bvh`")
    p.add_argument("--out", default=None, help="write the JSON here too")
    p.add_argument("--plot", default=None, help="PNG of the per-joint error over time")
    p.add_argument("--mean-pose", default=None,
                   help="constant-body baseline pose (`egoallo mean-pose`; default: shipped)")
    p.set_defaults(func=_evaluate)


def _train(args: argparse.Namespace) -> int:
    from egoallo_ros.model.checkpoint import resolve_checkpoint_dir
    from egoallo_ros.train import train, TrainConfig

    origin = 0
    if args.init:
        origin = int(resolve_checkpoint_dir(args.init).name.split("_")[-1])
    config = TrainConfig(
        batch_size=args.batch_size, learning_rate=args.lr, warmup_steps=args.warmup_steps,
        lr_schedule=args.lr_schedule, min_lr_ratio=args.min_lr_ratio, schedule_origin=origin,
        ema_decay=args.ema, max_steps=args.steps, max_minutes=args.minutes,
        checkpoint_every=args.checkpoint_every, keep_checkpoints=args.keep,
        val_every=args.val_every, seed=args.seed, no_shape=args.no_shape,
        joint_loss=args.joint_loss, time_warp=args.time_warp,
        noise_weighting=args.noise_weighting, end_frames=args.end_frames,
        end_weight=args.end_weight, dropout=args.dropout,
    )
    out = train(args.data, args.out, args.config, config, args.device,
                resume=not args.no_resume, init=args.init)
    print(f"checkpoints in {out}")
    return 0


def _export_checkpoint(args: argparse.Namespace) -> int:
    import torch

    from egoallo_ros.model.checkpoint import load_denoiser, resolve_checkpoint_dir, save_checkpoint

    source = resolve_checkpoint_dir(args.source)
    step = int(source.name.split("_")[-1])
    out = save_checkpoint(args.out, step, load_denoiser(source), dtype=torch.float16)
    print(f"{source} → {out} (fp16)")
    return 0


def _mps_wrists(args: argparse.Namespace, trajectory: Any) -> Any:
    """
    MPS wrist/palm rows (`--mps-hands`) at the trajectory's output frames, world frame.

    A CSV needs `--vrs` for T_device_cpf (its rows are in the device frame); a bag written by
    aria-to-bag carries both (its MPS wrist topic and /tf_static).
    """
    from egoallo_ros.hands.observations import aria_wrists_along
    from egoallo_ros.io import bags
    from egoallo_ros.io.aria import (
        load_device_calibration,
        read_wrist_and_palm_poses,
        T_device_cpf_from_calibration,
    )

    path = Path(args.mps_hands)
    if path.is_dir() or path.suffix in (".mcap", ".db3"):
        samples = bags.read_wrist_palm(path)
        if samples is None:
            raise ValueError(f"{path}: no {bags.MPS_WRIST_PALM} topic (aria-to-bag writes it "
                             "when the MPS folder has hand_tracking/)")
        T_device_cpf = bags.read_T_device_cpf(path)
        if T_device_cpf is None:
            raise ValueError(f"{path}: no {bags.DEVICE_FRAME} -> {bags.CPF_FRAME} in /tf_static")
    else:
        if args.vrs is None:
            raise ValueError("--mps-hands CSV needs --vrs (the glasses' calibration: the MPS "
                             "wrists are in the device frame, the trajectory in the CPF's)")
        samples = read_wrist_and_palm_poses(path)
        T_device_cpf = T_device_cpf_from_calibration(load_device_calibration(args.vrs))
    aria = aria_wrists_along(samples, trajectory.timestamps_ns, trajectory.T_world_cpf,
                             T_device_cpf)
    n = int(aria.valid.sum())
    print(f"{path}: {n} confident wrist observations at the output frames"
          + (" (v1 rows have no palm normals; use wrist_and_palm_poses_v2.csv)"
             if n == 0 and np.isnan(samples.palm_normal).all() else ""))
    return aria


def _estimate(args: argparse.Namespace) -> int:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.diffusion.sampler import SamplerConfig
    from egoallo_ros.io.inputs import load_trajectory
    from egoallo_ros.pipeline.estimate import estimate, load_default_denoiser

    if (args.mps_hands or args.hands) and args.guidance == "off":
        raise ValueError("hand observations (--mps-hands, --hands) act through the guidance: "
                         "add --guidance post (or inner)")
    trajectory = load_trajectory(args.input, vrs=args.vrs)
    if args.floor_z is not None:
        trajectory.floor_z = float(args.floor_z)
    denoiser = load_default_denoiser(args.checkpoint)
    body_model = BodyModel.load(args.body_model)
    guidance = None
    if args.guidance != "off":
        from egoallo_ros.guidance.optimizer import make_guidance
        from egoallo_ros.guidance.params import hand_mode

        hands = None
        if args.hands:
            from egoallo_ros.hands.observations import correspond, read_hands_npz, to_guidance

            detections, T_camera_cpf = read_hands_npz(args.hands)
            if T_camera_cpf is None:
                raise ValueError(f"{args.hands} has no T_camera_cpf (re-run detect-hands on a "
                                 "VRS or a bag with /tf_static)")
            with np.load(args.hands) as z:
                image_stamps = z["stamps_ns"]
            frames = correspond(trajectory.timestamps_ns[1:], detections,
                                frame_stamps_ns=image_stamps)
            hands = to_guidance(frames, T_camera_cpf)
        aria = _mps_wrists(args, trajectory) if args.mps_hands else None
        mode = args.guidance_mode or hand_mode(hands is not None, aria is not None)
        guidance = make_guidance(body_model, trajectory, mode=mode, hands=hands, aria=aria)
    result = estimate(trajectory, denoiser, body_model, args.samples,
                      SamplerConfig(steps=args.steps), args.seed, guidance=guidance,
                      guidance_inner=args.guidance == "inner",
                      guidance_post=args.guidance in ("inner", "post"))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, allow_pickle=False,  # numbers only: never a pickle in the file
             **result.to_npz_dict(), floor_z=np.float64(trajectory.floor_z))
    print(f"{result.Ts_world_root.shape[1]} frames × {args.samples} sample(s) → {out}")
    return 0


def _evaluate_set(args: argparse.Namespace) -> int:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.pipeline.baseline import mean_pose_in_cpf_yaw
    from egoallo_ros.pipeline.estimate import load_default_denoiser
    from egoallo_ros.pipeline.evaluate import EvalConfig, report, score_windows

    if args.samples < 1:
        raise ValueError(f"--samples must be at least 1, got {args.samples}")
    denoiser = load_default_denoiser(args.checkpoint)
    body_model = BodyModel.load(args.body_model)
    # The baseline's pose always comes from the train split of the same data.
    mean_pose = mean_pose_in_cpf_yaw(args.data, body_model, split="train")
    results = {}
    for length in args.lengths:
        cfg = EvalConfig(length=length, max_windows=args.windows, steps=args.steps,
                         seed=args.seed, samples=args.samples, only=args.only,
                         skating=args.skating)
        per_window = score_windows(denoiser, body_model, args.data, args.split, cfg,
                                   guidance_post=args.guidance == "post", mean_pose=mean_pose)
        summary: dict[str, object] = dict(report(per_window, cfg))
        summary["per_window_mpjpe_mm"] = [m["mpjpe_mm"] for m in per_window]
        # The baseline's error identifies each window: `egoallo compare` checks it matches.
        summary["per_window_baseline_mpjpe_mm"] = [m["baseline/mpjpe_mm"] for m in per_window]
        results[str(length)] = summary
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from egoallo_ros.pipeline.evaluate import paired_difference

    def load(paths: list[str]) -> tuple[list[np.ndarray], list[np.ndarray], list[float]]:
        errors, baselines, means = [], [], []
        for path in paths:
            try:
                result = json.loads(Path(path).read_text())[str(args.length)]
                errors.append(np.asarray(result["per_window_mpjpe_mm"], dtype=float))
                baselines.append(np.asarray(result["per_window_baseline_mpjpe_mm"], dtype=float))
                means.append(float(result["mpjpe_mm"]))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{path}: not an `evaluate-set --out` file with length "
                                 f"{args.length} ({type(exc).__name__}: {exc})") from None
        return errors, baselines, means

    a, base_a, means_a = load(args.a)
    b, base_b, means_b = load(args.b)
    baselines = base_a + base_b
    if len({len(x) for x in a + b + baselines}) != 1 or not np.allclose(
            np.stack(baselines), baselines[0], rtol=1e-5, atol=1e-3):
        raise ValueError("the files were not scored on the same windows (the baseline's "
                         "per-window errors differ)")
    diff = paired_difference(np.stack(a), np.stack(b))
    summary = {"a_mpjpe_mm": means_a, "b_mpjpe_mm": means_b,
               "a_minus_b_mm": diff.mean_mm, "a_minus_b_sem_mm": diff.sem_mm,
               "standard_errors": diff.standard_errors, "a_better_windows": diff.better,
               "windows": diff.windows, "a_beats_b_by_2_se": diff.standard_errors > 2.0}
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _mean_pose(args: argparse.Namespace) -> int:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.pipeline.baseline import mean_pose_in_cpf_yaw, save_mean_pose

    pose = mean_pose_in_cpf_yaw(args.data, BodyModel.load(args.body_model), split=args.split)
    save_mean_pose(args.out, pose, f"{Path(args.data).name}, {args.split} split")
    print(f"mean pose ({args.split} split of {args.data}) → {args.out}; "
          f"pelvis {np.round(pose[0], 3).tolist()} m below the CPF (CPF-yaw frame)")
    return 0


def _learning_curve(args: argparse.Namespace) -> int:
    import csv

    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.model.checkpoint import load_denoiser
    from egoallo_ros.pipeline.baseline import mean_pose_in_cpf_yaw
    from egoallo_ros.pipeline.evaluate import EvalConfig, evaluate_on_set
    from egoallo_ros.viz.plots import plot_learning_curve

    body_model = BodyModel.load(args.body_model)
    mean_pose = mean_pose_in_cpf_yaw(args.data, body_model, split="train")
    cfg = EvalConfig(length=args.length, max_windows=args.windows)
    curve: dict[str, list[tuple[int, float]]] = {}
    baselines: dict[str, float] = {}
    losses: dict[str, list[tuple[int, float]]] = {}
    previous: dict[str, float] = {}
    if args.previous:
        earlier = json.loads(Path(args.previous).read_text())
        curve.update({k: [(int(s), float(v)) for s, v in pts]
                      for k, pts in earlier["curve"].items()})
        previous = {k: float(v) for k, v in earlier["baselines"].items()}
    for run in map(Path, args.runs):
        scored = -args.every
        ckpts = sorted(run.glob("checkpoints_*"), key=lambda p: int(p.name.split("_")[-1]))
        for ckpt in ckpts:
            step = int(ckpt.name.split("_")[-1])
            if step - scored < args.every and ckpt != ckpts[-1]:
                continue
            scored = step
            for split in args.splits:
                cache = run / f"eval_{split}_L{args.length}_w{args.windows}_{step}.json"
                if cache.is_file():
                    result = json.loads(cache.read_text())
                else:
                    result = evaluate_on_set(load_denoiser(ckpt), body_model, args.data, split,
                                             cfg, mean_pose=mean_pose)
                    cache.write_text(json.dumps(result, indent=2) + "\n")
                curve.setdefault(f"{run.name}, {split}", []).append((step, result["mpjpe_mm"]))
                baselines[split] = result["baseline/mpjpe_mm"]
                if split in previous and abs(previous[split] - baselines[split]) > 0.05:
                    raise SystemExit(f"--previous: its {split} baseline {previous[split]:.2f} mm "
                                     f"is not these windows' {baselines[split]:.2f} mm")
                print(f"{run} step {step} {split}: MPJPE {result['mpjpe_mm']:.1f} mm "
                      f"(baseline {result['baseline/mpjpe_mm']:.1f})", flush=True)
        log = run / "trainlog.csv"
        if log.is_file():
            with open(log, newline="") as f:
                losses[run.name] = [(int(r["step"]), float(r["loss"]))
                                    for r in csv.DictReader(f)]
    out = plot_learning_curve(curve, losses, baselines, args.out,
                              title=f"{args.windows} windows per split, L = {args.length}")
    Path(out).with_suffix(".json").write_text(json.dumps(
        {"curve": curve, "baselines": baselines}, indent=2) + "\n")
    print(f"learning curve → {out}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from egoallo_ros.pipeline.baseline import constant_body, load_mean_pose
    from egoallo_ros.pipeline.evaluate import summarize
    from egoallo_ros.pipeline.metrics import body_metrics, foot_skate

    pred = np.load(args.pred)
    gt = np.load(args.gt)
    pred_stamps = pred["timestamps_ns"]
    gt_index = {int(s): i for i, s in enumerate(gt["timestamps_ns"])}
    missing = [int(s) for s in pred_stamps if int(s) not in gt_index]
    if missing:
        raise ValueError(f"{len(missing)} predicted frames have no ground truth "
                         f"(first stamp {missing[0]})")
    idx = np.array([gt_index[int(s)] for s in pred_stamps])
    gt_joints = gt["joints_world"][idx]
    floor_z = float(gt["floor_z"]) if "floor_z" in gt else 0.0
    mean_pose = load_mean_pose(args.mean_pose) if args.mean_pose else load_mean_pose()
    joints = pred["joints_world"]  # (S, T, 52, 3)
    row = body_metrics(joints[0], gt_joints, floor_z)
    if joints.shape[0] > 1:
        mean = body_metrics(joints.mean(0), gt_joints, floor_z)
        row.update({"mean_of_samples/" + k: v for k, v in mean.items()})
    base = body_metrics(constant_body(mean_pose, gt["Ts_world_cpf"][idx]), gt_joints, floor_z)
    row.update({"baseline/" + k: v for k, v in base.items()})
    row["gt_foot_skate"] = foot_skate(gt_joints)
    summary = {k: v for k, v in summarize([row]).items() if not k.endswith("_sem")}
    summary["num_frames"] = int(len(idx))
    summary["num_samples"] = int(joints.shape[0])
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.plot:
        from egoallo_ros.viz.plots import plot_joint_errors

        plot_joint_errors(pred["joints_world"][0], gt_joints, args.plot)
    return 0
