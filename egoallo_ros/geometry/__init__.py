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

"""Batched SO(3)/SE(3) in torch: wxyz quaternions, wxyz_xyz transforms, `T_a_b` maps b to a."""

from egoallo_ros.geometry.ros_quat import (
    pose_to_wxyz_xyz,
    wxyz_to_xyzw,
    wxyz_xyz_to_pose,
    xyzw_to_wxyz,
)
from egoallo_ros.geometry.se3 import (
    identity_se3,
    se3_apply,
    se3_compose,
    se3_exp,
    se3_from_matrix,
    se3_from_rotation_translation,
    se3_inverse,
    se3_log,
    se3_to_matrix,
)
from egoallo_ros.geometry.so3 import (
    forward_yaw,
    identity_quat,
    matrix_to_quat,
    project_to_so3,
    quat_apply,
    quat_inverse,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rot_z,
    skew,
    slerp,
    so3_exp,
    so3_log,
    so3_matrix_exp,
    yaw_quat,
)

__all__ = [
    "forward_yaw", "identity_quat", "identity_se3", "matrix_to_quat", "pose_to_wxyz_xyz",
    "project_to_so3", "quat_apply", "quat_inverse", "quat_multiply", "quat_normalize",
    "quat_to_matrix", "rot_z", "se3_apply", "se3_compose", "se3_exp", "se3_from_matrix",
    "se3_from_rotation_translation", "se3_inverse", "se3_log", "se3_to_matrix", "skew", "slerp",
    "so3_exp", "so3_log", "so3_matrix_exp", "wxyz_to_xyzw", "wxyz_xyz_to_pose", "xyzw_to_wxyz",
    "yaw_quat",
]
