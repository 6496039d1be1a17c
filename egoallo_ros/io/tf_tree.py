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

"""A tree of static transforms (what `/tf_static` carries), queried between any two frames.

Why not tf2_ros: it does not come as a PyPI wheel here, and the nodes only need static
lookups (the CPF → camera extrinsic of the Aria glasses: `aria_device` → `aria_cpf` and
`aria_device` → `aria_camera_rgb_optical` are siblings). Poses are wxyz_xyz (7,) numpy.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from egoallo_ros.geometry.numpy_se3 import se3_compose, se3_inverse
from egoallo_ros.geometry.ros_quat import pose_to_wxyz_xyz


class StaticTfTree:
    """Parent → child transforms; `lookup(target, source)` gives T_target_source."""

    def __init__(self) -> None:
        self._parent: dict[str, tuple[str, np.ndarray]] = {}  # child → (parent, T_parent_child)

    def __len__(self) -> int:
        return len(self._parent)

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        """Set (or replace) one edge; frame names are taken without a leading '/'."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        T = np.asarray(T_parent_child, dtype=np.float64).reshape(7)
        if not parent or not child or parent == child:
            raise ValueError(f"bad transform {parent!r} -> {child!r}")
        if not np.all(np.isfinite(T)):
            raise ValueError(f"transform {parent!r} -> {child!r} has NaN or Inf")
        self._parent[child] = (parent, T)

    def add_transforms(self, transforms: Iterable[Any]) -> list[str]:
        """Add geometry_msgs/TransformStamped messages (rclpy or rosbags alike).

        Returns one error text per transform that was rejected (the others are kept).
        """
        errors = []
        for t in transforms:
            tr, r = t.transform.translation, t.transform.rotation
            try:
                self.add(t.header.frame_id, t.child_frame_id,
                         pose_to_wxyz_xyz((tr.x, tr.y, tr.z), (r.x, r.y, r.z, r.w)))
            except ValueError as exc:
                errors.append(str(exc))
        return errors

    def _to_root(self, frame: str) -> tuple[str, np.ndarray]:
        """(root, T_root_frame), walking up at most len(self) edges (a cycle stops the walk)."""
        T = np.array([1.0, 0, 0, 0, 0, 0, 0])
        for _ in range(len(self._parent) + 1):
            if frame not in self._parent:
                return frame, T
            parent, T_parent_frame = self._parent[frame]
            T = se3_compose(T_parent_frame, T)
            frame = parent
        raise ValueError(f"/tf_static has a cycle through {frame!r}")

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source (7,): maps source-frame points into target; None if not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        root_t, T_root_target = self._to_root(target)
        root_s, T_root_source = self._to_root(source)
        if root_t != root_s:
            return None
        return se3_compose(se3_inverse(T_root_target), T_root_source)
