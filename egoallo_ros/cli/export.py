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

"""The export subcommand: an estimate npz to BVH, CSV or a one-sample npz."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np


#: Estimate keys with a leading sample axis (`Estimate.to_npz_dict`).
PER_SAMPLE = ("Ts_world_root", "body_quats", "left_hand_quats", "right_hand_quats", "contacts",
              "betas", "joints_world")


def _export(args: argparse.Namespace) -> int:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.motion.export import (
        check_estimate,
        estimate_bvh,
        estimate_csv,
        read_estimate,
    )

    data = read_estimate(args.estimate)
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
        "export", help="estimate npz -> BVH (SMPL-H skeleton) / CSV / npz",
        description="Write one sample of an estimate (egoallo estimate's npz) as a BVH of the "
                    "SMPL-H skeleton with the estimated shape (metres, Y up; opens in "
                    "Blender; `cpf-from-bvh --rig smpl` reads it back), a CSV of world joint "
                    "positions and rotations per stamp, or an npz holding that sample only.")
    p.add_argument("estimate", help="estimate .npz (egoallo estimate --out)")
    p.add_argument("--format", choices=("bvh", "csv", "npz"), required=True)
    p.add_argument("--out", required=True, help="output file")
    p.add_argument("--sample", type=int, default=0, help="which sample of the estimate")
    p.add_argument("--body-model", default=None, help="SMPL-H-layout npz (default: shipped)")
    p.set_defaults(func=_export)
