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

"""Pure converters to ROS 2 messages as rosbags types: no rclpy, no DDS, usable in bag tools.

Why rosbags types and not rclpy's: offline tools (aria-to-bag, process-bag) must run without a
ROS graph and must serialize with rosbags (rclpy's serializer can append bytes that rosbags'
readers reject, see ros_facts.md). The estimator's outputs are built here once, for both
consumers: `frame_outputs` / `shape_outputs` give one frame's messages keyed by output (the
`OUTPUT_KEYS` table); `process-bag` writes them into a bag (`frame_messages`, keyed by topic),
and `nodes/estimator_node.py` publishes their CDR bytes (`to_cdr`) on its rclpy publishers, so
a processed bag and a live run carry the same messages. Only the node's `/diagnostics` is built
in the node. `hri_msgs/IdsList` (which rosbags lacks) is registered here from
`assets/msg/IdsList.msg`.

Poses are wxyz_xyz 7-vectors; the quaternion order flips only through
`egoallo_ros.geometry.ros_quat`.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
from pathlib import Path
import re
from typing import Any, Iterable, Sequence

import numpy as np
from rosbags.typesys import get_types_from_msg, get_typestore, Stores

from egoallo_ros.body import urdf
from egoallo_ros.body.joints import FOOT_JOINTS, LEFT_WRIST, RIGHT_WRIST
from egoallo_ros.geometry.numpy_se3 import matrix_to_quat, se3_compose
from egoallo_ros.geometry.ros_quat import wxyz_xyz_to_pose

#: The one typestore every bag tool uses (Jazzy definitions, incl. tf2_msgs and Marker.texture).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
#: Message classes by name. rosbags builds them from the definitions at run time, so their
#: fields and constants (Marker.ADD, ...) exist only there: Any, not its `type[MsgType]`.
T: dict[str, Any] = TYPESTORE.types

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
FLOAT64 = "std_msgs/msg/Float64"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
STRING = "std_msgs/msg/String"
JOINT_STATE = "sensor_msgs/msg/JointState"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK = "rosgraph_msgs/msg/Clock"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
IDS_LIST = "hri_msgs/msg/IdsList"
# rosbags' Jazzy store lacks hri_msgs: register IdsList from the definition that
# tools/gen_hri_msgs.py also generates the rclpy type from (one file).
TYPESTORE.register(get_types_from_msg(
    (Path(__file__).resolve().parents[1] / "assets" / "msg" / "IdsList.msg").read_text(),
    IDS_LIST))


# --- primitives -----------------------------------------------------------------------------


def split_ns(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of integer nanoseconds: the fields of a builtin_interfaces/Time."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


def time_msg(stamp_ns: int) -> Any:
    """builtin_interfaces/Time (rosbags) from integer nanoseconds."""
    sec, nanosec = split_ns(stamp_ns)
    return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def stamp_ns(stamp: Any) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time (rosbags' or rclpy's)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(stamp: int, frame_id: str) -> Any:
    """std_msgs/Header."""
    return T["std_msgs/msg/Header"](stamp=time_msg(stamp), frame_id=frame_id)


def _pose(T_wxyz_xyz: np.ndarray) -> Any:
    (px, py, pz), (qx, qy, qz, qw) = wxyz_xyz_to_pose(T_wxyz_xyz)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))


def pose_stamped(stamp: int, frame_id: str, T_wxyz_xyz: np.ndarray) -> Any:
    """geometry_msgs/PoseStamped of a wxyz_xyz pose."""
    return T[POSE_STAMPED](header=header(stamp, frame_id), pose=_pose(T_wxyz_xyz))


def transform_stamped(stamp: int, parent: str, child: str, T_parent_child: np.ndarray) -> Any:
    """geometry_msgs/TransformStamped: `child` expressed in `parent` (tf2's convention)."""
    (px, py, pz), (qx, qy, qz, qw) = wxyz_xyz_to_pose(T_parent_child)
    return T["geometry_msgs/msg/TransformStamped"](
        header=header(stamp, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=px, y=py, z=pz),
            rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))


def tf_message(transforms: Sequence[Any]) -> Any:
    """tf2_msgs/TFMessage."""
    return T[TF_MESSAGE](transforms=list(transforms))


def float64(value: float) -> Any:
    """std_msgs/Float64."""
    return T[FLOAT64](data=float(value))


