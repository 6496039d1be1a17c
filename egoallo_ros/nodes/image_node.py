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

"""Image node: RGB frames in, per-side 3D hand observations out (PoseArray + markers).

Why it drops frames: hand detection is slower than the camera. The subscription (best effort,
which matches any publisher) only parks the frame in a mailbox of `image_queue` slots and
triggers a guard condition;
its callback, the worker, in its own MutuallyExclusiveCallbackGroup, takes them in order
(nothing polls: an idle node wakes only for /diagnostics). A frame that arrives with the
mailbox full pushes out the oldest waiting one, counted as `dropped_busy`: with the default one
slot the node always works on the newest image and never builds a backlog (live); a replay
gives it room for every frame, and its frames then also wait for the first CameraInfo rather
than being skipped (`skipped_no_camera_info`), so a recording's detections do not depend on
the machine's load. The subscription's own DDS history is as deep (at least the sensor-data
profile's 5): a reader its executor leaves alone for a few seconds on a loaded machine would
otherwise keep only the 5 newest samples, and a replay would lose images before the mailbox
saw them.

The detector is a constructor argument (`HandDetector`), so the node has no hard dependency on
the hands extra: with `detector=None` it tries `egoallo_ros.hands.detector.make_detector()`;
if that is missing (the hands extra, `pip install egoallo_ros[hands]`, is not installed) the
node still runs, says so once, counts frames as `skipped_no_detector` and publishes nothing.

Images lost before the node saw them (DDS drops best-effort samples: a burst, a reader that fell
behind, an image larger than the publisher's shared-memory segment) are counted from the
stamps, as the pose node counts poses (`GapCounter`), per camera stream (the header's
frame_id, up to 16 streams): a step longer than 1.5 nominal periods and no longer than
`max_gap_s` is a gap of `round(step / period) − 1` missing images (`input_gaps`,
`input_missing` on /diagnostics). The period is `image_rate_hz`'s where it is declared, else
the median of the stream's recent steps; a longer step is a pause or a restart, no loss.

A CameraInfo that is no plausible pinhole (non-finite or beyond float32, a size of zero, a
focal length or principal point that fits no camera: `io.camera.pinhole_problem`) is dropped
and counted by cause (`dropped_camera_info_<cause>`), logged once per cause; the last good one
stays in use.

Outputs, in the image's (optical) frame, stamped with the image stamp:
`egoallo/hands/left` and `egoallo/hands/right` (geometry_msgs/PoseArray: the 21 keypoints in MANO
order, the wrist orientation and the fitted hand joint rotations; the layout is in
`egoallo_ros.nodes.hand_msgs`, which the estimator reads them with) and `egoallo/hands/markers`
(MarkerArray).
"""

from __future__ import annotations

from collections import deque, OrderedDict
import io
import threading
import time
from typing import Any, Callable, Sequence

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point, PoseArray
import numpy as np
import PIL.Image
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from egoallo_ros.hands.detector import HandObservation, make_detector
from egoallo_ros.hands.fitting import MANO_BONES
from egoallo_ros.io.camera import pinhole_problem, PINHOLE_PROBLEMS
from egoallo_ros.nodes.common import (
    best_effort_qos,
    BURST_QOS,
    declare,
    DEFAULT_QOS,
    diagnostic_array,
    diagnostic_status,
    LiveParameters,
    reject,
    spin_alone,
    stamp_to_ns,
)
from egoallo_ros.nodes.hand_msgs import hand_to_pose_array
from egoallo_ros.pipeline.stream import GapCounter

SIDES = ("left", "right")
_CHANNELS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True),
             "mono8": (1, False)}
#: Camera streams (frame ids) whose stamps are followed for lost images; beyond, the one
#: unseen longest is forgotten (a hostile publisher cannot grow the node without bound).
_MAX_STREAMS = 16


def image_qos(image_queue: int) -> QoSProfile:
    """Camera input: best effort (matches any publisher), as deep as the mailbox, at least 5.

    Live (one slot) that is the sensor-data profile; a replay's deep mailbox gets a DDS
    history as deep, so an executor stall does not lose the images it would have queued.
    """
    return best_effort_qos(max(qos_profile_sensor_data.depth, image_queue))


#: detector(rgb (H, W, 3) uint8, K (3, 3) pinhole intrinsics) -> hands found in the image.
HandDetector = Callable[[np.ndarray, np.ndarray], Sequence[HandObservation]]


