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

"""What a render needs, read from a pred npz (`egoallo estimate`) or a `process-bag` bag.

Both sources become one `RenderInput` of a single body sample, so the renderer never looks at
file formats. The mesh needs the root, the 51 local rotations and β; without them (a ground-truth
npz from `cpf-from-bvh`, say) only the skeleton can be drawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egoallo_ros.body.joints import FOOT_JOINTS

#: Optional npz keys the renderer draws when present (not written by `egoallo estimate` today):
#: world wrist observations (T, 2, 3), NaN where a side was not observed (0 = left, 1 = right).
WRIST_OBS_KEY = "wrist_obs_world"
#: Optional npz key: a static scene point cloud (N, 3) in the world.
POINTS_KEY = "points_world"


@dataclass(frozen=True)
class RenderInput:
    """One body sample over T frames, in the world frame (Z up).

    timestamps_ns (T,); Ts_world_cpf (T, 7) wxyz_xyz; joints_world (T, 52, 3); floor_z;
    contacts (T, 21) or None; mesh inputs Ts_world_root (T, 7), local_quats (T, 51, 4) and
    betas (T, 16), or None each; wrist_obs (T, 2, 3) NaN where unobserved, or None;
    points (N, 3) or None; images: (stamp ns, JPEG bytes) of the head camera, time ordered.
    """

    timestamps_ns: np.ndarray
    Ts_world_cpf: np.ndarray
    joints_world: np.ndarray
    floor_z: float
    contacts: np.ndarray | None = None
    Ts_world_root: np.ndarray | None = None
    local_quats: np.ndarray | None = None
    betas: np.ndarray | None = None
    wrist_obs: np.ndarray | None = None
    points: np.ndarray | None = None
    images: tuple[tuple[int, bytes], ...] = ()
    source: str = ""

    @property
    def num_frames(self) -> int:
        """T."""
        return int(self.joints_world.shape[0])

    @property
    def has_mesh(self) -> bool:
        """True if the skinned mesh can be posed (root, rotations and β all known)."""
        return (self.Ts_world_root is not None and self.local_quats is not None
                and self.betas is not None)

    def fps(self) -> float:
        """Frame rate from the stamps (30 if they are missing or degenerate)."""
        t = np.asarray(self.timestamps_ns, dtype=np.float64)
        if t.size < 2 or t[-1] <= t[0]:
            return 30.0
        return float((t.size - 1) / ((t[-1] - t[0]) * 1e-9))


def load_input(path: str | Path, sample: int = 0) -> RenderInput:
    """A pred/gt npz, or a bag (folder, .mcap or .db3) written by `egoallo process-bag`."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"render input not found: {path}")
    if path.suffix == ".npz":
        return load_npz(path, sample)
    return load_bag(path)


def _pick(arr: np.ndarray, sample: int, key: str, path: Path, sample_ndim: int) -> np.ndarray:
    """Select sample K of an (S, T, ...) array; arrays without the S axis pass through."""
    arr = np.asarray(arr)
    if arr.ndim < sample_ndim:
        return arr
    if not -arr.shape[0] <= sample < arr.shape[0]:
        raise ValueError(f"{path}: --sample {sample} is out of range, {key!r} has "
                         f"{arr.shape[0]} samples")
    return arr[sample]