def string(text: str) -> Any:
    """std_msgs/String."""
    return T[STRING](data=text)


def float64_array(values: np.ndarray, label: str) -> Any:
    """std_msgs/Float64MultiArray, 1-D, its one dimension labelled (documents the content)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    dim = T["std_msgs/msg/MultiArrayDimension"](label=label, size=v.size, stride=v.size)
    return T[FLOAT64_ARRAY](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0),
                            data=v)


#: Values of one MPS wrist/palm message: the stamp (ns), then per side (left, right) the
#: tracking confidence (-1: not tracked), wrist xyz, palm xyz and palm normal xyz (NaN:
#: unknown, v1 files), in the device frame, metres.
WRIST_PALM_SIZE = 21
WRIST_PALM_LABEL = ("stamp_ns,{left,right}:confidence,wrist_xyz,palm_xyz,palm_normal_xyz "
                    "(aria_device frame, m; confidence -1 = not tracked)")


def wrist_palm_array(stamp: int, confidence: np.ndarray, wrist: np.ndarray, palm: np.ndarray,
                     palm_normal: np.ndarray) -> Any:
    """std_msgs/Float64MultiArray of one MPS row: confidence (2,), wrist, palm, normal (2, 3)."""
    sides = np.concatenate([np.asarray(confidence, np.float64)[:, None], wrist, palm,
                            palm_normal], axis=1)  # (2, 10)
    return float64_array(np.concatenate([[float(stamp)], sides.ravel()]), WRIST_PALM_LABEL)


def wrist_palm_from_array(values: Any
                          ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of `wrist_palm_array`: stamp, confidence (2,), wrist, palm, normal (2, 3).

    Raises ValueError on a message of another size or a stamp that is not a non-negative
    whole number (the values themselves are checked by whoever uses them).
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (WRIST_PALM_SIZE,):
        raise ValueError(f"an MPS wrist/palm message has {WRIST_PALM_SIZE} values, got {v.size}")
    if not (np.isfinite(v[0]) and v[0] >= 0 and v[0] == np.round(v[0])):
        raise ValueError(f"MPS wrist/palm stamp {v[0]!r} is not a whole number of ns")
    sides = v[1:].reshape(2, 10)
    return int(v[0]), sides[:, 0], sides[:, 1:4], sides[:, 4:7], sides[:, 7:10]


def clock(stamp: int) -> Any:
    """rosgraph_msgs/Clock."""
    return T[CLOCK](clock=time_msg(stamp))


def pose_from_msg(pose: Any) -> np.ndarray:
    """wxyz_xyz 7-vector from a geometry_msgs/Pose (the ROS → ours boundary)."""
    from egoallo_ros.geometry.ros_quat import pose_to_wxyz_xyz

    p, q = pose.position, pose.orientation
    return pose_to_wxyz_xyz((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))


def transform_from_msg(tf: Any) -> np.ndarray:
    """wxyz_xyz 7-vector from a geometry_msgs/Transform."""
    from egoallo_ros.geometry.ros_quat import pose_to_wxyz_xyz

    p, q = tf.translation, tf.rotation
    return pose_to_wxyz_xyz((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))


# --- sensors ------------------------------------------------------------------------------


def point_cloud2(stamp: int, frame_id: str, xyz: np.ndarray) -> Any:
    """sensor_msgs/PointCloud2 with float32 x, y, z fields (unorganised, little endian)."""
    pts = np.ascontiguousarray(np.asarray(xyz, dtype="<f4").reshape(-1, 3))
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=n, offset=4 * i, datatype=pf.FLOAT32, count=1)
              for i, n in enumerate("xyz")]
    return T[POINT_CLOUD2](
        header=header(stamp, frame_id), height=1, width=pts.shape[0], fields=fields,
        is_bigendian=False, point_step=12, row_step=12 * pts.shape[0],
        data=np.frombuffer(pts.tobytes(), dtype=np.uint8), is_dense=True)


def points_from_cloud(msg: Any) -> np.ndarray:
    """(N, 3) float32 from a PointCloud2 written by `point_cloud2`."""
    return np.frombuffer(bytes(msg.data), dtype="<f4").reshape(-1, 3)


def compressed_image(stamp: int, frame_id: str, jpeg: bytes) -> Any:
    """sensor_msgs/CompressedImage carrying JPEG bytes."""
    return T[COMPRESSED_IMAGE](header=header(stamp, frame_id), format="jpeg",
                               data=np.frombuffer(jpeg, dtype=np.uint8))


def camera_info(stamp: int, frame_id: str, width: int, height: int, fx: float, fy: float,
                cx: float, cy: float) -> Any:
    """sensor_msgs/CameraInfo of an undistorted pinhole camera (plumb_bob, zero distortion)."""
    return T[CAMERA_INFO](
        header=header(stamp, frame_id), height=int(height), width=int(width),
        distortion_model="plumb_bob", d=np.zeros(5),
        k=np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]),
        binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))


# --- estimator outputs ------------------------------------------------------------------------


#: Every estimator output, in publishing order: key → (topic, type). `{p}` is the REP-155
#: per-body namespace; topics without a leading slash resolve in the node's namespace (in a
#: bag, under the root). The node creates its publishers from this table, process-bag writes
#: it and `viz/inputs.py` reads it: no other list of output topics exists.
OUTPUT_KEYS: dict[str, tuple[str, str]] = {
    "urdf": ("{p}/urdf", STRING),
    "betas": ("{p}/betas", FLOAT64_ARRAY),
    "height": ("{p}/height", FLOAT64),
    "joint_states": ("{p}/joint_states", JOINT_STATE),
    "tf": ("/tf", TF_MESSAGE),
    "root_pose": ("{p}/root_pose", POSE_STAMPED),
    "head_pose": ("{p}/head_pose", POSE_STAMPED),
    "teleop_head": ("teleop/head_pose", POSE_STAMPED),
    "teleop_left_wrist": ("teleop/left_wrist_pose", POSE_STAMPED),
    "teleop_right_wrist": ("teleop/right_wrist_pose", POSE_STAMPED),
    "teleop_poses": ("teleop/poses", POSE_ARRAY),
    "markers": ("{p}/markers", MARKER_ARRAY),
    "foot_contacts": ("{p}/foot_contacts", JOINT_STATE),
    "tracked": ("/humans/bodies/tracked", IDS_LIST),
    "diagnostics": ("/diagnostics", DIAGNOSTIC_ARRAY),
}
#: The latched outputs (transient-local): sent on the first frame and when β moves.
SHAPE_KEYS = ("urdf", "betas", "height")
#: The teleop frames, in `teleop_poses` order (head, then the wrists).
TELEOP_PARTS = ("head", "left_wrist", "right_wrist")


def teleop_frame(part: str, body_id: str) -> str:
    """Default TF frame of teleop `part` (a `TELEOP_PARTS` entry) of body `body_id`."""
    return f"teleop_{part}_{body_id}"


@dataclass(frozen=True)
class OutputNames:
    """Topics and frames of the estimator outputs (defaults: REP-155 + the teleop frames).

    An empty teleop frame name means the default `teleop_<part>_<body_id>`
    (`teleop_head_wearer`, …): with the body id, two bodies' frames never collide, and with the
    prefix they are not the URDF's own `<joint>_<id>` links (`head_wearer` is the SMPL-H head
    joint, `left_wrist_wearer` the wrist joint, which has a parent in the body's tree).
    """

    body_id: str = "wearer"
    world_frame: str = "world"
    head_frame: str = ""
    left_wrist_frame: str = ""
    right_wrist_frame: str = ""

    def __post_init__(self) -> None:
        """Fill the default teleop frame names."""
        for part in TELEOP_PARTS:
            if not getattr(self, f"{part}_frame"):
                object.__setattr__(self, f"{part}_frame", teleop_frame(part, self.body_id))

    @property
    def prefix(self) -> str:
        """REP-155 per-body namespace."""
        return f"/humans/bodies/{self.body_id}"

    @property
    def root_frame(self) -> str:
        """REP-155 body root frame."""
        return urdf.root_frame(self.body_id)

    def node_topic(self, key: str) -> str:
        """The topic name of output `key` as the node creates it (relative ones stay so)."""
        return OUTPUT_KEYS[key][0].format(p=self.prefix)

    def topic(self, key: str) -> str:
        """The absolute topic of output `key` (an `OUTPUT_KEYS` key), as a bag records it."""
        name = self.node_topic(key)
        return name if name.startswith("/") else f"/{name}"

    def topics(self) -> dict[str, str]:
        """Output topic → message type."""
        return {self.topic(k): msgtype for k, (_, msgtype) in OUTPUT_KEYS.items()}

    def latched(self) -> set[str]:
        """Output topics published transient-local (last value for late subscribers)."""
        return {self.topic(k) for k in SHAPE_KEYS}


def body_ids(topics: Iterable[str]) -> list[str]:
    """The body ids (sorted) whose `joint_states` output topic is among `topics`."""
    marker = "BODYID"
    template = re.escape(OutputNames(body_id=marker).topic("joint_states"))
    pattern = re.compile("^" + template.replace(marker, "([A-Za-z][A-Za-z0-9_]*)") + "$")
    return sorted(m.group(1) for t in topics if (m := pattern.match(t)))


#: The default output table (what `process-bag` writes).
OUTPUT_TOPICS = OutputNames().topics()


def _parents() -> list[int]:
    return [urdf.parent_of(j) for j in range(1, 52)]


def joint_state(stamp: int, local_quats: np.ndarray, body_id: str) -> Any:
    """JointState: 3 revolute DOF per joint (x-y-z angles), names and values matching the URDF."""
    angles = urdf.xyz_angles(np.asarray(local_quats, dtype=np.float64)).reshape(-1)
    return T[JOINT_STATE](header=header(stamp, urdf.root_frame(body_id)),
                          name=urdf.dof_names(body_id),
                          position=angles, velocity=np.zeros(0), effort=np.zeros(0))


def foot_contacts(stamp: int, contacts: np.ndarray, body_id: str) -> Any:
    """JointState of the 4 foot contact joints (links `<joint>_<id>`), position = contact value."""
    c = np.asarray(contacts, dtype=np.float64)
    return T[JOINT_STATE](header=header(stamp, urdf.root_frame(body_id)),
                          name=[urdf.link_name(j + 1, body_id) for j in FOOT_JOINTS],
                          position=c[list(FOOT_JOINTS)], velocity=np.zeros(0),
                          effort=np.zeros(0))


def body_transforms(stamp: int, names: OutputNames, T_world_root: np.ndarray,
                    local_quats: np.ndarray, offsets: np.ndarray, T_world_cpf: np.ndarray,
                    Ts_world_joint: np.ndarray, joint_tf: bool = True) -> list[Any]:
    """world → body_<id> (REP-103 axes), every URDF link below it, and the teleop frames.

    The links come from `urdf.link_transforms` (the JointState angles on the URDF's rest
    `offsets (51, 3)`), i.e. what robot_state_publisher computes from the latched URDF; with
    `joint_tf` False they are left to it. The teleop frames (children of the world frame):
    the head is the CPF pose, the wrists the SMPL-H wrist joints (`Ts_world_joint (51, 7)`).
    """
    bid = names.body_id
    T_world_body = se3_compose(np.asarray(T_world_root, dtype=np.float64), urdf.T_ROOT_BODY)
    out = [transform_stamped(stamp, names.world_frame, names.root_frame, T_world_body)]
    if joint_tf:
        out += [transform_stamped(stamp, parent, child, T)
                for parent, child, T in urdf.link_transforms(bid, local_quats, offsets)]
    w = names.world_frame
    out.append(transform_stamped(stamp, w, names.head_frame, T_world_cpf))
    out.append(transform_stamped(stamp, w, names.left_wrist_frame, Ts_world_joint[LEFT_WRIST]))
    out.append(transform_stamped(stamp, w, names.right_wrist_frame,
                                 Ts_world_joint[RIGHT_WRIST]))
    return out


def _color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a)


def _marker(stamp: int, frame: str, ns: str, mid: int, kind: int, scale: float,
            color: Any, points: np.ndarray) -> Any:
    M = T["visualization_msgs/msg/Marker"]
    return M(
        header=header(stamp, frame), ns=ns, id=mid, type=kind, action=M.ADD,
        pose=_pose(np.array([1.0, 0, 0, 0, 0, 0, 0])),
        scale=T["geometry_msgs/msg/Vector3"](x=scale, y=scale, z=scale), color=color,
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
        points=[T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z))
                for x, y, z in points],
        colors=[], texture_resource="",
        texture=T[COMPRESSED_IMAGE](header=header(0, ""), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)


def delete_all_markers(stamp: int, frame_id: str) -> Any:
    """MarkerArray holding one DELETEALL (what the node sends after a stream reset)."""
    M = T["visualization_msgs/msg/Marker"]
    marker = _marker(stamp, frame_id, "", 0, M.ARROW, 0.0, _color(0, 0, 0, 0), np.zeros((0, 3)))
    marker.action = M.DELETEALL
    return T[MARKER_ARRAY](markers=[marker])


def skeleton_markers(stamp: int, names: OutputNames, joints_world: np.ndarray,
                     reset: bool = False) -> Any:
    """MarkerArray as the node sends it: ns `<id>/body` and `<id>/hands`, SPHERE_LIST + LINE_LIST.

    `reset` prepends a DELETEALL (what the node sends after a stream reset).
    """
    M = T["visualization_msgs/msg/Marker"]
    J = np.asarray(joints_world, dtype=np.float64)
    parents = _parents()
    frame = names.world_frame
    markers = list(delete_all_markers(stamp, frame).markers) if reset else []
    for ns, lo, hi, size, rgba in (("body", 0, 22, 0.05, (0.2, 0.6, 0.9, 1.0)),
                                   ("hands", 22, 52, 0.015, (0.9, 0.5, 0.2, 1.0))):
        bones = np.array([(parents[j - 1], j) for j in range(max(lo, 1), hi)]).reshape(-1)
        color = _color(*rgba)
        markers.append(_marker(stamp, frame, f"{names.body_id}/{ns}", 0, M.SPHERE_LIST, size,
                               color, J[lo:hi]))
        markers.append(_marker(stamp, frame, f"{names.body_id}/{ns}", 1, M.LINE_LIST,
                               size * 0.4, color, J[bones]))
    return T[MARKER_ARRAY](markers=markers)


def diagnostics(stamp: int, name: str, hardware_id: str, level: int, message: str,
                values: Iterable[tuple[str, Any]]) -> Any:
    """diagnostic_msgs/DiagnosticArray with one status (values stringified)."""
    kv = T["diagnostic_msgs/msg/KeyValue"]
    status = T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[kv(key=str(k), value=(f"{v:.6g}" if isinstance(v, float) else str(v)))
                for k, v in values])
    return T[DIAGNOSTIC_ARRAY](header=header(stamp, ""), status=[status])


def body_urdf(names: OutputNames, offsets: np.ndarray) -> tuple[str, float]:
    """URDF text and the standing-height proxy (m) of rest offsets (51, 3)."""
    return urdf.make_urdf(names.body_id, offsets), urdf.height_proxy(offsets)


def shape_offsets(frame: Any) -> np.ndarray:
    """Rest offsets (51, 3) of a `FrameEstimate`'s skeleton: what its URDF is built from."""
    return urdf.rest_offsets(frame.T_world_root, frame.Ts_world_joint)


