"""ROS 2 bags with rosbags (pure Python): writing, reading, Aria → bag, and offline processing.

Why rosbags and not rclpy here: every bag tool must run without a ROS graph, and rosbags is the
serializer whose output both rosbags and rclpy read back (rclpy's `serialize_message` can append
bytes that rosbags rejects: ros_facts.md). This is the only io module that touches ROS message
types; the message builders are in `egoallo_ros.io.ros_convert`.

Bags are either rosbag2 folders (metadata.yaml + storage file) or, when the path ends in
``.mcap``/``.db3``, one storage file (written to a hidden folder and moved into place on close, so
a crash never leaves a half-written bag under the final name). Latched topics carry a
transient-local offered QoS in the bag (MCAP channel metadata / metadata.yaml), which the player
honours.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
import shutil
import sys
import time
from typing import Any, Callable, Iterable, Iterator, Literal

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

from egoallo_ros.geometry import numpy_se3 as np_se3
from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.trajectory import CpfTrajectory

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
TF = "/tf"
TF_STATIC = "/tf_static"

#: The rectified RGB camera: a linear pinhole 1408×1408, f = 450 px (about 115° FOV).
RECTIFIED_SIZE = 1408
RECTIFIED_FOCAL = 450.0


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


def _bad_bag(path: Path, exc: BaseException) -> ValueError:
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
        raise _bad_bag(Path(reader.path), exc) from exc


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
    from egoallo_ros.io.aria import cpf_from_device, DeviceTrajectory, subsample_stride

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
        traj = DeviceTrajectory(stamps, Ts)
        span_s = (int(stamps[-1]) - int(stamps[0])) * 1e-9
        if len(traj) > 1 and (len(traj) - 1) / span_s > max_rate_hz:  # mean rate, not `fps`
            traj = subsample_stride(traj, 30.0)
        if source == CPF_POSE:
            return CpfTrajectory(traj.timestamps_ns, traj.T_world_device, floor_z)
        if T_device_cpf is None:
            raise ValueError(f"no {DEVICE_FRAME} -> {CPF_FRAME} transform on {TF_STATIC}")
        return cpf_from_device(traj, T_device_cpf, floor_z)
    except ValueError as exc:
        raise ValueError(f"{bag}: {exc}") from None


# --- Aria MPS/VRS → bag ---------------------------------------------------------------------


def find_trajectory_csv(mps: Path | str) -> Path:
    """``closed_loop_trajectory.csv`` in an MPS folder, its ``trajectory/``/``slam/``, or below."""
    mps = Path(mps)
    if mps.is_file():
        return mps
    name = "closed_loop_trajectory.csv"
    for cand in (mps / name, mps / "trajectory" / name, mps / "slam" / name):
        if cand.is_file():
            return cand
    found = sorted(mps.rglob("closed_loop_trajectory.csv")) if mps.is_dir() else []
    if len(found) != 1:
        raise FileNotFoundError(f"expected one closed_loop_trajectory.csv under {mps}, "
                                f"found {len(found)}")
    return found[0]


@dataclass
class AriaBagReport:
    """What aria-to-bag wrote (for the CLI and tests)."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)
    floor_z: float = 0.0
    image_offset_ns: int | None = None
    start_ns: int = 0
    end_ns: int = 0


def _rgb_frames(vrs: Path, quality: int) -> tuple[list[tuple[int, bytes]], Any, Any]:
    """Undistorted JPEG RGB frames (VRS capture stamps), the source and the pinhole camera."""
    import cv2
    from projectaria_tools.core import calibration, data_provider

    provider = data_provider.create_vrs_data_provider(str(vrs))
    if provider is None:
        raise ValueError(f"{vrs}: cannot open as an Aria VRS recording")
    src = provider.get_device_calibration().get_camera_calib("camera-rgb")
    dst = calibration.get_linear_camera_calibration(
        RECTIFIED_SIZE, RECTIFIED_SIZE, RECTIFIED_FOCAL, "camera-rgb",
        src.get_transform_device_camera())
    sid = provider.get_stream_id_from_label("camera-rgb")
    frames = []
    for i in range(provider.get_num_data(sid)):
        image, record = provider.get_image_data_by_index(sid, i)
        rect = calibration.distort_by_calibration(image.to_numpy_array(), dst, src)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rect, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ValueError(f"{vrs}: JPEG encoding of RGB frame {i} failed")
        frames.append((int(record.capture_timestamp_ns), jpeg.tobytes()))
    return frames, src, dst


