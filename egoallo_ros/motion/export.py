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
Estimates out to the formats other tools open: BVH (Blender, MotionBuilder) and CSV.

Input: the arrays of an estimate npz (`pipeline.estimate.Estimate.to_npz_dict` keys,
S samples of T frames) and the body model. The BVH is the SMPL-H skeleton (52 joints, the
body model's names) with the sample's mean estimated shape, metres, Y up (the BVH habit;
Blender's importer turns it into its Z-up scene), root position channels plus ZXY Euler
angles, at the stamps' mean frame rate. `egoallo cpf-from-bvh --rig smpl` reads it back. The
CSV has one row per stamp: each joint's world position (Z-up, m) and world rotation (wxyz).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from egoallo_ros.body.joints import JOINT_NAMES
from egoallo_ros.geometry.numpy_se3 import matrix_to_quat, quat_to_matrix
from egoallo_ros.motion.bvh import BvhSkeleton, format_bvh, Y_UP_TO_Z_UP
from egoallo_ros.motion.skeleton import (
    forward_kinematics,
    skeleton_from_model,
    SMPLH_PARENTS,
    TargetSkeleton,
)

EXPORT_KEYS = ("Ts_world_root", "body_quats", "left_hand_quats", "right_hand_quats", "betas",
               "timestamps_ns", "joints_world")
#: End Site lengths (m) past the leaf joints: skull top above the head joint, finger tips.
_HEAD_TOP = 0.10


def body_skeleton(joints_rest: np.ndarray, names: Sequence[str] = JOINT_NAMES,
                  order: str = "zxy") -> BvhSkeleton:
    """
    The 52-joint body as a BVH hierarchy: offsets from the rest joints (52, 3), metres.

    The root carries position and rotation channels, every other joint rotations in `order`;
    leaves get an End Site continuing their bone (the head: straight up).
    """
    rot = tuple(f"{c}rotation" for c in order.lower())
    channels = tuple((("xposition", "yposition", "zposition") + rot) if j == 0 else rot
                     for j in range(52))
    offsets = np.zeros((52, 3))
    offsets[1:] = joints_rest[1:] - joints_rest[SMPLH_PARENTS[1:]]
    ends = {}
    for j in range(52):
        if j in SMPLH_PARENTS:
            continue
        ends[j] = (np.array([0.0, _HEAD_TOP, 0.0]) if j == 15 else 0.6 * offsets[j])
    return BvhSkeleton(tuple(names), SMPLH_PARENTS.copy(), offsets, channels, ends)


def _local_rots(data: dict[str, np.ndarray], s: int) -> np.ndarray:
    """(T, 51, 3, 3) local rotations of sample s: 21 body, 15 left, 15 right hand."""
    q = np.concatenate([data["body_quats"][s], data["left_hand_quats"][s],
                        data["right_hand_quats"][s]], axis=1).astype(np.float64)
    return quat_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))


def check_estimate(data: dict[str, np.ndarray], sample: int, origin: str) -> None:
    """ValueError naming `origin` and the problem, for a file that is not an estimate."""
    missing = [k for k in EXPORT_KEYS if k not in data]
    if missing:
        raise ValueError(f"{origin}: not an estimate (missing {', '.join(missing)})")
    S, T = data["Ts_world_root"].shape[:2]
    if not 0 <= sample < S:
        raise ValueError(f"{origin}: sample {sample} out of range (the file has {S})")
    if T < 1:
        raise ValueError(f"{origin}: no frames")


def estimate_skeleton(data: dict[str, np.ndarray], model: Any, sample: int) -> TargetSkeleton:
    """The body with the sample's mean estimated shape."""
    return skeleton_from_model(model, np.asarray(data["betas"][sample], np.float64).mean(0))


def frame_time(timestamps_ns: np.ndarray) -> float:
    """Seconds per frame: the stamps' median step (30 fps for a single frame)."""
    if timestamps_ns.size < 2:
        return 1.0 / 30.0
    return float(np.median(np.diff(timestamps_ns.astype(np.int64)))) * 1e-9


def _rotation(T: np.ndarray) -> np.ndarray:
    """Rotation matrices (T, 3, 3) of wxyz_xyz poses (T, 7) stored as float32."""
    return quat_to_matrix(T[:, :4] / np.linalg.norm(T[:, :4], axis=-1, keepdims=True))


def estimate_bvh(data: dict[str, np.ndarray], model: Any, sample: int = 0) -> str:
    """BVH text of one sample of an estimate (see the module doc)."""
    target = estimate_skeleton(data, model, sample)
    T_root = np.asarray(data["Ts_world_root"][sample], np.float64)
    C_T = Y_UP_TO_Z_UP.T
    R_root = C_T @ _rotation(T_root)
    p_root = T_root[:, 4:] @ C_T.T
    local = np.concatenate([R_root[:, None], _local_rots(data, sample)], axis=1)
    return format_bvh(body_skeleton(target.joints_rest), local, p_root,
                      frame_time(np.asarray(data["timestamps_ns"])))


def estimate_csv(data: dict[str, np.ndarray], model: Any, sample: int = 0) -> str:
    """
    CSV text of one sample: a row per stamp, world joint positions and rotations.

    Columns: `timestamp_ns`, then per joint `NAME_x, _y, _z` (world, m) and `NAME_qw, _qx,
    _qy, _qz` (world rotation); the positions are the estimate's own (per-frame shape).
    """
    target = estimate_skeleton(data, model, sample)
    T_root = np.asarray(data["Ts_world_root"][sample], np.float64)
    R_root = _rotation(T_root)
    R, _ = forward_kinematics(R_root, T_root[:, 4:], _local_rots(data, sample),
                              target.t_parent_joint)
    q = matrix_to_quat(R)  # (T, 52, 4)
    p = np.asarray(data["joints_world"][sample], np.float64)  # (T, 52, 3)
    head = ["timestamp_ns"] + [f"{n}_{c}" for n in JOINT_NAMES
                               for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    rows = [",".join(head)]
    stamps = np.asarray(data["timestamps_ns"]).astype(np.int64)
    block = np.concatenate([p, q], axis=-1).reshape(len(stamps), -1)
    for t, vals in zip(stamps, block):
        rows.append(f"{int(t)}," + ",".join(f"{v:.6f}" for v in vals))
    return "\n".join(rows) + "\n"


def read_estimate(path: str | Path) -> dict[str, np.ndarray]:
    """An estimate npz's arrays (never unpickled)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable npz ({exc})") from None
