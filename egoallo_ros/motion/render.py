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

"""
A picture of retargeting: source skeleton next to the retargeted body, a few frames.

Orthographic front and side views in each frame's body-facing coordinates (pelvis forward
toward the viewer), source in blue on the left, body model in orange on the right, and the
two overlaid in the middle column, with the CPF's forward (+Z) axis in green.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from egoallo_ros.geometry.numpy_se3 import quat_to_matrix
from egoallo_ros.motion.bvh import read_bvh
from egoallo_ros.motion.dataset import ClipProcessor
from egoallo_ros.motion.sequence import training_arrays
from egoallo_ros.motion.skeleton import SMPLH_PARENTS


def _facing_frame(R_root: np.ndarray) -> np.ndarray:
    """World -> view rotation (3, 3): rows are the body's left, forward and world up."""
    fwd = R_root[:, 2].copy()  # SMPL +Z forward
    fwd[2] = 0.0
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    left = np.cross(np.array([0.0, 0.0, 1.0]), fwd)
    # view axes: horizontal (viewer's right = body's left), depth (toward viewer), up
    return np.stack([left, fwd, np.array([0.0, 0.0, 1.0])])


def render_clip(path: str | Path, out: str | Path, model: Any, num_frames: int = 4,
                frames: list[int] | None = None) -> Path:
    """Render `num_frames` evenly spaced frames (or `frames`) of a BVH clip to a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clip = read_bvh(path)
    proc = ClipProcessor(model)
    seq, target, rt = proc.posed(clip)
    arr = training_arrays(seq, target, floor_z=0.0, drop_first=False)
    tgt = arr["joints_world"]  # (T, 52, 3)
    ret = rt.retarget(clip)
    src = ret.source_joints - np.array([0.0, 0.0, 0.0])
    # Bring the source into the same floor-normalized world as the target.
    src = src + (seq.p_world_root[0] - ret.p_world_root[0])
    used = {clip.skeleton.index(n) for n in rt.rig.orient.values()}
    src_par = np.where(np.isin(clip.skeleton.parents, list(used)), clip.skeleton.parents, -1)
    T = tgt.shape[0]
    if frames is None:
        frames = [int(i) for i in np.linspace(0, T - 1, num_frames + 2)[1:-1]]
    cpf = arr["T_world_cpf"]
    fig, axes = plt.subplots(2, len(frames), figsize=(4.2 * len(frames), 8.5), squeeze=False)
    for col, t in enumerate(frames):
        V = _facing_frame(seq.R_world_root[t])
        centre = seq.p_world_root[t] * np.array([1.0, 1.0, 0.0])
        s = (src[t] - centre) @ V.T
        g = (tgt[t] - centre) @ V.T
        c_p = (cpf[t, 4:] - centre) @ V.T
        c_f = quat_to_matrix(cpf[t, :4])[:, 2] @ V.T
        for row, (h, name) in enumerate(((0, "front"), (1, "side"))):
            ax = axes[row, col]
            for dx, pts, par, color, lw in (
                (-0.9, s, src_par, "tab:blue", 2.0), (0.0, s, src_par, "tab:blue", 1.0),
                (0.0, g, SMPLH_PARENTS, "tab:orange", 1.0),
                (0.9, g, SMPLH_PARENTS, "tab:orange", 2.0),
            ):
                for j, pj in enumerate(par):
                    if pj < 0:
                        continue
                    ax.plot([pts[j, h] + dx, pts[pj, h] + dx], [pts[j, 2], pts[pj, 2]],
                            color=color, lw=lw)
            for dx in (0.0, 0.9):
                ax.annotate("", xy=(c_p[h] + dx + 0.15 * c_f[h], c_p[2] + 0.15 * c_f[2]),
                            xytext=(c_p[h] + dx, c_p[2]),
                            arrowprops={"arrowstyle": "->", "color": "tab:green"})
            ax.axhline(0.0, color="0.6", lw=0.8)
            ax.set_aspect("equal")
            ax.set_xlim(-1.5, 1.5)
            ax.set_ylim(-0.1, 2.0)
            ax.set_title(f"frame {t} ({name}): source | overlay | body", fontsize=9)
    fig.suptitle(f"{Path(path).name}  beta-fit height {target.height:.2f} m", fontsize=11)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