def shape_outputs(frame: Any, names: OutputNames = OutputNames()) -> dict[str, Any]:
    """The latched outputs (`SHAPE_KEYS`) at one `FrameEstimate`'s shape: URDF, β, height."""
    text, height = body_urdf(names, shape_offsets(frame))
    return {"urdf": string(text), "betas": float64_array(frame.betas, "betas"),
            "height": float64(height)}


def ids_list(stamp: int, ids: Sequence[str]) -> Any:
    """hri_msgs/IdsList (the REP-155 `/humans/bodies/tracked` message)."""
    return T[IDS_LIST](header=header(stamp, ""), ids=list(ids))


def teleop_poses(stamp: int, frame_id: str, poses: Sequence[np.ndarray]) -> Any:
    """geometry_msgs/PoseArray of wxyz_xyz poses (head, left wrist, right wrist)."""
    return T[POSE_ARRAY](header=header(stamp, frame_id), poses=[_pose(p) for p in poses])


def frame_outputs(frame: Any, names: OutputNames = OutputNames(), *,
                  offsets: np.ndarray | None = None, tf: bool = True, joint_tf: bool = True,
                  markers: bool = True) -> dict[str, Any]:
    """Key → message for one `FrameEstimate`, in publishing order, stamped with its input stamp.

    `offsets (51, 3)`: the rest skeleton of the URDF in effect (the latched one), which the
    joint transforms on /tf use so that they equal what robot_state_publisher computes from
    that URDF and the JointState; None = this frame's own. `tf`/`markers` False leave those
    out (the node's `publish_tf`/`publish_markers`), `joint_tf` False keeps only world →
    body_<id> and the teleop frames on /tf (`publish_joint_tf`), so nothing is built that is
    not sent.
    """
    s = int(frame.timestamp_ns)
    w = names.world_frame
    teleop = [frame.T_world_cpf, frame.Ts_world_joint[LEFT_WRIST],
              frame.Ts_world_joint[RIGHT_WRIST]]
    out = {
        "joint_states": joint_state(s, frame.local_quats, names.body_id),
        "root_pose": pose_stamped(s, w, frame.T_world_root),
        "head_pose": pose_stamped(s, w, frame.T_world_cpf),
        **{f"teleop_{part}": pose_stamped(s, w, T_w) for part, T_w in zip(TELEOP_PARTS, teleop)},
        "teleop_poses": teleop_poses(s, w, teleop),
    }
    if tf:
        out["tf"] = tf_message(body_transforms(
            s, names, frame.T_world_root, frame.local_quats,
            shape_offsets(frame) if offsets is None else offsets, frame.T_world_cpf,
            frame.Ts_world_joint, joint_tf=joint_tf))
    out["foot_contacts"] = foot_contacts(s, frame.contacts, names.body_id)
    if markers:
        out["markers"] = skeleton_markers(s, names, frame.joints_world)
    out["tracked"] = ids_list(s, [names.body_id])
    return out


