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

"""Body-model subcommands: `body-info`, `body-render` and `build-body-model`."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the body-model subcommands to the `egoallo` parser."""
    p = subparsers.add_parser("body-info", help="print joints, rest height and CPF offset")
    p.add_argument("--model", type=Path, default=None, help="SMPL-H-layout npz (default: open)")
    p.add_argument("--betas", type=float, nargs="*", default=[], help="shape (default: zeros)")
    p.set_defaults(func=_body_info)

    p = subparsers.add_parser("body-render", help="render the rest pose and a few shapes (PNG)")
    p.add_argument("--model", type=Path, default=None, help="SMPL-H-layout npz (default: open)")
    p.add_argument("--betas", type=float, nargs="*", default=None,
                   help="one extra shape to draw next to the defaults")
    p.add_argument("--out", type=Path, required=True, help="output PNG")
    p.set_defaults(func=_body_render)

    p = subparsers.add_parser(
        "build-body-model",
        help="rebuild the open body model from anny (needs the .venv-anny build venv)")
    p.add_argument("--out", type=Path, required=True, help="output npz")
    p.add_argument("--samples", type=int, default=400, help="anny bodies to sample")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_build_body_model)


def _betas(values: list[float] | None, num_betas: int):
    import torch

    values = list(values or [])
    if len(values) > num_betas:
        raise ValueError(f"got {len(values)} betas, the model has {num_betas}")
    return torch.tensor(values + [0.0] * (num_betas - len(values)), dtype=torch.float32)


def _body_info(args: argparse.Namespace) -> int:
    from egoallo_ros.body.joints import JOINT_NAMES
    from egoallo_ros.body.model import BodyModel, DEFAULT_MODEL_PATH

    model = BodyModel.load(args.model)
    shaped = model.with_shape(_betas(args.betas, model.num_betas))
    verts = shaped.verts_zero
    height = float(verts[:, 1].max() - verts[:, 1].min())
    print(f"model:    {args.model or DEFAULT_MODEL_PATH}")
    print(f"vertices: {model.num_verts}   faces: {model.faces.shape[0]}   "
          f"betas: {model.num_betas}")
    print(f"rest height (y extent): {height:.3f} m")
    offset = shaped.T_head_cpf()[4:].tolist()
    print("CPF offset from head joint (x left, y up, z fwd): "
          + ", ".join(f"{v:+.4f}" for v in offset) + " m")
    print(f"CPF vertex ids (right_a, right_b, left_a, left_b): {model.cpf_vertex_ids}")
    print("joints (rest position relative to the pelvis, m; parent):")
    joints = [[0.0, 0.0, 0.0]] + shaped.joints_zero.tolist()
    parents = ("-",) + tuple(JOINT_NAMES[p + 1] for p in model.parent_indices)
    for i, (name, pos) in enumerate(zip(JOINT_NAMES, joints)):
        print(f"  {i:2d} {name:16s} {pos[0]:+.3f} {pos[1]:+.3f} {pos[2]:+.3f}  {parents[i]}")
    return 0


def _body_render(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.collections import PolyCollection
    import numpy as np
    import torch

    from egoallo_ros.body.model import BodyModel

    model = BodyModel.load(args.model)
    n = model.num_betas
    shapes = [("β = 0 (rest)", _betas([], n))]
    for k, label in ((0, "height"), (1, "β₁")):
        if k < n:
            for s in (-2.0, 2.0):
                b = _betas([], n)
                b[k] = s
                shapes.append((f"β{k} = {s:+.0f} ({label})", b))
    if args.betas is not None:
        shapes.append(("β = " + " ".join(f"{v:g}" for v in args.betas), _betas(args.betas, n)))
    faces = model.faces.numpy()
    fig, axes = plt.subplots(2, len(shapes), figsize=(2.6 * len(shapes), 7.5))
    axes = np.atleast_2d(axes).reshape(2, len(shapes))
    light = np.array([0.3, 0.5, 1.0]) / np.linalg.norm([0.3, 0.5, 1.0])
    with torch.no_grad():
        shaped = model.with_shape(torch.stack([b for _, b in shapes]))
        verts = shaped.verts_zero.numpy()
        joints = shaped.joints_zero.numpy()
    for col, (title, _) in enumerate(shapes):
        v = verts[col]
        height = v[:, 1].max() - v[:, 1].min()
        for row, (ax_h, depth) in enumerate(((0, 2), (2, 0))):  # front view, then side view
            ax = axes[row, col]
            tri = v[faces]
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
            # Front view from +Z; side view from the body's right (-X), forward to the right.
            view = np.zeros(3)
            view[depth] = 1.0 if row == 0 else -1.0
            facing = normal @ view > 0
            order = np.argsort(tri[facing] @ view @ np.ones(3))
            shade = np.clip(np.abs(normal[facing] @ light), 0.15, 1.0)[order]
            poly = tri[facing][order][:, :, [ax_h, 1]]
            ax.add_collection(PolyCollection(
                poly, facecolors=plt.cm.bone(0.35 + 0.6 * shade), edgecolors="none"))
            ax.scatter(joints[col, :21, ax_h], joints[col, :21, 1], s=4, c="tab:red")
            ax.set_aspect("equal")
            ax.set_xlim(-1.0, 1.0)
            ax.set_ylim(-1.15, 1.0)
            ax.axis("off")
        axes[0, col].set_title(f"{title}\n{height:.2f} m", fontsize=9)
    axes[1, 0].text(-1.0, -1.1, "side view (facing right)", fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


def _build_body_model(args: argparse.Namespace) -> int:
    from egoallo_ros.body.build_anny import build

    try:
        build(args.out, num_samples=args.samples, seed=args.seed)
    except RuntimeError as exc:
        raise ValueError(str(exc)) from exc
    return 0
