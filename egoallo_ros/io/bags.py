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

"""ROS 2 bags with rosbags (pure Python): writing and reading, and the topics of an Aria bag.

Why rosbags and not rclpy here: every bag tool must run without a ROS graph, and rosbags is the
serializer whose output both rosbags and rclpy read back (rclpy's `serialize_message` can append
bytes that rosbags rejects: ros_facts.md). The message builders are in
`egoallo_ros.io.ros_convert`; Aria → bag is `egoallo_ros.io.aria_bag`, and running the estimator
over a bag `egoallo_ros.pipeline.process_bag`.

Bags are either rosbag2 folders (metadata.yaml + storage file) or, when the path ends in
``.mcap``/``.db3``, one storage file (written to a hidden folder and moved into place on close, so
a crash never leaves a half-written bag under the final name). Latched topics carry a
transient-local offered QoS in the bag (MCAP channel metadata / metadata.yaml), which the player
honours.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
import shutil
from typing import Any, Iterable, Iterator

import numpy as np
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.aria import WristPalmSamples
from egoallo_ros.io.trajectory import CpfTrajectory, validate_timestamps

TYPESTORE = rc.TYPESTORE

# --- topics and frames of an Aria bag ----------------------------------------------------------

WORLD_FRAME = "world"
DEVICE_FRAME = "aria_device"
CPF_FRAME = "aria_cpf"
RGB_FRAME = "aria_camera_rgb_optical"

DEVICE_POSE = "/aria/device_pose"
CPF_POSE = "/aria/cpf_pose"
FLOOR_HEIGHT = "/aria/floor_height"
POINTS = "/aria/points"
RGB_IMAGE = "/aria/camera_rgb/image/compressed"
RGB_INFO = "/aria/camera_rgb/camera_info"
CALIBRATION = "/aria/calibration"
#: Aria MPS wrist and palm estimates, one std_msgs/Float64MultiArray per CSV row (see
#: `ros_convert.wrist_palm_array`; the message type has no header, so the stamp is inside).
MPS_WRIST_PALM = "/aria/mps/wrist_and_palm"
TF = "/tf"
TF_STATIC = "/tf_static"


def _qos(depth: int, durability: QosDurability) -> Qos:
    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=depth, reliability=QosReliability.RELIABLE,
               durability=durability, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)


#: Offered QoS written for latched topics (tf2_ros' static profile, depth 1).
LATCHED_QOS = _qos(1, QosDurability.TRANSIENT_LOCAL)
#: Offered QoS written for streams (reliable, volatile, tf2's depth 100).
STREAM_QOS = _qos(100, QosDurability.VOLATILE)


def is_latched(connection: Connection) -> bool:
    """True if the bag offered this topic transient-local (a latched topic)."""
    profiles = getattr(connection.ext, "offered_qos_profiles", None) or []
    return any(q.durability == QosDurability.TRANSIENT_LOCAL for q in profiles)


# --- writing ----------------------------------------------------------------------------------

_SUFFIX_STORAGE = {".mcap": "mcap", ".db3": "sqlite3"}
_STORAGE_PLUGIN = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


class BagWriter:
    """A rosbag2 writer that serializes rosbags messages and remembers one connection per topic.

    Use as a context manager. ``path`` ending in ``.mcap``/``.db3`` gives a single storage file
    (its suffix fixes the storage); any other path gives a rosbag2 folder in ``storage``.
    """

    def __init__(self, path: Path | str, storage: str | None = None,
                 overwrite: bool = False) -> None:
        """Check the target; nothing is created before ``__enter__``."""
        self.path = Path(path)
        suffix_storage = _SUFFIX_STORAGE.get(self.path.suffix)
        if storage is None:
            storage = suffix_storage or "mcap"
        if storage not in _STORAGE_PLUGIN:
            raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
        if suffix_storage is not None and suffix_storage != storage:
            raise ValueError(f"{self.path}: a {self.path.suffix} file is {suffix_storage} "
                             f"storage, not {storage}")
        if self.path.exists():
            if not overwrite:
                raise ValueError(f"{self.path} exists already (remove it or pass overwrite)")
        self.storage = storage
        self.overwrite = overwrite
        self.single_file = suffix_storage is not None
        self._dir = (self.path.parent / f".{self.path.name}.writing" if self.single_file
                     else self.path)
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> "BagWriter":
        """Open the underlying rosbags Writer (in the hidden folder for a single file)."""
        if self.path.exists() and self.overwrite:
            shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
        if self.single_file and self._dir.exists():
            shutil.rmtree(self._dir)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = Writer(self._dir, version=9, storage_plugin=_STORAGE_PLUGIN[self.storage])
        self._writer.open()
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        """Close; move a single storage file into place, or remove the partial bag on error."""
        assert self._writer is not None
        try:
            self._writer.close()
        finally:
            self._writer = None
        if exc_type is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            return
        if self.single_file:
            inner = self._dir / f"{self._dir.name}{self.path.suffix}"
            inner.replace(self.path)
            shutil.rmtree(self._dir)

    def add_topic(self, topic: str, msgtype: str, latched: bool = False,
                  qos: list[Qos] | None = None, msgdef: str | None = None,
                  digest: str | None = None) -> Connection:
        """Register ``topic`` once (later calls return the same connection)."""
        assert self._writer is not None, "use BagWriter as a context manager"
        if topic in self._connections:
            conn = self._connections[topic]
            if conn.msgtype != msgtype:
                raise ValueError(f"{topic}: already registered as {conn.msgtype}, not {msgtype}")
            return conn
        profiles = qos if qos is not None else [LATCHED_QOS if latched else STREAM_QOS]
        if msgdef is not None and digest:
            conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=digest,
                                               offered_qos_profiles=profiles)
        else:
            conn = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                               offered_qos_profiles=profiles)
        self._connections[topic] = conn
        self.counts[topic] = 0
        return conn

    def write(self, topic: str, stamp_ns: int, msg: Any, latched: bool = False) -> None:
        """Serialize ``msg`` (a rosbags message) with rosbags and write it at ``stamp_ns``."""
        msgtype = msg.__msgtype__
        conn = self.add_topic(topic, msgtype, latched=latched)
        self.write_raw(conn, stamp_ns, TYPESTORE.serialize_cdr(msg, msgtype))

    def write_raw(self, conn: Connection, stamp_ns: int, data: bytes | memoryview) -> None:
        """Write already serialized CDR bytes (copying a bag through)."""
        assert self._writer is not None
        self._writer.write(conn, int(stamp_ns), data)
        self.counts[conn.topic] += 1


# --- reading ----------------------------------------------------------------------------------


def _bad_bag(path: Path | str, exc: BaseException) -> ValueError:
    return ValueError(f"{path}: not a readable ROS 2 bag (truncated or corrupt?): "
                      f"{type(exc).__name__}: {exc}")


@contextmanager
def open_bag(path: Path | str) -> Iterator[Reader]:
    """Open a bag folder, ``.mcap`` or ``.db3`` file; any failure is a ValueError naming it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag not found: {path}")
    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError as exc:  # e.g. a folder without metadata.yaml
        raise ValueError(f"{path}: not a ROS 2 bag: {exc}") from None
    except Exception as exc:  # rosbags raises ReaderError, struct.error, KeyError, ...
        raise _bad_bag(path, exc) from exc
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception:  # closing a reader that failed mid-read must not mask the error
            pass