def frame_messages(frame: Any, names: OutputNames = OutputNames(), shape: bool = False,
                   offsets: np.ndarray | None = None) -> list[tuple[str, Any]]:
    """(topic, message) pairs for one `FrameEstimate`: what the node publishes for it.

    `shape` puts the latched URDF, β and height first (the node sends them on the first frame
    and whenever β moves by more than its `urdf_beta_tolerance`: see `ShapeLatch`); `offsets`
    as in `frame_outputs`.
    """
    out = {**(shape_outputs(frame, names) if shape else {}),
           **frame_outputs(frame, names, offsets=offsets)}
    return [(names.topic(key), msg) for key, msg in out.items()]


def to_cdr(msg: Any) -> bytes:
    """CDR bytes of a rosbags message: what the node hands to rclpy's `publish(bytes)`."""
    return bytes(TYPESTORE.serialize_cdr(msg, msg.__msgtype__))


#: The stamp and first float64 value the templates of `FrameCdr` carry, to be found again.
_SENTINEL_NS = 1_234_567_890_987_654_321
_SENTINEL_BASE = 98_765.4321


def _ros7(T: np.ndarray) -> np.ndarray:
    """wxyz_xyz poses (..., 7) → ROS field order (..., 7): position x, y, z, then x, y, z, w."""
    return np.asarray(T, dtype=np.float64)[..., [4, 5, 6, 1, 2, 3, 0]]


