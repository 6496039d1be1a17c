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
SMPL-H joint names, the joint indices other modules need, and the left/right mirror map.

Two indexings are in use: the 52 SMPL-H joints (pelvis = 0) and the 51 non-root joints the
model rotates (joint j here is SMPL-H joint j + 1). The first 21 of those are the body joints
(`body_quats`), then 15 per hand.
"""

from __future__ import annotations

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # SMPL-H (= MANO) order

BODY_JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip", "right_hip", "spine1",
    "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3",
    "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
)


def _hand_joint_names(side: str) -> tuple[str, ...]:
    return tuple(f"{side}_{finger}{k}" for finger in _FINGERS for k in (1, 2, 3))


#: The 52 SMPL-H joints, pelvis first (SMPL-H joint order).
JOINT_NAMES: tuple[str, ...] = (
    BODY_JOINT_NAMES + _hand_joint_names("left") + _hand_joint_names("right")
)

NUM_JOINTS = 52  # including the pelvis
NUM_BODY_JOINTS = 21  # joints 1..21 (body_quats)
NUM_HAND_JOINTS = 15  # per hand

# Indices in the 51/21-joint indexing (SMPL-H joint index minus one).
FOOT_JOINTS: tuple[int, int, int, int] = (6, 7, 9, 10)  # left/right ankle, left/right toe
#: The same joints in the 52-joint indexing of joint positions (pelvis = 0).
FOOT_JOINTS_52: tuple[int, ...] = tuple(j + 1 for j in FOOT_JOINTS)
#: Contact heights (m) of the foot joints (ankles, then toes), as the foot-skate metric of the
#: reference (EgoEgo's) uses them: a foot joint higher than this above the floor is in the air.
FOOT_HEIGHTS: tuple[float, float, float, float] = (0.08, 0.08, 0.04, 0.04)
HEAD = 14
LEFT_WRIST = 19
RIGHT_WRIST = 20
LEFT_HAND_SLICE = slice(21, 36)
RIGHT_HAND_SLICE = slice(36, 51)


def _mirror_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[len("left_"):]
    if name.startswith("right_"):
        return "left_" + name[len("right_"):]
    return name


#: MIRROR_PERMUTATION[j] is the 51-indexed joint that joint j becomes under a left/right
#: reflection (a self-inverse permutation; centre-line joints map to themselves).
MIRROR_PERMUTATION: tuple[int, ...] = tuple(
    JOINT_NAMES.index(_mirror_name(name)) - 1 for name in JOINT_NAMES[1:]
)

#: SMPL-H parent of each joint 1..51, in the 51-joint indexing (-1 = the pelvis).
SMPLH_PARENT_INDICES: tuple[int, ...] = (
    -1, -1, -1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 11, 12, 13, 15, 16, 17, 18,
    *(19, 21, 22, 19, 24, 25, 19, 27, 28, 19, 30, 31, 19, 33, 34),
    *(20, 36, 37, 20, 39, 40, 20, 42, 43, 20, 45, 46, 20, 48, 49),
)