def iter_messages(reader: Reader, topics: Iterable[str] | None = None,
                  start: int | None = None, stop: int | None = None,
                  ) -> Iterator[tuple[Connection, int, bytes]]:
    """(connection, log time ns, raw CDR) in time order; read errors become ValueErrors."""
    wanted = set(topics) if topics is not None else None
    conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
    if wanted is not None and not conns:
        return
    try:
        yield from reader.messages(connections=conns, start=start, stop=stop)
    except Exception as exc:
        raise _bad_bag(str(reader.path), exc) from exc


def deserialize(raw: bytes, msgtype: str, path: Path | str = "bag") -> Any:
    """A rosbags message from CDR bytes; a malformed payload is a ValueError naming the bag."""
    try:
        return TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as exc:
        raise ValueError(f"{path}: cannot decode a {msgtype} message (corrupt bag?): "
                         f"{type(exc).__name__}: {exc}") from exc


def bag_summary(path: Path | str) -> dict[str, tuple[str, int, bool]]:
    """Topic → (type, message count, latched), from the bag's index."""
    with open_bag(path) as reader:
        return {c.topic: (c.msgtype, c.msgcount, is_latched(c)) for c in reader.connections}


def read_cpf_trajectory(bag: Path | str, floor_z: float | None = None,
                        max_rate_hz: float = 45.0) -> CpfTrajectory:
    """The CPF trajectory of a bag, at about 30 Hz, with its floor height.

    Poses come from ``/aria/cpf_pose``, else from ``/aria/device_pose`` composed with the
    ``aria_device`` → ``aria_cpf`` transform on ``/tf_static``; stamps are the header stamps. The
    floor comes from ``/aria/floor_height`` unless ``floor_z`` is given. Faster streams (a
    full-rate bag) are subsampled with the reference's stride rule (``int(fps // 30)``, no
    interpolation) when above ``max_rate_hz``.
    """
    from egoallo_ros.io.aria import cpf_from_device, DeviceTrajectory, stride

    bag = Path(bag)
    cpf: list[tuple[int, np.ndarray]] = []
    device: list[tuple[int, np.ndarray]] = []
    T_device_cpf: np.ndarray | None = None
    floor: float | None = None
    frames: set[str] = set()
    with open_bag(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for topic, want in ((CPF_POSE, rc.POSE_STAMPED), (DEVICE_POSE, rc.POSE_STAMPED),
                            (FLOOR_HEIGHT, rc.FLOAT64), (TF_STATIC, rc.TF_MESSAGE)):
            if topic in types and types[topic] != want:
                raise ValueError(f"{bag}: {topic} is {types[topic]}, expected {want}")
        source = CPF_POSE if CPF_POSE in types else DEVICE_POSE
        if source not in types:
            raise ValueError(f"{bag}: no {CPF_POSE} or {DEVICE_POSE} topic "
                             f"(has {sorted(types)})")
        for conn, _, raw in iter_messages(reader, [source, FLOOR_HEIGHT, TF_STATIC]):
            msg = deserialize(raw, conn.msgtype, bag)
            if conn.topic == source:
                frames.add(msg.header.frame_id)
                (cpf if source == CPF_POSE else device).append(
                    (rc.stamp_ns(msg.header.stamp), rc.pose_from_msg(msg.pose)))
            elif conn.topic == FLOOR_HEIGHT:
                floor = float(msg.data)
            else:
                for t in msg.transforms:
                    if (t.header.frame_id, t.child_frame_id) == (DEVICE_FRAME, CPF_FRAME):
                        T_device_cpf = rc.transform_from_msg(t.transform)
    poses = cpf if source == CPF_POSE else device
    if not poses:
        raise ValueError(f"{bag}: {source} has no messages")
    if len(frames) > 1:
        raise ValueError(f"{bag}: {source} mixes frames {sorted(frames)}")
    if floor_z is None:
        if floor is None:
            raise ValueError(f"{bag}: no {FLOOR_HEIGHT} message; pass floor_z explicitly")
        floor_z = floor
    try:
        stamps = np.array([s for s, _ in poses], dtype=np.int64)
        Ts = np.stack([p for _, p in poses])
        Ts[:, :4] /= np.linalg.norm(Ts[:, :4], axis=1, keepdims=True)
        validate_timestamps(stamps)
        span_s = (int(stamps[-1]) - int(stamps[0])) * 1e-9
        if len(stamps) > 1 and (len(stamps) - 1) / span_s > max_rate_hz:  # mean rate, not `fps`
            step = stride(stamps, 30.0)
            stamps, Ts = stamps[::step], Ts[::step]
        if source == CPF_POSE:
            return CpfTrajectory(stamps, Ts, floor_z)
        if T_device_cpf is None:
            raise ValueError(f"no {DEVICE_FRAME} -> {CPF_FRAME} transform on {TF_STATIC}")
        return cpf_from_device(DeviceTrajectory(stamps, Ts), T_device_cpf, floor_z)
    except ValueError as exc:
        raise ValueError(f"{bag}: {exc}") from None


def read_wrist_palm(bag: Path | str) -> WristPalmSamples | None:
    """The MPS wrist/palm rows of an Aria bag (`MPS_WRIST_PALM`), or None if it has none."""
    rows = []
    with open_bag(bag) as reader:
        for conn, _, raw in iter_messages(reader, [MPS_WRIST_PALM]):
            try:
                rows.append(rc.wrist_palm_from_array(deserialize(raw, conn.msgtype, bag).data))
            except ValueError:
                continue
    if not rows:
        return None
    stamps, confidence, wrist, palm, normal = zip(*rows)
    return WristPalmSamples(np.array(stamps, dtype=np.int64), np.stack(confidence),
                            np.stack(wrist), np.stack(palm), np.stack(normal))


def read_T_device_cpf(bag: Path | str) -> np.ndarray | None:
    """T_device_cpf (7,) from an Aria bag's /tf_static, or None if it has none."""
    from egoallo_ros.io.tf_tree import StaticTfTree

    tree = StaticTfTree()
    with open_bag(bag) as reader:
        for conn, _, raw in iter_messages(reader, [TF_STATIC]):
            tree.add_transforms(deserialize(raw, conn.msgtype, bag).transforms)
    return tree.lookup(DEVICE_FRAME, CPF_FRAME)
