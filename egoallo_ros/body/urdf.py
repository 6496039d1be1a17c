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

"""A minimal per-body URDF and the matching joint-state convention (REP-155 names).

Why here: `/humans/bodies/<id>/joint_states` is only useful if its joint values drive a URDF to
exactly the pose the estimator computed (ROS4HRI's open issue is that they do not). So the URDF
and the JointState angles are defined together: each SMPL-H ball joint is three revolute joints
`<joint>_<id>_rx`, `_ry`, `_rz` (about the parent's x, then y, then z: R = Rx(a)·Ry(b)·Rz(c)),
with massless intermediate links `<joint>_<id>_rx_link`, `_ry_link`, ending in the link
`<joint>_<id>`. The root link is `body_<id>`, with REP-103 axes as REP-155 asks (x forward, y
left, z up of the body); `pelvis_<id>` hangs from it by a fixed joint that turns those axes into
SMPL's (x left, y up, z forward), so every SMPL-H joint frame below keeps the body model's axes.
`link_transforms` gives every link's parent transform from the JointState angles: what
robot_state_publisher computes from this URDF, so the estimator's own TF and a
robot_state_publisher beside it give the same tree.

The rest offsets come from the estimator's own forward kinematics (parent-frame offset of each
joint, identical for every frame of one shape), so the URDF is the body model at the current β
by construction; `urdf_for_shape` builds the same from the body model and β directly.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence
from xml.sax.saxutils import quoteattr

import numpy as np
import torch

from egoallo_ros.body.joints import JOINT_NAMES, SMPLH_PARENT_INDICES
from egoallo_ros.body.model import BodyModel
from egoallo_ros.geometry.numpy_se3 import matrix_to_quat, quat_apply, quat_to_matrix, swing

AXES = ("rx", "ry", "rz")
#: Rotation of the SMPL root (pelvis) frame in the REP-103 body frame: body x (forward) is
#: SMPL z, body y (left) is SMPL x, body z (up) is SMPL y.
R_BODY_ROOT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
#: `T_root_body` (wxyz_xyz): the body frame in the root frame, same origin (the pelvis joint).
T_ROOT_BODY = np.concatenate([matrix_to_quat(R_BODY_ROOT.T), np.zeros(3)])
_HEAD = JOINT_NAMES.index("head")
_FEET = (JOINT_NAMES.index("left_foot"), JOINT_NAMES.index("right_foot"))


def parent_of(joint: int) -> int:
    """SMPL-H parent (52-joint indexing) of joint 1..51."""
    return SMPLH_PARENT_INDICES[joint - 1] + 1


def link_name(joint: int, body_id: str) -> str:
    """REP-155 link/frame name of SMPL-H joint `joint` (0..51)."""
    return f"{JOINT_NAMES[joint]}_{body_id}"


def root_frame(body_id: str) -> str:
    """REP-155 body root frame."""
    return f"body_{body_id}"


def link_names(body_id: str) -> list[str]:
    """Every link of `make_urdf`'s URDF: the root, the 52 joint links, the 102 intermediates."""
    joints = [link_name(j, body_id) for j in range(1, 52)]
    return [root_frame(body_id), link_name(0, body_id), *joints,
            *(f"{name}_{a}_link" for name in joints for a in AXES[:2])]


def dof_names(body_id: str) -> list[str]:
    """The 153 revolute joint names, in JointState order (joint 1..51, then rx, ry, rz)."""
    return [f"{JOINT_NAMES[j]}_{body_id}_{a}" for j in range(1, 52) for a in AXES]


def xyz_angles(local_quats: np.ndarray) -> np.ndarray:
    """Angles (..., 51, 3) with R = Rx(a)·Ry(b)·Rz(c) from local wxyz quaternions (..., 51, 4).

    b is in [-π/2, π/2]; near b = ±π/2 (gimbal lock) a + c is what matters, and any split that
    reproduces R is returned.
    """
    R = quat_to_matrix(local_quats)
    b = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    a = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    c = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    lock = np.abs(R[..., 0, 2]) > 1.0 - 1e-9
    if np.any(lock):  # a free; put all of it in c with a = 0
        a = np.where(lock, 0.0, a)
        c = np.where(lock, np.arctan2(R[..., 1, 0], R[..., 1, 1]), c)
    return np.stack([a, b, c], axis=-1)


