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
AMASS npz (official SMPL-H layout) into the same per-frame pipeline as the BVH data.

An AMASS file holds `poses` (T, 156) axis-angle (root 3, 21 body joints 63, left hand 45,
right hand 45), `trans` (T, 3), `betas` (>= 10), `mocap_framerate`, `gender`, in a Z-up
world. SMPL's `trans` is not the pelvis: the pelvis joint sits at trans + the shaped
template's pelvis position (`root_offset`), which is what `T_world_root` stores (§4.1).
Preprocessing follows the reference (§5.3): keep the middle 80 %, drop clips under 1 s,
contacts at the source rate, then resample to 30 fps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from egoallo_ros.geometry.numpy_se3 import so3_matrix_exp
from egoallo_ros.motion.sequence import mirror, PosedSequence, training_arrays
from egoallo_ros.motion.skeleton import skeleton_from_model, TargetSkeleton

NUM_BETAS = 16


def read_amass(path: str | Path) -> dict[str, Any]:
    """Load and check an AMASS npz; ValueError naming the file and the key on bad content."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable npz ({exc})") from exc
    for key in ("poses", "trans", "betas", "mocap_framerate"):
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r} (AMASS layout)")
    poses = np.asarray(data["poses"], dtype=np.float64)
    trans = np.asarray(data["trans"], dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 156:
        raise ValueError(f"{path}: 'poses' has shape {poses.shape}, expected (T, 156)")
    if trans.shape != (poses.shape[0], 3):
        raise ValueError(f"{path}: 'trans' has shape {trans.shape}, expected {(len(poses), 3)}")
    betas = np.zeros(NUM_BETAS)
    b = np.asarray(data["betas"], dtype=np.float64).ravel()[:NUM_BETAS]
    betas[:b.size] = b
    fps = float(np.asarray(data["mocap_framerate"]))
    if not fps > 0:
        raise ValueError(f"{path}: bad 'mocap_framerate' {fps}")
    gender = str(np.asarray(data.get("gender", "neutral")))
    return {"poses": poses, "trans": trans, "betas": betas, "fps": fps, "gender": gender}


def amass_sequence(data: dict[str, Any], target: TargetSkeleton,
                   crop: bool = True) -> PosedSequence:
    """The posed sequence of an AMASS recording (`read_amass` output) on `target`."""
    poses, trans = data["poses"], data["trans"]
    if crop:  # the middle 80 %, as the reference's preprocessing
        n = poses.shape[0]
        lo, hi = int(0.1 * n), int(0.9 * n)
        poses, trans = poses[lo:hi], trans[lo:hi]
    if poses.shape[0] < data["fps"]:
        raise ValueError(f"sequence shorter than 1 s ({poses.shape[0]} frames)")
    R = so3_matrix_exp(poses.reshape(-1, 52, 3))
    return PosedSequence(R_world_root=R[:, 0], p_world_root=trans + target.root_offset,
                         local_rots=R[:, 1:], fps=float(data["fps"]))


def amass_arrays(path: str | Path, model: Any, crop: bool = True
                 ) -> tuple[TargetSkeleton, list[dict[str, np.ndarray]]]:
    """Training arrays of an AMASS file and of its mirror image (betas used as given)."""
    data = read_amass(path)
    target = skeleton_from_model(model, data["betas"])
    try:
        seq = amass_sequence(data, target, crop)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return target, [training_arrays(s, target) for s in (seq, mirror(seq))]