def load_npz(path: str | Path, sample: int = 0) -> RenderInput:
    """
    Read an `egoallo estimate` npz (S samples; `sample` picks one) or a (T, 52, 3) gt npz.

    Needs `joints_world` or the mesh inputs (`Ts_world_root`, `body_quats`, `betas`); hands
    default to identity; `floor_z` defaults to the lowest joint minus 1 cm.
    """
    path = Path(path)
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable npz file ({exc})") from exc
    with npz:
        d = {k: npz[k] for k in npz.files}
    if "Ts_world_cpf" not in d:
        raise ValueError(f"{path}: missing key 'Ts_world_cpf' (has {sorted(d)})")
    cpf = np.asarray(d["Ts_world_cpf"], dtype=np.float64)
    T = cpf.shape[0]
    root = quats = betas = None
    if all(k in d for k in ("Ts_world_root", "body_quats", "betas")):
        root = _pick(d["Ts_world_root"], sample, "Ts_world_root", path, 3).astype(np.float64)
        body = _pick(d["body_quats"], sample, "body_quats", path, 4)
        hands = []
        for key in ("left_hand_quats", "right_hand_quats"):
            if key in d:
                hands.append(_pick(d[key], sample, key, path, 4))
            else:
                hands.append(np.tile(np.array([1.0, 0, 0, 0]), body.shape[:-2] + (15, 1)))
        quats = np.concatenate([body, *hands], axis=-2).astype(np.float64)
        b = np.asarray(d["betas"], dtype=np.float64)
        if b.ndim == 1:  # gt: one shape for the sequence
            b = np.broadcast_to(b, (T, b.shape[0]))
        betas = _pick(b, sample, "betas", path, 3)
    if "joints_world" in d:
        joints = _pick(d["joints_world"], sample, "joints_world", path, 4).astype(np.float64)
    elif root is not None and quats is not None and betas is not None:  # set together
        joints = _joints_from_model(root, quats, betas)
    else:
        raise ValueError(f"{path}: needs 'joints_world' or 'Ts_world_root' + 'body_quats' + "
                         "'betas' to draw a body")
    for name, arr in (("joints_world", joints), ("Ts_world_root", root)):
        if arr is not None and arr.shape[0] != T:
            raise ValueError(f"{path}: {name!r} has {arr.shape[0]} frames, 'Ts_world_cpf' {T}")
    contacts = None
    if "contacts" in d:
        contacts = _pick(d["contacts"], sample, "contacts", path, 3).astype(np.float64)
    floor_z = float(d["floor_z"]) if "floor_z" in d else float(joints[..., 2].min() - 0.01)
    stamps = (np.asarray(d["timestamps_ns"], dtype=np.int64) if "timestamps_ns" in d
              else np.round(np.arange(T) * 1e9 / 30.0).astype(np.int64))
    wrist = (np.asarray(d[WRIST_OBS_KEY], dtype=np.float64) if WRIST_OBS_KEY in d else None)
    points = (np.asarray(d[POINTS_KEY], dtype=np.float64) if POINTS_KEY in d else None)
    return RenderInput(stamps, cpf, joints, floor_z, contacts, root, quats, betas, wrist,
                       points, source=str(path))


def _joints_from_model(root: np.ndarray, quats: np.ndarray, betas: np.ndarray) -> np.ndarray:
    """Joint positions (T, 52, 3) by forward kinematics of the shipped body model."""
    import torch

    from egoallo_ros.body.model import BodyModel

    with torch.no_grad():
        shaped = BodyModel.load().with_shape(torch.as_tensor(betas, dtype=torch.float32))
        posed = shaped.with_pose(torch.as_tensor(root, dtype=torch.float32),
                                 torch.as_tensor(quats, dtype=torch.float32))
        return posed.joints_world().double().numpy()


# --- bags ------------------------------------------------------------------------------------

