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

"""The image node → estimator hand message: one geometry_msgs/PoseArray per side.

In the image's (optical) frame, stamped with the image stamp. `poses[k].position` is keypoint k
in MANO order (wrist; index, middle, pinky, ring, thumb 1–3; tips of thumb, index, middle, ring,
pinky), metres: the fitted hand's when the detector fits one (consistent with the rotations
below), else the detection's. `poses[0].orientation` is the wrist orientation (camera ← wrist);
`poses[k].orientation` for k = 1…15 is the fitted local rotation of MANO joint k, which is
SMPL-H hand joint k − 1 (identity when the detector does not fit); the tips' are identity.
A PoseArray keeps the message standard (RViz shows it) while carrying what the guidance needs.
"""

from __future__ import annotations

from typing import Any

from geometry_msgs.msg import Pose, PoseArray
import numpy as np

from egoallo_ros.geometry import wxyz_to_xyzw, xyzw_to_wxyz
from egoallo_ros.hands.observations import TimedHand
from egoallo_ros.nodes.common import stamp_to_ns

NUM_KEYPOINTS = 21
NUM_HAND_JOINTS = 15


def _pose(position: np.ndarray, quat_wxyz: np.ndarray) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in wxyz_to_xyzw(np.asarray(quat_wxyz, float)))
    return pose


def hand_to_pose_array(header: Any | None, keypoints: np.ndarray, wrist_quat: np.ndarray,
                       hand_quats: np.ndarray | None) -> PoseArray:
    """Encode keypoints (21, 3), wrist_quat (4,) wxyz and hand_quats (15, 4) wxyz or None.

    `header` (std_msgs/Header) is copied in when given; None leaves the default one.
    """
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    quats = np.tile(identity, (NUM_KEYPOINTS, 1))
    quats[0] = wrist_quat
    if hand_quats is not None:
        quats[1:1 + NUM_HAND_JOINTS] = hand_quats
    arr = PoseArray(poses=[_pose(p, q) for p, q in zip(np.asarray(keypoints, float), quats)])
    if header is not None:
        arr.header = header
    return arr


def pose_array_to_hand(msg: PoseArray, side: str) -> tuple[str, TimedHand]:
    """(camera frame id, the observation) from a hand PoseArray; ValueError when malformed."""
    if len(msg.poses) != NUM_KEYPOINTS:
        raise ValueError(f"hand PoseArray has {len(msg.poses)} poses, expected {NUM_KEYPOINTS}")
    if not msg.header.frame_id:
        raise ValueError("hand PoseArray has no frame_id (the camera frame is needed)")
    xyz = np.array([(p.position.x, p.position.y, p.position.z) for p in msg.poses])
    xyzw = np.array([(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
                     for p in msg.poses])
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(xyzw))):
        raise ValueError("hand PoseArray has NaN or Inf")
    norms = np.linalg.norm(xyzw[:1 + NUM_HAND_JOINTS], axis=-1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise ValueError("hand PoseArray orientations must be unit quaternions")
    wxyz = xyzw_to_wxyz(xyzw[:1 + NUM_HAND_JOINTS] / norms[:, None])
    hand = TimedHand(stamp_to_ns(msg.header.stamp), side, np.concatenate((wxyz[0], xyz[0])),
                     wxyz[1:1 + NUM_HAND_JOINTS], xyz, 1.0)
    return msg.header.frame_id.lstrip("/"), hand