def aria_to_bag(mps: Path | str, out: Path | str, vrs: Path | str | None = None,
                storage: str | None = None, rate: Literal["30", "full"] = "30",
                max_seconds: float | None = None, jpeg_quality: int = 80,
                progress: bool = True, overwrite: bool = False,
                floor_seed: int = 0) -> AriaBagReport:
    """Write an Aria MPS trajectory (+ VRS calibration and RGB frames) as a ROS 2 bag.

    Device time is kept as the stamp of every message. ``rate="30"`` subsamples the ~1 kHz
    closed-loop poses like the reference (every ``int(fps // 30)``-th pose); ``"full"`` keeps
    all. ``max_seconds`` crops from the first pose. Latched topics (``/tf_static``, floor height,
    points, calibration) are written once at the first stamp.

    The VRS (factory calibration) gives ``T_device_cpf``, ``T_device_camera`` and the RGB camera.
    Its frames may come from another recording (as in the Aria sample): their device stamps are
    then shifted by one constant so the first frame lands on the first pose, their spacing is
    kept, frames past the last pose are dropped, and the shift is recorded in
    ``/aria/calibration`` (``rgb_time_mapping``). Without a VRS only the device poses, floor,
    points and ``/tf`` are written (no CPF is known).
    """
    from tqdm import tqdm

    from egoallo_ros.io import aria
    from egoallo_ros.io.floor import (
        filter_points_from_confidence,
        find_points_file,
        fit_floor,
        read_points,
    )

    csv = find_trajectory_csv(mps)
    traj = aria.read_closed_loop_trajectory(csv)
    t_first = int(traj.timestamps_ns[0])
    if max_seconds is not None:
        if max_seconds <= 0:
            raise ValueError(f"max_seconds must be positive, got {max_seconds}")
        keep = traj.timestamps_ns <= t_first + int(round(max_seconds * 1e9))
        traj = aria.DeviceTrajectory(traj.timestamps_ns[keep], traj.T_world_device[keep])
    if len(traj) < 2:
        raise ValueError(f"{csv}: fewer than 2 poses in the first {max_seconds} s")
    if rate == "30":
        traj = aria.subsample_stride(traj, 30.0)
    elif rate != "full":
        raise ValueError(f"rate must be '30' or 'full', got {rate!r}")
    t0, t_end = int(traj.timestamps_ns[0]), int(traj.timestamps_ns[-1])

    points = read_points(find_points_file(csv.parent))
    fit = fit_floor(points, seed=floor_seed)
    shown = filter_points_from_confidence(points, *fit.thresholds)

    calib_info: dict[str, Any] = {
        "source_mps_trajectory": str(csv.name),
        "floor": {"floor_z": fit.floor_z, "thresholds": list(fit.thresholds),
                  "num_points": fit.num_points, "noise_retries": fit.noise_retries,
                  "fallback_to_less_filtered": fit.fallback, "seed": floor_seed},
        "frames": {"world": WORLD_FRAME, "device": DEVICE_FRAME, "cpf": CPF_FRAME,
                   "rgb": RGB_FRAME},
        "pose_rate": rate,
    }
    T_device_cpf = T_device_cam = None
    images: list[tuple[int, bytes]] = []
    report = AriaBagReport(Path(out), floor_z=fit.floor_z, start_ns=t0, end_ns=t_end)
    if vrs is not None:
        from projectaria_tools.core import calibration as pa_calib

        device_calib = aria.load_device_calibration(vrs)
        T_device_cpf = aria.T_device_cpf_from_calibration(device_calib)
        T_device_cam = aria.T_device_camera_from_calibration(device_calib, "camera-rgb")
        raw_frames, src, dst = _rgb_frames(Path(vrs), jpeg_quality)
        offset = t0 - raw_frames[0][0] if raw_frames else 0
        images = [(s + offset, jpeg) for s, jpeg in raw_frames if s + offset <= t_end]
        report.image_offset_ns = offset
        import json

        calib_info.update({
            "source_vrs": Path(vrs).name,
            "device_calibration": json.loads(pa_calib.device_calibration_to_json_string(
                device_calib)),
            "T_device_cpf_wxyz_xyz": T_device_cpf.tolist(),
            "T_device_camera_rgb_wxyz_xyz": T_device_cam.tolist(),
            "rgb_source_model": str(src.get_model_name()),
            "rgb_rectified": {"model": "pinhole", "width": RECTIFIED_SIZE,
                              "height": RECTIFIED_SIZE, "fx": RECTIFIED_FOCAL,
                              "fy": RECTIFIED_FOCAL,
                              "cx": float(dst.get_principal_point()[0]),
                              "cy": float(dst.get_principal_point()[1])},
            "rgb_time_mapping": {
                "offset_ns": int(offset), "frames_in_vrs": len(raw_frames),
                "frames_written": len(images),
                "note": ("RGB frames are from the VRS recording, which may differ from the MPS "
                         "recording: bag stamp = VRS capture stamp + offset_ns, placing the "
                         "first frame on the first pose; frame spacing kept; frames after the "
                         "last pose dropped. Image content need not match the trajectory.")},
        })
    else:
        print(f"aria-to-bag: no --vrs: no {CPF_POSE}, CPF transform or RGB images written",
              file=sys.stderr)

    # Latched first, then the streams in time order.
    events: list[tuple[int, int, str, Callable[[], Any], bool]] = []
    seq = 0

    def add(stamp: int, topic: str, make: Callable[[], Any], latched: bool = False) -> None:
        nonlocal seq
        events.append((stamp, seq, topic, make, latched))
        seq += 1

    statics = []
    if T_device_cpf is not None:
        statics.append(rc.transform_stamped(t0, DEVICE_FRAME, CPF_FRAME, T_device_cpf))
        statics.append(rc.transform_stamped(t0, DEVICE_FRAME, RGB_FRAME, T_device_cam))
        add(t0, TF_STATIC, lambda: rc.tf_message(statics), True)
    add(t0, FLOOR_HEIGHT, lambda: rc.float64(fit.floor_z), True)
    add(t0, CALIBRATION, lambda: rc.json_string(calib_info), True)
    add(t0, POINTS, lambda: rc.point_cloud2(t0, WORLD_FRAME, shown.positions), True)
    T_cpf = (np_se3.se3_compose(traj.T_world_device, T_device_cpf[None])
             if T_device_cpf is not None else None)
    stream: list[tuple[int, int, str, Callable[[], Any]]] = []
    for i, s in enumerate(traj.timestamps_ns.tolist()):
        T_dev = traj.T_world_device[i]
        stream.append((s, 0, DEVICE_POSE, lambda s=s, T=T_dev: rc.pose_stamped(
            s, WORLD_FRAME, T)))
        stream.append((s, 1, TF, lambda s=s, T=T_dev: rc.tf_message(
            [rc.transform_stamped(s, WORLD_FRAME, DEVICE_FRAME, T)])))
        if T_cpf is not None:
            stream.append((s, 2, CPF_POSE, lambda s=s, T=T_cpf[i]: rc.pose_stamped(
                s, WORLD_FRAME, T)))
    f, c, w = RECTIFIED_FOCAL, (RECTIFIED_SIZE - 1) / 2.0, RECTIFIED_SIZE
    if images:
        c = calib_info["rgb_rectified"]["cx"]
    for s, jpeg in images:
        stream.append((s, 3, RGB_IMAGE, lambda s=s, j=jpeg: rc.compressed_image(s, RGB_FRAME, j)))
        stream.append((s, 4, RGB_INFO, lambda s=s: rc.camera_info(s, RGB_FRAME, w, w, f, f, c, c)))
    stream.sort(key=lambda e: (e[0], e[1]))
    for s, _, topic, make in stream:
        add(s, topic, make)

    with BagWriter(out, storage=storage, overwrite=overwrite) as writer:
        for topic, msgtype, latched in _aria_topic_table(T_device_cpf is not None, bool(images)):
            writer.add_topic(topic, msgtype, latched=latched)
        for stamp, _, topic, make, latched in tqdm(events, desc="aria-to-bag", unit="msg",
                                                   disable=not progress, file=sys.stderr):
            writer.write(topic, stamp, make(), latched=latched)
        report.counts = dict(writer.counts)
    return report


