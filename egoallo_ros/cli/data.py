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

"""Training-data subcommands: prepare-data, cpf-from-bvh, render-data."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np


RIG_HELP = ("rig map(s): built-in names (bandai, cmu, mixamo, smpl) or YAML files; with "
            "several, each clip uses the one its joint names match (default: all built-ins)")


def _cpu_count() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _positive(text: str) -> int:
    """argparse type: an integer >= 1."""
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def _model(path: str | None) -> Any:
    from egoallo_ros.body.model import BodyModel

    return BodyModel.load(path)


def _files(dirs: list[str], suffixes: tuple[str, ...] = (".bvh", ".bvh.gz")) -> list[str]:
    out: list[str] = []
    for d in dirs:
        p = Path(d)
        if p.is_file():
            out.append(str(p))
        elif p.is_dir():
            out.extend(str(f) for f in sorted(p.rglob("*")) if f.name.endswith(suffixes))
        else:
            raise FileNotFoundError(f"{d}: no such file or directory")
    if not out:
        raise ValueError(f"no {' / '.join(suffixes)} files under {' '.join(dirs)}")
    return sorted(out)


def _prepare(args: argparse.Namespace) -> int:
    from egoallo_ros.motion.dataset import prepare
    from egoallo_ros.motion.rig import rigs_from_args

    files = _files(args.bvh) if args.bvh else []
    if args.amass:
        files += _files(args.amass, (".npz",))
    if not files:
        raise ValueError("give --bvh and/or --amass")
    if args.limit:
        # An evenly spread subset (not the first N, which would be one content only).
        idx = np.linspace(0, len(files) - 1, min(args.limit, len(files))).astype(int)
        files = [files[i] for i in sorted(set(idx))]
    st = prepare(files, args.out, _model(args.model), seed=args.seed,
                 n_shapes=args.augment_shapes, val_fraction=args.val_fraction,
                 rigs=rigs_from_args(args.rig), progress=not args.no_progress,
                 attrs={"sources": json.dumps((args.bvh or []) + (args.amass or []))},
                 workers=args.workers)
    print(json.dumps(st, indent=2))
    return 1 if st["failed_clips"] and len(st["failed_clips"]) == len(files) else 0


def cpf_from_bvh(path: str, model: Any, rigs: list[str] | None = None
                 ) -> tuple[dict[str, np.ndarray | np.generic], dict[str, Any]]:
    """
    The head trajectory and ground truth of a BVH file, as the training data defines them.

    Poses are in the retargeted source world (Z-up, metres); `floor_z` is the floor height
    there (subtract it to get the training convention, floor at z = 0). Every frame is kept
    (resampled to 30 fps only if the file is not 30 fps); frame 0 is at t = 0. `rigs`: rig
    names or files to choose from (None: detect among the built-ins). Also returns what was
    used: the rig's name, the file's frame rate and the mean retargeting error (m).
    """
    from egoallo_ros.motion.bvh import read_bvh
    from egoallo_ros.motion.dataset import ClipProcessor
    from egoallo_ros.motion.rig import rigs_from_args
    from egoallo_ros.motion.sequence import PosedSequence, TARGET_FPS, training_arrays

    clip = read_bvh(path)
    r, target, rt = ClipProcessor(model, rigs_from_args(rigs)).retargeted(clip)
    seq = PosedSequence(r.R_world_root, r.p_world_root, r.local_rots, r.fps)
    floor = float(training_arrays(seq, target)["floor_z"])
    arr = training_arrays(seq, target, floor_z=0.0, drop_first=False)
    n = arr["T_world_cpf"].shape[0]
    resampled = abs(clip.fps - TARGET_FPS) > 1e-3
    frame_ns = 1e9 / TARGET_FPS if resampled else clip.frame_time * 1e9
    out: dict[str, np.ndarray | np.generic] = {
        "Ts_world_cpf": arr["T_world_cpf"].astype(np.float32),
        "floor_z": np.float32(floor),
        "timestamps_ns": np.round(np.arange(n) * frame_ns).astype(np.int64),
        "joints_world": arr["joints_world"].astype(np.float32),
        "betas": target.betas.astype(np.float32),
    }
    info: dict[str, Any] = {"rig": rt.rig.name, "fps": clip.fps,
                            "retarget_error_m": rt.normalized_error(clip, r)[0]}
    return out, info


def _cpf(args: argparse.Namespace) -> int:
    out, info = cpf_from_bvh(args.file, _model(args.model), args.rig)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, allow_pickle=False, **out)  # numbers only: never a pickle in the file
    T = out["Ts_world_cpf"].shape[0]
    print(f"{args.out}: {T} frames, floor_z {float(out['floor_z']):.3f} m, rig {info['rig']} "
          f"({info['fps']:.0f} fps), mean retargeting error {100 * info['retarget_error_m']:.1f}"
          " cm")
    return 0


def _render(args: argparse.Namespace) -> int:
    from egoallo_ros.motion.render import render_clip

    model = _model(args.model)
    files = _files(args.bvh)
    outs = []
    for i, f in enumerate(files[: args.max_files]):
        out = Path(args.out)
        if len(files) > 1:
            out = out.with_name(f"{out.stem}_{i:02d}{out.suffix or '.png'}")
        outs.append(str(render_clip(f, out, model, num_frames=args.frames)))
    print("\n".join(outs))
    return 0


def register(subparsers: Any) -> None:
    """Add prepare-data, cpf-from-bvh and render-data to the `egoallo` command."""
    p = subparsers.add_parser(
        "prepare-data", help="BVH mocap -> training-set file (HDF5)",
        description="Retarget BVH clips onto the body model and write the training set "
                    "(mirrored copies, optional shape augmentation, train/val split by clip).")
    p.add_argument("--bvh", nargs="+", metavar="DIR",
                   help="directories (searched recursively) or files, .bvh / .bvh.gz")
    p.add_argument("--amass", nargs="+", metavar="DIR",
                   help="AMASS npz files or directories (official SMPL-H layout)")
    p.add_argument("--out", required=True, help="output .h5 (stats go to OUT.stats.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--augment-shapes", type=int, default=0, metavar="N",
                   help="extra sampled body shapes per clip (heights 1.50-1.95 m)")
    p.add_argument("--limit", type=int, default=0, metavar="N",
                   help="use N clips spread evenly over the sorted list (0: all)")
    p.add_argument("--val-fraction", type=float, default=0.05)
    p.add_argument("--model", default=None, help="body model npz (default: shipped)")
    p.add_argument("--rig", nargs="+", metavar="NAME|FILE", help=RIG_HELP)
    p.add_argument("--workers", type=_positive, default=_cpu_count(), metavar="N",
                   help="processes working on clips in parallel (default: the CPUs this "
                        "process may use); the output is the same for any N")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_prepare)

    c = subparsers.add_parser(
        "cpf-from-bvh", help="head (CPF) trajectory and body ground truth of a BVH file")
    c.add_argument("file")
    c.add_argument("--out", required=True, help="output .npz")
    c.add_argument("--model", default=None)
    c.add_argument("--rig", nargs="+", metavar="NAME|FILE", help=RIG_HELP)
    c.set_defaults(func=_cpf)

    r = subparsers.add_parser(
        "render-data", help="PNG of retargeted frames next to the source skeleton")
    r.add_argument("bvh", nargs="+", help="BVH files or directories")
    r.add_argument("--out", required=True, help="output PNG")
    r.add_argument("--frames", type=int, default=4)
    r.add_argument("--max-files", type=int, default=4)
    r.add_argument("--model", default=None)
    r.set_defaults(func=_render)
