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

"""The export subcommand: an estimate npz or a processed bag to BVH, CSV or a one-sample npz."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np


#: Estimate keys with a leading sample axis (`Estimate.to_npz_dict`).
PER_SAMPLE = ("Ts_world_root", "body_quats", "left_hand_quats", "right_hand_quats", "contacts",
              "betas", "joints_world")


def bag_estimate(path: str | Path, body_id: str | None = None) -> dict[str, np.ndarray]:
    """
    The estimator outputs of a bag as a one-sample estimate (the npz keys `export` reads).

    The bag is read as `egoallo render` reads it (`viz.inputs.load_bag`: the `OUTPUT_KEYS`
    topics of `process-bag` or a recording of the node): root pose, the URDF joint angles as
    local rotations, β as latched per stamp, the markers' joint positions, the head pose and
    the four foot contacts (the other contact joints are 0).
    """
    from egoallo_ros.viz.inputs import load_bag

    inp = load_bag(path, body_id)
    if inp.Ts_world_root is None or inp.local_quats is None or inp.betas is None:
        raise ValueError(f"{path}: the estimator outputs lack root_pose, joint_states or betas "
                         "for some frames: cannot pose the skeleton")
    q = inp.local_quats
    out = {"Ts_world_cpf": inp.Ts_world_cpf, "Ts_world_root": inp.Ts_world_root[None],
           "body_quats": q[None, :, :21], "left_hand_quats": q[None, :, 21:36],
           "right_hand_quats": q[None, :, 36:], "betas": inp.betas[None],
           "stream_betas": inp.betas.mean(axis=0)[None], "timestamps_ns": inp.timestamps_ns,
           "joints_world": inp.joints_world[None]}
    if inp.contacts is not None:
        out["contacts"] = inp.contacts[None]
    return out


def _export(args: argparse.Namespace) -> int:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.motion.export import (
        check_estimate,
        estimate_bvh,
        estimate_csv,
        read_estimate,
    )

    if Path(args.estimate).suffix == ".npz":
        data = read_estimate(args.estimate)
    else:
        data = bag_estimate(args.estimate, args.body_id)
    check_estimate(data, args.sample, args.estimate)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.format == "npz":
        one: dict[str, Any] = {k: v[args.sample:args.sample + 1] if k in PER_SAMPLE else v
                               for k, v in data.items()}
        np.savez(out, **one)
    else:
        model = BodyModel.load(args.body_model)
        text = (estimate_bvh if args.format == "bvh" else estimate_csv)(data, model, args.sample)
        out.write_text(text, encoding="ascii")
    T = data["Ts_world_root"].shape[1]
    print(f"{out}: {args.format}, sample {args.sample}, {T} frames")
    return 0


def register(subparsers: Any) -> None:
    """Add `export` to the `egoallo` command."""
    p = subparsers.add_parser(
        "export", help="estimate npz or processed bag -> BVH (SMPL-H skeleton) / CSV / npz",
        description="Write one sample of an estimate (egoallo estimate's npz, or the estimator "
                    "outputs in a bag from egoallo process-bag or a recording of the node: "
                    "one sample) as a BVH of the "
                    "SMPL-H skeleton with the estimated shape (metres, Y up; opens in "
                    "Blender; `cpf-from-bvh --rig smpl` reads it back), a CSV of world joint "
                    "positions and rotations per stamp, or an npz holding that sample only.")
    p.add_argument("estimate", help="estimate .npz (egoallo estimate --out), or a bag folder, "
                   ".mcap or .db3 holding the estimator outputs (egoallo process-bag --out)")
    p.add_argument("--format", choices=("bvh", "csv", "npz"), required=True)
    p.add_argument("--out", required=True, help="output file")
    p.add_argument("--sample", type=int, default=0, help="which sample of the estimate")
    p.add_argument("--body-model", default=None, help="SMPL-H-layout npz (default: shipped)")
    p.add_argument("--body-id", default=None,
                   help="a bag's body (REP-155 id; default: the first the bag has)")
    p.set_defaults(func=_export)