def load_bag(path: str | Path, body_id: str | None = None) -> RenderInput:
    """
    Read the estimator outputs of a `process-bag` bag (or a recording of the live node).

    Frames are the stamps of `/humans/bodies/<id>/markers` (joint positions) or, in a bag
    without markers (`publish_markers: false`), of the frames whose joints forward kinematics
    gives from `root_pose`, `joint_states` (the URDF's x-y-z angles of each local rotation)
    and the latched `betas`, which are also the mesh inputs. The head comes from `head_pose`;
    foot contacts from `foot_contacts`; the floor, points and RGB images from the
    copied-through Aria topics. Topic names come from `ros_convert.OutputNames`.
    """
    from egoallo_ros.body.urdf import matrix_from_xyz_angles
    from egoallo_ros.geometry.numpy_se3 import matrix_to_quat
    from egoallo_ros.io import ros_convert as rc
    from egoallo_ros.io.bags import (
        deserialize,
        FLOOR_HEIGHT,
        iter_messages,
        open_bag,
        POINTS,
        RGB_IMAGE,
    )

    path = Path(path)
    with open_bag(path) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        ids = rc.body_ids(topics)
        if body_id is None:
            if not ids:
                template = rc.OutputNames(body_id="<id>").topic("joint_states")
                raise ValueError(f"{path}: no {template} topic: not an estimator output bag "
                                 "(run `egoallo process-bag` on it first)")
            body_id = ids[0]
        names = rc.OutputNames(body_id=body_id)
        p = names.prefix
        key_of = {names.topic(k): k for k in ("markers", "head_pose", "root_pose",
                                              "foot_contacts", "betas", "joint_states")}
        wanted = [*key_of, FLOOR_HEIGHT, POINTS, RGB_IMAGE]
        joints: dict[int, np.ndarray] = {}
        heads: dict[int, np.ndarray] = {}
        roots: dict[int, np.ndarray] = {}
        locals_: dict[int, np.ndarray] = {}
        feet: dict[int, np.ndarray] = {}
        betas: list[tuple[int, np.ndarray]] = []
        images: list[tuple[int, bytes]] = []
        floor = None
        points = None
        for conn, log_ns, raw in iter_messages(reader, [t for t in wanted if t in topics]):
            msg = deserialize(raw, conn.msgtype, path)
            topic = conn.topic
            key = key_of.get(topic)
            if key == "markers":
                pts = {}
                for m in msg.markers:
                    if m.type == m.SPHERE_LIST and m.action == m.ADD:
                        pts[m.ns] = np.array([[q.x, q.y, q.z] for q in m.points])
                body, hands = pts.get(f"{body_id}/body"), pts.get(f"{body_id}/hands")
                if body is not None and hands is not None and len(body) + len(hands) == 52:
                    joints[rc.stamp_ns(msg.markers[-1].header.stamp)] = np.concatenate(
                        [body, hands])
            elif key == "head_pose":
                heads[rc.stamp_ns(msg.header.stamp)] = rc.pose_from_msg(msg.pose)
            elif key == "root_pose":
                roots[rc.stamp_ns(msg.header.stamp)] = rc.pose_from_msg(msg.pose)
            elif key == "foot_contacts":
                c = np.zeros(21)
                c[list(FOOT_JOINTS)] = np.asarray(msg.position, dtype=np.float64)[:4]
                feet[rc.stamp_ns(msg.header.stamp)] = c
            elif key == "betas":
                betas.append((int(log_ns), np.asarray(msg.data, np.float64)))  # latched
            elif key == "joint_states":
                angles = np.asarray(msg.position, dtype=np.float64)
                if angles.size == 51 * 3:
                    locals_[rc.stamp_ns(msg.header.stamp)] = matrix_to_quat(
                        matrix_from_xyz_angles(angles.reshape(51, 3)))
            elif topic == FLOOR_HEIGHT:
                floor = float(msg.data)
            elif topic == POINTS:
                points = rc.points_from_cloud(msg).astype(np.float64)
            elif topic == RGB_IMAGE:
                images.append((rc.stamp_ns(msg.header.stamp), bytes(msg.data)))
    if joints:
        have = [s for s in joints if s in heads]
    else:  # no markers: the frames forward kinematics can pose
        have = [s for s in heads if s in roots and s in locals_] if betas else []
    stamps = np.array(sorted(have), dtype=np.int64)
    if stamps.size == 0:
        raise ValueError(f"{path}: no frame has {p}/head_pose with {p}/markers, or with "
                         f"{p}/root_pose, {p}/joint_states and {p}/betas")
    cpf = np.stack([heads[s] for s in stamps])
    contacts = (np.stack([feet.get(s, np.zeros(21)) for s in stamps]) if feet else None)
    root = quats = beta_arr = None
    if betas and all(s in roots and s in locals_ for s in stamps):
        root = np.stack([roots[s] for s in stamps])
        quats = np.stack([locals_[s] for s in stamps])
        beta_arr = _latest(betas, stamps)
    if joints:
        J = np.stack([joints[s] for s in stamps])
    else:  # then every stamp has a root pose and joint states, and betas came
        assert root is not None and quats is not None and beta_arr is not None
        J = _joints_from_model(root, quats, beta_arr)
    floor_z = floor if floor is not None else float(J[..., 2].min() - 0.01)
    return RenderInput(stamps, cpf, J, floor_z, contacts, root, quats, beta_arr, None, points,
                       tuple(sorted(images, key=lambda e: e[0])), source=str(path))


def _latest(values: list[tuple[int, np.ndarray]], stamps: np.ndarray) -> np.ndarray:
    """(T, n): for each stamp the last value sent at or before it (the first value before)."""
    times = np.array([s for s, _ in values])
    idx = np.clip(np.searchsorted(times, stamps, side="right") - 1, 0, len(values) - 1)
    return np.stack([values[i][1] for i in idx])
