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

"""ROS conformance of the processed demo bag: TF for every URDF link, REP-155/103 frames.

The URDF is parsed here with xml.etree and walked with this file's own forward kinematics
(rpy origins, revolute axes, quaternion and axis-angle maths written out below); the joint
values come from the bag's JointState. What RViz's RobotModel or robot_state_publisher would
compute must equal the estimator's TF to < 1 mm at every frame, for every link.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterator
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from egoallo_ros.io import bags
from egoallo_ros.io import ros_convert as rc

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "data" / "demo" / "aria_sample.mcap"
P = "/humans/bodies/wearer"


def _quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    """URDF origin rpy: fixed-axis roll about x, pitch about y, yaw about z."""
    return (_axis_angle(np.array([0.0, 0, 1]), y) @ _axis_angle(np.array([0.0, 1, 0]), p)
            @ _axis_angle(np.array([1.0, 0, 0]), r))


def _tf_matrix(t: Any) -> np.ndarray:
    T = np.eye(4)
    r, p = t.transform.rotation, t.transform.translation
    T[:3, :3] = _quat_matrix(r.x, r.y, r.z, r.w)
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def urdf_fk(text: str, positions: dict[str, float]) -> tuple[str, dict[str, np.ndarray]]:
    """The root link and every link's 4×4 pose in it, for joint values `positions`."""
    robot = ET.fromstring(text)
    links = [link.get("name") for link in robot.findall("link")]
    joints = robot.findall("joint")
    children = {j.find("child").get("link") for j in joints}
    (root,) = [link for link in links if link not in children]
    by_parent: dict[str, list[ET.Element]] = {}
    for j in joints:
        by_parent.setdefault(j.find("parent").get("link"), []).append(j)
    poses = {root: np.eye(4)}
    stack = [root]
    while stack:
        link = stack.pop()
        for j in by_parent.get(link, []):
            origin = j.find("origin")
            T = np.eye(4)
            if origin is not None:
                T[:3, 3] = [float(v) for v in origin.get("xyz", "0 0 0").split()]
                T[:3, :3] = _rpy(*(float(v) for v in origin.get("rpy", "0 0 0").split()))
            if j.get("type") == "revolute":
                R = np.eye(4)
                R[:3, :3] = _axis_angle(np.array([float(v) for v in j.find("axis").get(
                    "xyz").split()]), positions[j.get("name")])
                T = T @ R
            else:
                assert j.get("type") == "fixed", j.get("type")
            child = j.find("child").get("link")
            poses[child] = poses[link] @ T
            stack.append(child)
    assert set(poses) == set(links)
    return root, poses


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, list[Any]]]:
    """The demo bag through process-bag (shipped prior, few steps): (log ns, message) by topic."""
    import torch

    from egoallo_ros.pipeline.process_bag import process_bag
    from egoallo_ros.pipeline.stream import StreamConfig

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("conformance") / "demo_out.mcap"
        process_bag(DEMO, out, StreamConfig(hop=64, steps=2, warm_steps=1, seed=0),
                    progress=False)
    finally:
        torch.set_num_threads(before)
    msgs: dict[str, list[Any]] = {}
    with bags.open_bag(out) as reader:
        for conn, log_ns, raw in bags.iter_messages(reader):
            msg = bags.deserialize(raw, conn.msgtype, out)
            msgs.setdefault(conn.topic, []).append((log_ns, msg))
    yield msgs


def _urdf_in_effect(urdfs: list[tuple[int, Any]], log_ns: int) -> str:
    return [m.data for t, m in urdfs if t <= log_ns][-1]