class _Template:
    """CDR bytes of one message whose layout never changes, with stamp and values patched in.

    Built from a message whose header stamps are `_SENTINEL_NS`; its float64 `slots` (object,
    attribute: a float, or a float64 array of fixed length) are overwritten here with distinct
    sentinels, whose bytes are located once. `fill` writes a stamp and the values (in slot
    order) into a copy.
    """

    def __init__(self, msg: Any, slots: list[tuple[Any, str]], stamps: int) -> None:
        """Serialize `msg` (`stamps` headers at `_SENTINEL_NS`) with sentinels in `slots`."""
        sizes = [np.size(getattr(obj, attr)) for obj, attr in slots]
        sentinels = _SENTINEL_BASE + np.arange(sum(sizes)) * 0.0078125
        k = 0
        for (obj, attr), n in zip(slots, sizes):
            old = getattr(obj, attr)
            setattr(obj, attr, sentinels[k:k + n].copy() if isinstance(old, np.ndarray)
                    else float(sentinels[k]))
            k += n
        data = to_cdr(msg)
        self.data = np.frombuffer(data, dtype=np.uint8).copy()
        # CDR aligns a float64 to 8 bytes after the 4-byte encapsulation header, a uint32 to 4,
        # and keeps the fields in order: the sentinels are every 8th byte from 4, in order.
        words = np.frombuffer(data, dtype="<f8", offset=4, count=(len(data) - 4) // 8)
        at = np.flatnonzero(np.isin(words, sentinels))
        if not np.array_equal(words[at], sentinels):
            raise AssertionError(f"{msg.__msgtype__} template: float64 sentinels not found")
        self.value_bytes = ((4 + 8 * at)[:, None] + np.arange(8)).reshape(-1)
        u4 = np.frombuffer(data, dtype="<u4", count=len(data) // 4)
        sec, nsec = split_ns(_SENTINEL_NS)
        hits = np.flatnonzero((u4[:-1] == sec) & (u4[1:] == nsec))
        if len(hits) != stamps:
            raise AssertionError(f"{msg.__msgtype__} template: {len(hits)} stamps, not {stamps}")
        self.stamp_bytes = (4 * hits)[:, None] + np.arange(8)

    def fill(self, stamp: int, values: np.ndarray) -> bytes:
        """The message's CDR bytes with `stamp` in every header and `values` in the slots."""
        out = self.data.copy()
        out[self.value_bytes] = np.ascontiguousarray(values, dtype="<f8").reshape(-1).view(
            np.uint8)
        sec, nsec = split_ns(stamp)  # int32, uint32: out of range raises, as rosbags does
        out[self.stamp_bytes] = np.concatenate([np.array([sec], "<i4").view(np.uint8),
                                                np.array([nsec], "<u4").view(np.uint8)])
        return out.tobytes()


class ShapeLatch:
    """Decide when the latched shape outputs go out: first frame, then when β moves > tol."""

    def __init__(self, tolerance: float = 0.05) -> None:
        """`tolerance`: the node's `urdf_beta_tolerance` default."""
        self.tolerance = tolerance
        self._betas: np.ndarray | None = None

    def __call__(self, betas: np.ndarray) -> bool:
        """True if the shape outputs should be sent for a frame with these β."""
        b = np.asarray(betas, dtype=np.float64)
        if self._betas is not None and np.max(np.abs(b - self._betas)) <= self.tolerance:
            return False
        self._betas = b
        return True


def json_string(obj: Any) -> Any:
    """std_msgs/String holding compact JSON."""
    return string(json.dumps(obj, sort_keys=True))


def _pose_slots(pose: Any) -> list[tuple[Any, str]]:
    """A geometry_msgs/Pose's 7 float64 fields in `_ros7` order."""
    return ([(pose.position, a) for a in "xyz"] + [(pose.orientation, a) for a in "xyzw"])


class FrameCdr:
    """`to_cdr` of every `frame_outputs` message, at a fraction of the cost (for the node).

    Why: a frame's messages hold up to 159 transforms, 154 marker points and 153 joint angles;
    built as rosbags objects and serialized field by field they cost ≈ 5 ms per frame on this
    CPU, idle (`bench/bench_outputs.py`), a sixth of a 30 Hz period. For given names their
    layout never changes (the strings and sequence lengths are fixed), so each is serialized
    once as a `_Template`, and a frame only writes its stamp and its float64 values, computed
    with vectorised numpy, into a copy. The bytes
    decode to the same messages as `frame_outputs` (test/test_frame_cdr.py); the estimator
    node publishes them.
    """

    def __init__(self, names: OutputNames = OutputNames()) -> None:
        """Serialize the templates of `names` (about 20 ms, once)."""
        self.names = names
        s, w, bid = _SENTINEL_NS, names.world_frame, names.body_id
        I7 = np.array([1.0, 0, 0, 0, 0, 0, 0])
        self._templates: dict[str, _Template] = {}
        js = joint_state(s, np.tile([1.0, 0, 0, 0], (51, 1)), bid)
        self._templates["joint_states"] = _Template(js, [(js, "position")], 1)
        for key in ("root_pose", "head_pose", *(f"teleop_{p}" for p in TELEOP_PARTS)):
            msg = pose_stamped(s, w, I7)
            self._templates[key] = _Template(msg, _pose_slots(msg.pose), 1)
        poses = teleop_poses(s, w, [I7] * 3)
        self._templates["teleop_poses"] = _Template(
            poses, [slot for p in poses.poses for slot in _pose_slots(p)], 1)
        for joint_tf in (True, False):
            tf = tf_message(body_transforms(s, names, I7, np.tile([1.0, 0, 0, 0], (51, 1)),
                                            np.zeros((51, 3)), I7, np.tile(I7, (51, 1)),
                                            joint_tf=joint_tf))
            self._templates[f"tf_{joint_tf}"] = _Template(tf, [
                slot for t in tf.transforms for slot in
                [(t.transform.translation, a) for a in "xyz"]
                + [(t.transform.rotation, a) for a in "xyzw"]], len(tf.transforms))
        contacts = foot_contacts(s, np.zeros(21), bid)
        self._templates["foot_contacts"] = _Template(contacts, [(contacts, "position")], 1)
        markers = skeleton_markers(s, names, np.zeros((52, 3)))
        self._templates["markers"] = _Template(markers, [
            (p, a) for m in markers.markers for p in m.points for a in "xyz"],
            len(markers.markers))
        self._templates["tracked"] = _Template(ids_list(s, [bid]), [], 1)
        parents = _parents()
        #: Joint rows of the marker points, in `skeleton_markers` order.
        self._marker_rows = np.concatenate([
            rows for lo, hi in ((0, 22), (22, 52)) for rows in (
                np.arange(lo, hi),
                np.array([(parents[j - 1], j) for j in range(max(lo, 1), hi)]).reshape(-1))])
        self._pelvis = np.concatenate([matrix_to_quat(urdf.R_BODY_ROOT), np.zeros(3)])

    def _transforms(self, frame: Any, angles: np.ndarray, offsets: np.ndarray,
                    joint_tf: bool) -> np.ndarray:
        """wxyz_xyz (M, 7) of `body_transforms`' transforms, in its order, vectorised.

        `angles (51, 3)`: the frame's `urdf.xyz_angles` (its JointState values).
        """
        T_world_body = se3_compose(np.asarray(frame.T_world_root, dtype=np.float64),
                                   urdf.T_ROOT_BODY)
        rows = [T_world_body[None]]
        if joint_tf:
            half = angles / 2.0
            links = np.zeros((51, 3, 7))
            links[:, :, 0] = np.cos(half)
            links[:, [0, 1, 2], [1, 2, 3]] = np.sin(half)
            links[:, 0, 4:] = offsets
            rows += [self._pelvis[None], links.reshape(-1, 7)]
        Ts = np.asarray(frame.Ts_world_joint, dtype=np.float64)
        rows.append(np.stack([np.asarray(frame.T_world_cpf, dtype=np.float64),
                              Ts[LEFT_WRIST], Ts[RIGHT_WRIST]]))
        return np.concatenate(rows)

    def __call__(self, frame: Any, *, offsets: np.ndarray | None = None, tf: bool = True,
                 joint_tf: bool = True, markers: bool = True) -> dict[str, bytes]:
        """Key → CDR bytes of `frame_outputs(frame, self.names, ...)`, in the same order."""
        s = int(frame.timestamp_ns)
        t = self._templates
        Ts = np.asarray(frame.Ts_world_joint, dtype=np.float64)
        teleop = _ros7(np.stack([np.asarray(frame.T_world_cpf, dtype=np.float64),
                                 Ts[LEFT_WRIST], Ts[RIGHT_WRIST]]))
        angles = urdf.xyz_angles(np.asarray(frame.local_quats, dtype=np.float64))
        out = {
            "joint_states": t["joint_states"].fill(s, angles),
            "root_pose": t["root_pose"].fill(s, _ros7(frame.T_world_root)),
            "head_pose": t["head_pose"].fill(s, teleop[0]),
            **{f"teleop_{part}": t[f"teleop_{part}"].fill(s, teleop[k])
               for k, part in enumerate(TELEOP_PARTS)},
            "teleop_poses": t["teleop_poses"].fill(s, teleop),
        }
        if tf:
            rest = shape_offsets(frame) if offsets is None else offsets
            out["tf"] = t[f"tf_{joint_tf}"].fill(
                s, _ros7(self._transforms(frame, angles, rest, joint_tf)))
        out["foot_contacts"] = t["foot_contacts"].fill(
            s, np.asarray(frame.contacts, dtype=np.float64)[list(FOOT_JOINTS)])
        if markers:
            out["markers"] = t["markers"].fill(
                s, np.asarray(frame.joints_world, dtype=np.float64)[self._marker_rows])
        out["tracked"] = t["tracked"].fill(s, np.zeros(0))
        return out