def _aria_topic_table(with_cpf: bool, with_images: bool) -> list[tuple[str, str, bool]]:
    """(topic, type, latched) of an Aria bag, in registration order."""
    table = [(DEVICE_POSE, rc.POSE_STAMPED, False), (TF, rc.TF_MESSAGE, False),
             (FLOOR_HEIGHT, rc.FLOAT64, True), (POINTS, rc.POINT_CLOUD2, True),
             (CALIBRATION, rc.STRING, True)]
    if with_cpf:
        table += [(CPF_POSE, rc.POSE_STAMPED, False), (TF_STATIC, rc.TF_MESSAGE, True)]
    if with_images:
        table += [(RGB_IMAGE, rc.COMPRESSED_IMAGE, False), (RGB_INFO, rc.CAMERA_INFO, False)]
    return table


# --- offline processing ---------------------------------------------------------------------


@dataclass
class ProcessReport:
    """What process-bag wrote."""

    path: Path
    counts: dict[str, int]
    frames: int
    windows: int
    seconds: float


def estimate_frames(traj: CpfTrajectory, steps: int = 10, seed: int = 0,
                    denoiser: Any = None, body_model: Any = None, window: int = 128,
                    hop: int = 16, progress: bool = False,
                    ) -> tuple[list[Any], list[tuple[int, float, int]]]:
    """Stream a CPF trajectory through `StreamingEstimator` exactly as the node would.

    Returns the frames and, per window, (stamp of its last pose, seconds, buffer fill). The
    frames left after the last full hop are flushed with one final window, so every pose but
    the first (which only anchors the first relative motion) gets an estimate.
    """
    from tqdm import tqdm

    from egoallo_ros.pipeline.stream import StreamConfig, StreamingEstimator

    est = StreamingEstimator(denoiser=denoiser, body_model=body_model,
                             config=StreamConfig(window=window, hop=hop, steps=steps, seed=seed))
    est.set_floor_z(traj.floor_z)
    frames: list[Any] = []
    windows: list[tuple[int, float, int]] = []
    pending = 0

    def run(stamp: int) -> None:
        t = time.perf_counter()
        out = est.run_window()
        windows.append((stamp, time.perf_counter() - t, est.buffer_fill))
        frames.extend(out)

    for s, T in tqdm(zip(traj.timestamps_ns.tolist(), traj.T_world_cpf), total=len(traj),
                     desc="process-bag", unit="pose", disable=not progress, file=sys.stderr):
        est.push(s, T)
        pending += 1
        if est.ready():
            run(s)
            pending = 0
    last = int(traj.timestamps_ns[-1])
    if pending and est.buffer_fill >= 2 and (not frames or frames[-1].timestamp_ns < last):
        run(last)
    return frames, windows