def test_every_urdf_link_on_tf_equals_urdf_fk_of_joint_states(
        demo_out: dict[str, list[Any]]) -> None:
    """Every frame: a transform for each of the URDF's links; URDF + JointState FK = TF."""
    urdfs = demo_out[f"{P}/urdf"]
    tf_by_stamp: dict[int, dict[str, Any]] = {}
    for _, m in demo_out["/tf"]:
        for t in m.transforms:
            frames = tf_by_stamp.setdefault(rc.stamp_ns(t.header.stamp), {})
            assert t.child_frame_id not in frames, f"{t.child_frame_id} has two parents"
            frames[t.child_frame_id] = t
    joint_states = demo_out[f"{P}/joint_states"]
    assert len(joint_states) > 300
    worst = 0.0
    for log_ns, js in joint_states:
        text = _urdf_in_effect(urdfs, log_ns)
        root, fk = urdf_fk(text, dict(zip(js.name, js.position)))
        assert root == "body_wearer" and len(fk) == 155
        tf = tf_by_stamp[rc.stamp_ns(js.header.stamp)]
        assert set(fk) <= set(tf), set(fk) - set(tf)  # every link has a transform

        def world(frame: str) -> np.ndarray:
            T = np.eye(4)
            while frame != "world":
                t = tf[frame]
                T = _tf_matrix(t) @ T
                frame = t.header.frame_id
            return T

        T_world_body = world(root)
        for link, T_body_link in fk.items():
            want = T_world_body @ T_body_link
            got = world(link)
            err = float(np.linalg.norm(got[:3, 3] - want[:3, 3]))
            worst = max(worst, err)
            assert err < 1e-3, (link, err)
            assert np.abs(got[:3, :3] - want[:3, :3]).max() < 1e-4, link
    assert worst < 1e-3


def test_body_frame_is_rep103_and_teleop_frames(demo_out: dict[str, list[Any]]) -> None:
    """body_wearer: z up (world), x forward (the head's gaze, level); teleop = their topics."""
    roots = {rc.stamp_ns(m.header.stamp): m for _, m in demo_out[f"{P}/root_pose"]}
    tilt, heading = [], []
    for _, m in demo_out["/tf"]:
        by_child = {t.child_frame_id: t for t in m.transforms}
        if "body_wearer" not in by_child:
            continue
        body, head = by_child["body_wearer"], by_child["teleop_head_wearer"]
        assert body.header.frame_id == "world" and head.header.frame_id == "world"
        R = _tf_matrix(body)[:3, :3]
        tilt.append(math.degrees(math.acos(np.clip(R[2, 2], -1.0, 1.0))))
        # The CPF looks along its +z; the body faces along its +x: same heading, level.
        gaze = _tf_matrix(head)[:3, 2]
        fwd = R[:, 0]
        heading.append(math.degrees(abs(math.atan2(
            gaze[0] * fwd[1] - gaze[1] * fwd[0], gaze[0] * fwd[0] + gaze[1] * fwd[1]))))
        # Same origin as the SMPL root (pelvis) pose.
        root = roots[rc.stamp_ns(body.header.stamp)].pose.position
        tr = body.transform.translation
        assert abs(root.x - tr.x) + abs(root.y - tr.y) + abs(root.z - tr.z) < 1e-6
    assert np.median(tilt) < 10.0, np.percentile(tilt, [50, 90])
    assert np.median(heading) < 45.0, np.percentile(heading, [50, 90])

    tracked = demo_out["/humans/bodies/tracked"]
    assert len(tracked) == len(demo_out[f"{P}/joint_states"])
    assert all(list(m.ids) == ["wearer"] for _, m in tracked)
    arrays = demo_out["/teleop/poses"]
    assert len(arrays) == len(tracked)
    singles = [{rc.stamp_ns(m.header.stamp): m.pose for _, m in demo_out[f"/teleop/{k}_pose"]}
               for k in ("head", "left_wrist", "right_wrist")]
    for _, arr in arrays[::25]:
        s = rc.stamp_ns(arr.header.stamp)
        assert arr.header.frame_id == "world" and len(arr.poses) == 3
        for pose, single in zip(arr.poses, singles):
            np.testing.assert_allclose(rc.pose_from_msg(pose), rc.pose_from_msg(single[s]))
    tf_frames = {t.child_frame_id for _, m in demo_out["/tf"] for t in m.transforms}
    assert {f"teleop_{k}_wearer" for k in ("head", "left_wrist", "right_wrist")} <= tf_frames
