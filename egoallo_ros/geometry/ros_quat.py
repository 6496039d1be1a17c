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

"""The one boundary between our `wxyz` quaternions and ROS messages' `x, y, z, w` order."""

from __future__ import annotations

import numpy as np


def wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """ROS order (..., 4) x, y, z, w from our order w, x, y, z."""
    q = np.asarray(q_wxyz)
    return np.concatenate((q[..., 1:4], q[..., :1]), axis=-1)


def xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Our order (..., 4) w, x, y, z from ROS order x, y, z, w."""
    q = np.asarray(q_xyzw)
    return np.concatenate((q[..., 3:4], q[..., :3]), axis=-1)


def pose_to_wxyz_xyz(position: tuple[float, float, float],
                     orientation_xyzw: tuple[float, float, float, float]) -> np.ndarray:
    """A wxyz_xyz 7-vector from a ROS position and x, y, z, w orientation."""
    x, y, z, w = orientation_xyzw
    return np.array([w, x, y, z, *position], dtype=np.float64)


def wxyz_xyz_to_pose(T: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(position xyz, orientation x, y, z, w) as plain floats for a ROS message from a 7-vector."""
    T = np.asarray(T, dtype=np.float64)
    return (float(T[4]), float(T[5]), float(T[6])), (
        float(T[1]), float(T[2]), float(T[3]), float(T[0]))
