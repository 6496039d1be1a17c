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
The target body skeleton as numpy arrays, plus numpy forward kinematics.

Why a numpy view of the body model: the data pipeline runs FK over whole clips on the CPU
in float64; the torch `BodyModel` is queried once per shape (joints, CPF offset) and the
rest is plain numpy. Frames follow the body model (§4.1): the 52 joints in SMPL-H order,
index 0 the pelvis (the root), rest pose a T-pose in SMPL's frame (+Y up, +Z forward,
+X the body's left), metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from egoallo_ros.body.joints import JOINT_NAMES, MIRROR_PERMUTATION, SMPLH_PARENT_INDICES
from egoallo_ros.geometry.numpy_se3 import quat_to_matrix

#: SMPL-H joint names, 52, pelvis first (index k here is index k-1 in the model's 51 joints).
SMPLH_NAMES: tuple[str, ...] = JOINT_NAMES

#: Parent of each of the 52 joints (-1 for the pelvis).
SMPLH_PARENTS: np.ndarray = np.array([-1] + [p + 1 for p in SMPLH_PARENT_INDICES], np.int64)

#: Left/right mirror permutation of the 52 joints (an involution).
SMPLH_MIRROR: np.ndarray = np.array([0] + [m + 1 for m in MIRROR_PERMUTATION], np.int64)

NUM_JOINTS = 52
NUM_BODY = 21  # body joints after the pelvis (model indices 0..20)
NUM_HAND = 15  # joints per hand


@dataclass(frozen=True)
class TargetSkeleton:
    """A shaped body as numpy arrays (all in SMPL's rest frame, metres)."""

    betas: np.ndarray  # (16,)
    joints_rest: np.ndarray  # (52, 3) rest joint positions relative to the pelvis
    T_head_cpf: np.ndarray  # (7,) wxyz_xyz, identity rotation (§4.3)
    height: float  # standing height of the shaped body, metres (for stats/augmentation)
    root_offset: np.ndarray  # (3,) pelvis position in the model's template frame (AMASS trans)

    @property
    def t_parent_joint(self) -> np.ndarray:
        """(51, 3) offset of joints 1..51 from their parents in the rest pose."""
        return self.joints_rest[1:] - self.joints_rest[SMPLH_PARENTS[1:]]


def skeleton_from_model(model: Any, betas: np.ndarray) -> TargetSkeleton:
    """Query a `BodyModel` (egoallo_ros.body.model) for the shape `betas` (16,)."""
    import torch

    b = torch.as_tensor(np.asarray(betas, dtype=np.float32))
    with torch.no_grad():
        shaped = model.with_shape(b)
        joints_zero = shaped.joints_zero.detach().cpu().double().numpy()  # (51, 3)
        T_head_cpf = shaped.T_head_cpf().detach().cpu().double().numpy()
        height = _height_of(shaped, joints_zero)
        root = getattr(shaped, "root_offset", None)
        root_offset = np.zeros(3) if root is None else root.detach().cpu().double().numpy()
    joints = np.concatenate([np.zeros((1, 3)), joints_zero], axis=0)
    return TargetSkeleton(np.asarray(betas, dtype=np.float64), joints, T_head_cpf, height,
                          root_offset)


def _height_of(shaped: Any, joints_zero: np.ndarray) -> float:
    """Standing height: mesh extent along +Y if the model has vertices, else a joint proxy."""
    verts = getattr(shaped, "verts_zero", None)
    if verts is not None:
        v = verts.detach().cpu().double().numpy()
        return float(v[:, 1].max() - v[:, 1].min())
    return joint_height_proxy(np.concatenate([np.zeros((1, 3)), joints_zero]))


def joint_height_proxy(joints_rest: np.ndarray) -> float:
    """
    Height from joints only (52, 3): head joint to toe joint, plus skull and sole margins.

    The margins (0.17 m above the head joint, 0.03 m below the toe joint) are typical adult
    proportions; used only when the model exposes no vertices.
    """
    return float(joints_rest[15, 1] - joints_rest[[10, 11], 1].min() + 0.20)


def forward_kinematics(
    R_world_root: np.ndarray, p_world_root: np.ndarray, local_rots: np.ndarray,
    t_parent_joint: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """
    World rotations (..., 52, 3, 3) and positions (..., 52, 3) of all joints.

    R_world_root (..., 3, 3), p_world_root (..., 3): the pelvis joint frame; local_rots
    (..., 51, 3, 3): parent-relative rotations of joints 1..51; t_parent_joint (51, 3).
    """
    shape = R_world_root.shape[:-2]
    R = np.empty(shape + (NUM_JOINTS, 3, 3))
    p = np.empty(shape + (NUM_JOINTS, 3))
    R[..., 0, :, :] = R_world_root
    p[..., 0, :] = p_world_root
    for j in range(1, NUM_JOINTS):
        par = SMPLH_PARENTS[j]
        R[..., j, :, :] = R[..., par, :, :] @ local_rots[..., j - 1, :, :]
        p[..., j, :] = p[..., par, :] + np.einsum(
            "...ab,b->...a", R[..., par, :, :], t_parent_joint[j - 1])
    return R, p


def head_to_cpf(R_world_head: np.ndarray, p_world_head: np.ndarray,
                T_head_cpf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_world_cpf = T_world_head · T_head_cpf as rotation (..., 3, 3) and position (..., 3)."""
    R_hc = quat_to_matrix(T_head_cpf[:4])
    return R_world_head @ R_hc, p_world_head + np.einsum(
        "...ab,b->...a", R_world_head, T_head_cpf[4:])