def matrix_from_xyz_angles(angles: np.ndarray) -> np.ndarray:
    """Rx(a)·Ry(b)·Rz(c) (..., 3, 3) from angles (..., 3): the inverse of `xyz_angles`."""
    a, b, c = (angles[..., k] for k in range(3))
    one, zero = np.ones_like(a), np.zeros_like(a)

    def rot(rows: Sequence[Sequence[np.ndarray]]) -> np.ndarray:
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    rx = rot([[one, zero, zero], [zero, np.cos(a), -np.sin(a)], [zero, np.sin(a), np.cos(a)]])
    ry = rot([[np.cos(b), zero, np.sin(b)], [zero, one, zero], [-np.sin(b), zero, np.cos(b)]])
    rz = rot([[np.cos(c), -np.sin(c), zero], [np.sin(c), np.cos(c), zero], [zero, zero, one]])
    return rx @ ry @ rz


def rest_offsets(T_world_root: np.ndarray, Ts_world_joint: np.ndarray) -> np.ndarray:
    """Offsets (51, 3) of joints 1..51 in their parent's frame, from one posed frame.

    In the body model's FK `p_j = p_parent + R_world_parent · t_j`, so
    `t_j = R_world_parentᵀ (p_j − p_parent)`: the rest skeleton at the frame's β.
    """
    Ts = np.concatenate([np.asarray(T_world_root)[None], np.asarray(Ts_world_joint)],
                        axis=0).astype(np.float64)
    Tp = Ts[[parent_of(j) for j in range(1, 52)]]
    d = Ts[1:, 4:] - Tp[:, 4:]
    q_parent_world = Tp[:, :4] * np.array([1.0, -1.0, -1.0, -1.0])
    return quat_apply(q_parent_world, d)


def rest_joints(offsets: np.ndarray) -> np.ndarray:
    """Rest joint positions (52, 3) in the root frame from parent offsets (51, 3)."""
    J = np.zeros((52, 3))
    for j in range(1, 52):
        J[j] = J[parent_of(j)] + offsets[j - 1]
    return J


def height_proxy(offsets: np.ndarray) -> float:
    """Standing height (m) from the rest skeleton (SMPL rest frame, +Y up).

    Head joint to the lower toe joint plus 0.20 m of skull and sole: a joint-only proxy (the
    node has no mesh), the same one the training-data tools use.
    """
    J = rest_joints(offsets)
    return float(J[_HEAD, 1] - min(J[_FEET[0], 1], J[_FEET[1], 1]) + 0.20)


def link_transforms(body_id: str, local_quats: np.ndarray, offsets: np.ndarray,
                    ) -> list[tuple[str, str, np.ndarray]]:
    """(parent link, child link, `T_parent_child` wxyz_xyz) for every link below `body_<id>`.

    `local_quats (51, 4)` wxyz local joint rotations (as the JointState carries them, via
    `xyz_angles`), `offsets (51, 3)` the URDF's rest offsets. Order: the fixed pelvis joint,
    then per joint 1..51 parent → `_rx_link` (offset, Rx(a)), → `_ry_link` (Ry(b)), → joint
    link (Rz(c)).
    """
    angles = xyz_angles(np.asarray(local_quats, dtype=np.float64))
    half = angles / 2.0
    zero = np.zeros(3)
    out = [(root_frame(body_id), link_name(0, body_id),
            np.concatenate([matrix_to_quat(R_BODY_ROOT), zero]))]
    for j in range(1, 52):
        name = link_name(j, body_id)
        chain = [link_name(parent_of(j), body_id), f"{name}_rx_link", f"{name}_ry_link", name]
        for k in range(3):
            q = np.zeros(4)
            q[0], q[1 + k] = math.cos(half[j - 1, k]), math.sin(half[j - 1, k])
            t = np.asarray(offsets[j - 1], dtype=np.float64) if k == 0 else zero
            out.append((chain[k], chain[k + 1], np.concatenate([q, t])))
    return out


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of a rotation matrix (R = Rz(yaw)·Ry(pitch)·Rx(roll))."""
    pitch = math.asin(-max(-1.0, min(1.0, R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def _rpy_z_to(direction: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw that turns +z onto `direction` (for a cylinder along a bone)."""
    d = direction / max(np.linalg.norm(direction), 1e-12)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    if np.linalg.norm(v) < 1e-9:  # (anti)parallel: rpy (π, 0, 0), not swing's (π, 0, π)
        return _rpy(np.eye(3) if np.dot(z, d) > 0 else np.diag([1.0, -1.0, -1.0]))
    return _rpy(swing(z, d))