def load_default_detector() -> tuple[HandDetector | None, str]:
    """The hands extra's detector, or None and why not."""
    try:
        return make_detector(), ""
    except ImportError as exc:
        return None, (f"hands extra not installed ({exc}); install it with "
                      "`pip install egoallo_ros[hands]`: no hand observations are published")


def decode_image(msg: Image | CompressedImage, max_pixels: int) -> np.ndarray:
    """RGB uint8 (H, W, 3) from a raw or compressed image; ValueError if unreadable or too big.

    Every failure of the decoders (cv2.error, Pillow's OSError family, numpy's ValueError)
    becomes a ValueError, and a compressed image's size is read from its header before any
    pixel is decoded, so a small file cannot make the node allocate gigabytes.
    """
    data = bytes(msg.data)
    if not data:
        raise ValueError("empty image data")
    if isinstance(msg, CompressedImage):
        try:
            with PIL.Image.open(io.BytesIO(data)) as header:
                width, height = header.size
        except (OSError, ValueError, PIL.Image.DecompressionBombError) as exc:
            raise ValueError(f"cannot read the {msg.format!r} image header: {exc}") from exc
        if width * height > max_pixels:
            raise ValueError(f"{width}x{height} image exceeds max_pixels = {max_pixels}")
        try:
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as exc:
            raise ValueError(f"cannot decode {msg.format!r} image: {exc}") from exc
        if bgr is None:
            raise ValueError(f"cannot decode {msg.format!r} image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if msg.encoding not in _CHANNELS:
        raise ValueError(f"unsupported encoding {msg.encoding!r}")
    if msg.width * msg.height > max_pixels:
        raise ValueError(f"{msg.width}x{msg.height} image exceeds max_pixels = {max_pixels}")
    ch, bgr_order = _CHANNELS[msg.encoding]
    if msg.step < msg.width * ch or len(data) != msg.height * msg.step:
        raise ValueError(f"{msg.width}x{msg.height} {msg.encoding} image with step {msg.step} "
                         f"does not match its {len(data)} bytes")
    row = np.frombuffer(data, np.uint8).reshape(msg.height, msg.step)
    img = row[:, : msg.width * ch].reshape(msg.height, msg.width, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if bgr_order else img)


class ImageNode(Node):
    """Detect hands in camera frames (live: the newest); publish per-side observations."""

    def __init__(self, *, node_name: str = "egoallo_image", detector: HandDetector | None = None,
                 **kwargs: Any) -> None:
        """Declare and check parameters; wire the image/camera-info inputs and outputs."""
        super().__init__(node_name, **kwargs)
        self.image_transport: str = declare(
            self, "image_transport", "compressed",
            "Input type: sensor_msgs/CompressedImage or sensor_msgs/Image.",
            choices=("compressed", "raw"))
        self.image_topic: str = declare(
            self, "image_topic", "/aria/camera_rgb/image/compressed", "RGB image input topic.")
        self.camera_info_topic: str = declare(
            self, "camera_info_topic", "/aria/camera_rgb/camera_info",
            "Pinhole CameraInfo of the (rectified) image.")
        self.min_score: float = declare(self, "min_score", 0.5,
                                        "Hands scoring lower are not published (live).",
                                        float_range=(0.0, 1.0), live=True)
        self.max_pixels: int = declare(
            self, "max_pixels", 16_000_000,
            "Images with more pixels are dropped before decoding (a bound on memory).",
            int_range=(1, 1_000_000_000))
        self.image_queue: int = declare(
            self, "image_queue", 1,
            "Images kept waiting for the detector; one more pushes out the oldest "
            "(dropped_busy). 1: only the newest, no backlog (live); more (a replay): they also "
            "wait for the first CameraInfo, and the subscription's DDS history is as deep.",
            int_range=(1, 100_000))
        self.image_rate_hz: float = declare(
            self, "image_rate_hz", 0.0,
            "Nominal camera rate, Hz, for counting lost images (input_missing); 0: learned "
            "per stream (the median of its recent stamp steps).", float_range=(0.0, 1000.0))
        self.max_gap_s: float = declare(
            self, "max_gap_s", 1.0,
            "A longer image stamp step is a pause or restart of the camera, not lost images.",
            float_range=(0.001, 60.0))
        self.diagnostics_period_s: float = declare(
            self, "diagnostics_period_s", 1.0, "Period of /diagnostics, s.",
            float_range=(0.01, 3600.0))
        for name in ("image_topic", "camera_info_topic"):
            if not getattr(self, name):
                reject(self, name, "", "must not be empty")
        if self.image_rate_hz and self.max_gap_s <= 1.5 / self.image_rate_hz:
            reject(self, "max_gap_s", self.max_gap_s,
                   f"must exceed 1.5 image periods (1.5 / image_rate_hz = "
                   f"{1.5 / self.image_rate_hz:g} s), or no lost image could be counted")
        self.detector_note = ""
        if detector is None:
            detector, self.detector_note = load_default_detector()
            if detector is None:
                self.get_logger().warn(self.detector_note)
        self.detector = detector
        self._lock = threading.Lock()
        #: Images waiting for the worker, oldest first (at most `image_queue`).
        self._waiting: deque[Any] = deque()
        self._K: np.ndarray | None = None
        self.counts = {"received": 0, "processed": 0, "dropped_busy": 0,
                       "skipped_no_detector": 0, "skipped_no_camera_info": 0,
                       "decode_errors": 0, "detector_errors": 0, "left": 0, "right": 0,
                       "input_gaps": 0, "input_missing": 0,
                       **{f"dropped_camera_info_{why}": 0 for why in PINHOLE_PROBLEMS}}
        #: Lost-image counters per camera stream (frame id), the most recently seen last.
        self._loss: OrderedDict[str, GapCounter] = OrderedDict()
        self._proc_s = 0.0
        self._io_group = MutuallyExclusiveCallbackGroup()
        self._worker_group = MutuallyExclusiveCallbackGroup()
        self.hand_pubs = {side: self.create_publisher(PoseArray, f"egoallo/hands/{side}",
                                                      BURST_QOS) for side in SIDES}
        self.marker_pub = self.create_publisher(MarkerArray, "egoallo/hands/markers", BURST_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
        msg_type = CompressedImage if self.image_transport == "compressed" else Image
        self.create_subscription(msg_type, self.image_topic, self._on_image,
                                 image_qos(self.image_queue), callback_group=self._io_group)
        self.create_subscription(CameraInfo, self.camera_info_topic, self._on_info,
                                 qos_profile_sensor_data, callback_group=self._io_group)
        self._wake = self.create_guard_condition(self._work, callback_group=self._worker_group)
        self.create_timer(self.diagnostics_period_s, self.publish_diagnostics,
                          callback_group=self._io_group)
        # min_score is the one live parameter (its range is the whole check; the next image
        # uses the new value).
        self._live = LiveParameters(self, ("min_score",), lambda values: None,
                                    lambda values: setattr(self, "min_score",
                                                           values["min_score"]))

    def _on_info(self, msg: CameraInfo) -> None:
        """Take a plausible pinhole K; drop and count any other (the last good one stays)."""
        K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
        problem = pinhole_problem(K, msg.width, msg.height)
        if problem is not None:
            key = f"dropped_camera_info_{problem[0]}"
            with self._lock:
                self.counts[key] += 1
                first = self.counts[key] == 1
            if first:  # once per cause; then only counted
                self.get_logger().warn(
                    f"dropping CameraInfo on {self.camera_info_topic}: {problem[1]} (counted "
                    f"as {key} on /diagnostics; later ones of this cause only counted)")
            return
        first, self._K = self._K is None, K
        if first and self._waiting:
            self._wake.trigger()  # images queued for it

    def _count_loss(self, header: Any) -> None:
        """Follow the stamps of the image's camera stream; count the images missing in them."""
        loss = self._loss.get(header.frame_id)
        if loss is None:
            period = 1e9 / self.image_rate_hz if self.image_rate_hz else None
            loss = self._loss[header.frame_id] = GapCounter(
                int(round(self.max_gap_s * 1e9)), period_ns=period)
            if len(self._loss) > _MAX_STREAMS:
                self._loss.popitem(last=False)
        self._loss.move_to_end(header.frame_id)
        gaps, missing = loss.gaps, loss.missing
        loss.add(stamp_to_ns(header.stamp))
        self.counts["input_gaps"] += loss.gaps - gaps
        self.counts["input_missing"] += loss.missing - missing

    def _on_image(self, msg: Image | CompressedImage) -> None:
        with self._lock:
            self.counts["received"] += 1
            self._count_loss(msg.header)
            if len(self._waiting) >= self.image_queue:
                self._waiting.popleft()
                self.counts["dropped_busy"] += 1
            self._waiting.append(msg)
        self._wake.trigger()

    def _work(self) -> None:
        """Handle the waiting images, oldest first (queued ones wait for a CameraInfo)."""
        while True:
            with self._lock:
                if not self._waiting or (self._K is None and self.image_queue > 1
                                         and self.detector is not None):
                    return
                msg = self._waiting.popleft()
            self._handle(msg)

    def _handle(self, msg: Image | CompressedImage) -> None:
        if self.detector is None:
            self.counts["skipped_no_detector"] += 1
            return
        K = self._K
        if K is None:
            self.counts["skipped_no_camera_info"] += 1
            self.get_logger().warn(f"no CameraInfo on {self.camera_info_topic} yet",
                                   throttle_duration_sec=5.0)
            return
        t0 = time.monotonic()
        try:
            rgb = decode_image(msg, self.max_pixels)
        except ValueError as exc:
            self.counts["decode_errors"] += 1
            self.get_logger().warn(f"dropping image: {exc}", throttle_duration_sec=5.0)
            return
        try:
            hands = [h for h in self.detector(rgb, K) if h.score >= self.min_score]
        except Exception as exc:  # a detector bug must not take the node down
            self.counts["detector_errors"] += 1
            self.get_logger().error(f"hand detector failed: {exc!r}", throttle_duration_sec=5.0)
            return
        self.counts["processed"] += 1
        markers = []
        for h in hands:
            # The fitted hand's keypoints when there is a fit (they agree with its wrist pose
            # and joint rotations, which the estimator's guidance uses together).
            kp = h.keypoints if h.fit_keypoints is None else h.fit_keypoints
            if h.side not in SIDES or np.shape(kp) != (21, 3):
                continue
            self.counts[h.side] += 1
            self.hand_pubs[h.side].publish(hand_to_pose_array(
                msg.header, kp, h.wrist_quat, h.hand_quats))
            markers += self._markers(msg.header, h.side, kp)
        if markers:
            self.marker_pub.publish(MarkerArray(markers=markers))
        self._proc_s = time.monotonic() - t0

    @staticmethod
    def _markers(header: Any, side: str, keypoints: np.ndarray) -> list[Marker]:
        pts = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in keypoints]
        color = ColorRGBA(r=0.9, g=0.3, b=0.3, a=1.0) if side == "left" else ColorRGBA(
            r=0.3, g=0.9, b=0.3, a=1.0)
        out = []
        for mid, (mtype, points, scale) in enumerate((
                (Marker.SPHERE_LIST, pts, 0.012),
                (Marker.LINE_LIST, [pts[i] for b in MANO_BONES for i in b], 0.005))):
            m = Marker(ns=f"hands/{side}", id=mid, type=mtype, action=Marker.ADD,
                       points=points, color=color)
            m.header = header
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = scale
            m.lifetime.nanosec = 200_000_000  # hands vanish when no longer detected
            out.append(m)
        return out

    def publish_diagnostics(self) -> None:
        """Frame counts (received, processed, dropped, lost), detections, processing time."""
        with self._lock:
            counts = dict(self.counts)
        if self.detector is None:
            level, text = DiagnosticStatus.WARN, self.detector_note
        elif self._K is None:
            rejected = sum(counts[f"dropped_camera_info_{why}"] for why in PINHOLE_PROBLEMS)
            level, text = DiagnosticStatus.WARN, (
                f"waiting for a valid CameraInfo ({rejected} rejected)" if rejected
                else "waiting for CameraInfo")
        else:
            level, text = DiagnosticStatus.OK, "ok"
        status = diagnostic_status(f"{self.get_name()}: hands", self.image_topic, level, text,
                                   [*counts.items(), ("processing_s", self._proc_s)])
        self.diag_pub.publish(diagnostic_array(self, status))


def main(args: list[str] | None = None) -> None:
    """Run the image node alone (console script `image_node`)."""
    spin_alone(ImageNode, lambda: MultiThreadedExecutor(num_threads=2), args)


if __name__ == "__main__":
    main()