def process_bag(inp: Path | str, out: Path | str, steps: int = 10, seed: int = 0,
                denoiser: Any = None, body_model: Any = None, window: int = 128,
                hop: int = 16, names: rc.OutputNames = rc.OutputNames(),
                progress: bool = True, overwrite: bool = False) -> ProcessReport:
    """Run the estimator on a bag's CPF poses without DDS and write inputs + outputs to MCAP.

    Deterministic for a given seed (the sampler's generator is seeded; no wall clock reaches the
    estimates): only ``/diagnostics`` carries measured seconds per window. Outputs are stamped
    with their input pose's stamp and merged with the copied-through inputs in time order.
    """
    import heapq

    inp, out = Path(inp), Path(out)
    t_start = time.perf_counter()
    traj = read_cpf_trajectory(inp)
    frames, windows = estimate_frames(traj, steps=steps, seed=seed, denoiser=denoiser,
                                      body_model=body_model, window=window, hop=hop,
                                      progress=progress)
    outputs: list[tuple[int, int, str, Any]] = []
    latch = rc.ShapeLatch()
    for k, fr in enumerate(frames):
        for j, (topic, msg) in enumerate(rc.frame_messages(fr, names, shape=latch(fr.betas))):
            outputs.append((int(fr.timestamp_ns), k * 100 + j, topic, msg))
    for w, (stamp, secs, fill) in enumerate(windows):
        outputs.append((stamp, 10**9 + w, "/diagnostics", rc.diagnostics(
            stamp, "egoallo_estimator: windows", names.body_id, 0, "ok",
            [("window_index", w + 1), ("seconds_per_window", secs), ("buffer_fill", fill),
             ("steps", steps), ("seed", seed), ("source", "process-bag")])))
    outputs.sort(key=lambda e: (e[0], e[1]))
    latched_out = names.latched()
    topic_types = names.topics()
    with open_bag(inp) as reader, BagWriter(out, storage="mcap", overwrite=overwrite) as writer:
        in_conns = {}
        for c in reader.connections:
            if c.topic in topic_types and topic_types[c.topic] != c.msgtype:
                raise ValueError(f"{inp}: input topic {c.topic} is {c.msgtype}, but the "
                                 f"estimator writes {topic_types[c.topic]} there")
            in_conns[c.id] = writer.add_topic(
                c.topic, c.msgtype, qos=list(c.ext.offered_qos_profiles) or [STREAM_QOS],
                msgdef=c.msgdef.data or None, digest=c.digest or None)
        for topic, msgtype in topic_types.items():
            writer.add_topic(topic, msgtype, latched=topic in latched_out)

        def inputs() -> Iterator[tuple[int, int, int, Any]]:
            for n, (conn, stamp, raw) in enumerate(iter_messages(reader)):
                yield stamp, 0, n, (conn, raw)

        def outs() -> Iterator[tuple[int, int, int, Any]]:
            for stamp, order, topic, msg in outputs:
                yield stamp, 1, order, (topic, msg)

        for stamp, kind, _, item in heapq.merge(inputs(), outs(), key=lambda e: e[:3]):
            if kind == 0:
                conn, raw = item
                writer.write_raw(in_conns[conn.id], stamp, raw)
            else:
                topic, msg = item
                writer.write(topic, stamp, msg, latched=topic in latched_out)
        counts = dict(writer.counts)
    return ProcessReport(out, counts, len(frames), len(windows), time.perf_counter() - t_start)