_MATERIAL = "egoallo_body"


def _attrs(**attrs: str) -> str:
    """XML attributes, each value quoted and escaped."""
    return "".join(f" {k}={quoteattr(str(v))}" for k, v in attrs.items())


def _v(xs: Iterable[float]) -> str:
    return " ".join(f"{x:.6f}" for x in xs)


def make_urdf(body_id: str, offsets: np.ndarray) -> str:
    """URDF text for one body: root `body_<id>` (REP-103 axes), 3 revolute DOF per joint.

    `offsets (51, 3)`: each joint's rest offset in its parent's frame; bones are cylinders.
    """
    offsets = np.asarray(offsets, dtype=np.float64)
    children: dict[int, list[int]] = {j: [] for j in range(52)}
    for j in range(1, 52):
        children[parent_of(j)].append(j)
    out = ["<?xml version='1.0'?>", f"<robot{_attrs(name=root_frame(body_id))}>",
           f"  <material{_attrs(name=_MATERIAL)}><color{_attrs(rgba='0.2 0.6 0.9 1.0')}/>"
           "</material>",
           f"  <link{_attrs(name=root_frame(body_id))}/>"]
    material = f"<material{_attrs(name=_MATERIAL)}/>"
    for j in range(52):
        radius = 0.025 if j <= 21 else 0.008
        visuals = [f"    <visual><geometry><sphere{_attrs(radius=f'{radius * 1.3:.4f}')}/>"
                   f"</geometry>{material}</visual>"]
        for c in children[j]:
            off = offsets[c - 1]
            length = float(np.linalg.norm(off))
            if length < 1e-6:
                continue
            visuals.append(
                f"    <visual><origin{_attrs(xyz=_v(off / 2), rpy=_v(_rpy_z_to(off)))}/>"
                f"<geometry><cylinder{_attrs(radius=f'{radius:.4f}', length=f'{length:.6f}')}/>"
                f"</geometry>{material}</visual>")
        out.append(f"  <link{_attrs(name=link_name(j, body_id))}>")
        out.extend(visuals)
        out.append("  </link>")
    out.append(f"  <joint{_attrs(name=f'pelvis_{body_id}_fixed', type='fixed')}>"
               f"<parent{_attrs(link=root_frame(body_id))}/>"
               f"<child{_attrs(link=link_name(0, body_id))}/>"
               f"<origin{_attrs(xyz='0 0 0', rpy=_v(_rpy(R_BODY_ROOT)))}/></joint>")
    limit = _attrs(lower=f"{-math.pi:.6f}", upper=f"{math.pi:.6f}", effort="0",
                   velocity="100")
    for j in range(1, 52):
        name = link_name(j, body_id)
        chain = [link_name(parent_of(j), body_id), f"{name}_rx_link", f"{name}_ry_link", name]
        out.append(f"  <link{_attrs(name=chain[1])}/>\n  <link{_attrs(name=chain[2])}/>")
        for k, axis in enumerate(AXES):
            origin = offsets[j - 1] if k == 0 else np.zeros(3)
            out.append(
                f"  <joint{_attrs(name=f'{name}_{axis}', type='revolute')}>"
                f"<parent{_attrs(link=chain[k])}/><child{_attrs(link=chain[k + 1])}/>"
                f"<origin{_attrs(xyz=_v(origin), rpy='0 0 0')}/>"
                f"<axis{_attrs(xyz=_v(np.eye(3)[k]))}/><limit{limit}/></joint>")
    out.append("</robot>\n")
    return "\n".join(out)


def urdf_for_shape(body_model: BodyModel, betas: np.ndarray, body_id: str) -> str:
    """URDF of the body model at shape `betas` (16,): the rest offsets are `t_parent_joint`."""
    shaped = body_model.with_shape(torch.as_tensor(np.asarray(betas), dtype=torch.float32))
    return make_urdf(body_id, shaped.t_parent_joint.double().numpy())
