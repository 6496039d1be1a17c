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

"""The image node's input over real DDS: lost images, implausible CameraInfo, large images.

Lost images are counted from the stamps per camera stream (`GapCounter`, as the pose node
counts poses): real JPEGs are published with stamps left out, on two interleaved streams, with
a pause and a clock stepping back. CameraInfo messages that are no plausible pinhole (1e39,
NaN, zero sizes, …) are dropped and counted by cause, logged once per cause. Large images
(~1 MB JPEGs) come from a separate process, so they cross Fast DDS' shared-memory transport
(in-process publishers are delivered intra-process, whatever the size): with the project's
loopback profile they arrive; with Fast DDS' default 512 KiB segment some are lost, and then
exactly those are counted.
"""

from __future__ import annotations

from itertools import chain, zip_longest
import math
import os
from pathlib import Path
import re
import subprocess
import sys
import time
from typing import Any, Callable

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
import numpy as np  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage  # noqa: E402
from test_nodes import (  # noqa: E402
    _rgb_publishers,
    BASE_NS,
    diag_values,
    Graph,
    graph,
    wait_for,
)

from egoallo_ros.io.camera import (  # noqa: E402
    pinhole_problem,
    PINHOLE_PROBLEMS,
    PinholeCamera,
)
from egoallo_ros.nodes import dds_env  # noqa: E402
from egoallo_ros.nodes.common import best_effort_qos, ns_to_stamp, stamp_to_ns  # noqa: E402
from egoallo_ros.nodes.image_node import HandObservation, ImageNode  # noqa: E402

__all__ = ["graph"]  # the fixture, shared with test_nodes

GOOD_K = [50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0]  # a 64 × 48 camera


def _grey_jpeg() -> bytes:
    import cv2

    return cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))[1].tobytes()


def _publish(pub: Any, frames: list[tuple[str, int]], data: bytes,
             received: Callable[[], int]) -> None:
    """One JPEG per (frame_id, stamp ns), in order, each once `received()` counted the last.

    Why: the node's sensor-data subscription keeps 5 samples, so a burst that meets a busy
    executor loses images for real, which these tests must not mistake for the stamps they
    leave out.
    """
    for i, (frame_id, stamp) in enumerate(frames):
        before = received()
        msg = CompressedImage(format="jpeg", data=data)
        msg.header.stamp = ns_to_stamp(stamp)
        msg.header.frame_id = frame_id
        pub.publish(msg)
        wait_for(lambda: received() > before, 10, f"image {i} of {len(frames)}")


def test_image_node_counts_images_lost_per_camera_stream(graph: Graph) -> None:
    """Stamps left out of real images are counted per stream; a pause or a loop is no loss.

    Two cameras share the topic (30 and 10 Hz, interleaved: one stream's steps would be
    nonsense across both); the periods are learned. A second node declares `image_rate_hz`
    for a stream whose very first step already spans a lost image, which a learned period
    would take as the stream's period.
    """
    def detector(rgb: np.ndarray, K: np.ndarray) -> list[HandObservation]:
        return []

    node = graph.add(ImageNode(context=graph.context, detector=detector, parameter_overrides=[
        Parameter("diagnostics_period_s", value=0.2)]))
    rated = graph.add(ImageNode(context=graph.context, node_name="egoallo_image_rated",
                                detector=detector, parameter_overrides=[
                                    Parameter("image_topic", value="/cam_rated/compressed"),
                                    Parameter("image_rate_hz", value=15.0)]))
    diags = graph.collect(DiagnosticArray, "/diagnostics")
    img_pub, _ = _rgb_publishers(graph, 50)
    rated_pub = graph.probe.create_publisher(CompressedImage, "/cam_rated/compressed",
                                             best_effort_qos(50))
    wait_for(lambda: rated_pub.get_subscription_count(), 10, "the rated node's subscription")

    period_a, period_b = round(1e9 / 30), round(1e9 / 10)
    lost_a, lost_b = [{10}, {20, 21}, {40, 41, 42}], [{7}]
    cam_a = [BASE_NS + k * period_a for k in range(60) if not any(k in g for g in lost_a)]
    cam_a += [cam_a[-1] + 5_000_000_000 + k * period_a for k in range(5)]  # a 5 s pause
    cam_a += [BASE_NS + k * period_a for k in range(5)]  # the clock steps back (a loop)
    cam_b = [BASE_NS + 5_000_000 + k * period_b for k in range(20)
             if not any(k in g for g in lost_b)]
    frames = [f for f in chain.from_iterable(zip_longest(
        [("cam_a", s) for s in cam_a], [("cam_b", s) for s in cam_b])) if f is not None]
    lost_rated = [{1}, {5}, {10, 11}]
    period_r = round(1e9 / 15)
    rated_frames = [("cam", BASE_NS + k * period_r) for k in range(20)
                    if not any(k in g for g in lost_rated)]

    jpeg = _grey_jpeg()
    _publish(img_pub, frames, jpeg, lambda: node.counts["received"])
    _publish(rated_pub, rated_frames, jpeg, lambda: rated.counts["received"])
    wait_for(lambda: node.counts["received"] == len(frames)
             and rated.counts["received"] == len(rated_frames), 10, "every image")
    lost = lost_a + lost_b
    assert node.counts["input_gaps"] == len(lost), node.counts
    assert node.counts["input_missing"] == sum(len(g) for g in lost), node.counts
    assert rated.counts["input_gaps"] == len(lost_rated), rated.counts
    assert rated.counts["input_missing"] == sum(len(g) for g in lost_rated), rated.counts

    def published() -> list[dict[str, str]]:
        return [v for v in diag_values(diags, "egoallo_image: hands")
                if v["received"] == str(len(frames))]

    wait_for(lambda: published(), 5, "the counts on /diagnostics")
    status = published()[-1]
    assert status["input_gaps"] == str(len(lost))
    assert status["input_missing"] == str(sum(len(g) for g in lost))


def test_a_stalled_replay_reader_keeps_every_image_live_the_newest(graph: Graph) -> None:
    """Images that arrive while nobody takes them wait in DDS as deep as the node's mailbox.

    Two image nodes on one topic, not spun while 20 images are published (the stall a loaded
    machine's executor makes): the replay one (`image_queue` 64) then gets all 20 in order;
    the live one (one slot, the sensor-data profile) the 5 newest.
    """
    class Recording(ImageNode):
        """The image node, noting each image's stamp as its subscription takes it."""

        def __init__(self, **kwargs: Any) -> None:
            self.stamps: list[int] = []
            super().__init__(**kwargs)

        def _on_image(self, msg: CompressedImage) -> None:  # type: ignore[override]
            self.stamps.append(stamp_to_ns(msg.header.stamp))
            super()._on_image(msg)

    nodes = {name: Recording(context=graph.context, node_name=f"egoallo_image_{name}",
                             detector=lambda rgb, K: [], parameter_overrides=[
                                 Parameter("image_queue", value=queue),
                                 Parameter("image_rate_hz", value=10.0)])
             for name, queue in (("replay", 64), ("live", 1))}
    for node in nodes.values():
        node._K = np.array(GOOD_K).reshape(3, 3)
    pub = graph.probe.create_publisher(CompressedImage, "/aria/camera_rgb/image/compressed",
                                       best_effort_qos(50))
    wait_for(lambda: pub.get_subscription_count() == 2, 10, "both subscriptions")
    jpeg = _grey_jpeg()
    sent = [BASE_NS + k * 100_000_000 for k in range(20)]
    for stamp in sent:
        msg = CompressedImage(format="jpeg", data=jpeg)
        msg.header.stamp = ns_to_stamp(stamp)
        msg.header.frame_id = "camera_rgb_optical"
        pub.publish(msg)
    time.sleep(0.5)
    for node in nodes.values():
        graph.add(node)
    replay, live = nodes["replay"], nodes["live"]
    wait_for(lambda: len(replay.stamps) == len(sent) and len(live.stamps) == 5, 10,
             "the images kept through the stall")
    time.sleep(0.3)
    assert replay.stamps == sent and live.stamps == sent[-5:], (replay.stamps, live.stamps)
    wait_for(lambda: replay.counts["processed"] == len(sent), 10, "the replay's detections")


def _k(**entries: float) -> list[float]:
    """GOOD_K with some entries replaced (fx, fy, cx, cy, s, k22)."""
    index = {"fx": 0, "s": 1, "cx": 2, "fy": 4, "cy": 5, "k22": 8}
    k = list(GOOD_K)
    for name, value in entries.items():
        k[index[name]] = value
    return k


#: (cause, k, (width, height)) of CameraInfos that are no plausible 64 × 48 pinhole.
_BAD_INFOS = [
    ("non_finite", _k(fx=math.nan), (64, 48)),
    ("non_finite", _k(cy=math.inf), (64, 48)),
    ("focal", _k(fx=1e39), (64, 48)),  # finite in float64, inf in float32
    ("focal", [0.0] * 9, (64, 48)),  # an uncalibrated camera's all-zero K
    ("focal", _k(fy=-50.0), (64, 48)),
    ("size", GOOD_K, (0, 48)),
    ("principal_point", _k(cx=1e39), (64, 48)),
    ("principal_point", _k(cy=-100.0), (64, 48)),
    ("not_pinhole", _k(k22=0.5), (64, 48)),
    ("not_pinhole", _k(s=1e3), (64, 48)),
]


def test_pinhole_problem_names_each_cause() -> None:
    """Each implausible pinhole is refused with its cause; a real camera passes (the CLI too)."""
    assert pinhole_problem(np.reshape(GOOD_K, (3, 3)), 64, 48) is None
    assert pinhole_problem(PinholeCamera.linear().K, 1408, 1408) is None
    for cause, k, (w, h) in _BAD_INFOS:
        problem = pinhole_problem(np.reshape(k, (3, 3)), w, h)
        assert problem is not None and problem[0] == cause, (cause, k, problem)
        with pytest.raises(ValueError, match="invalid pinhole camera"):  # detect-hands' path
            PinholeCamera.from_camera_info(CameraInfo(width=w, height=h, k=k))
    assert {cause for cause, _, _ in _BAD_INFOS} == set(PINHOLE_PROBLEMS)


def test_image_node_drops_implausible_camera_info(
        graph: Graph, capfd: pytest.CaptureFixture[str]) -> None:
    """Bad CameraInfo over DDS: counted by cause, one log line per cause, never used."""
    seen_K: list[np.ndarray] = []

    def detector(rgb: np.ndarray, K: np.ndarray) -> list[HandObservation]:
        seen_K.append(K.copy())
        return []

    node = graph.add(ImageNode(context=graph.context, detector=detector, parameter_overrides=[
        Parameter("diagnostics_period_s", value=0.2)]))
    diags = graph.collect(DiagnosticArray, "/diagnostics")
    img_pub, info_pub = _rgb_publishers(graph, 10)

    def rejected() -> int:
        return sum(node.counts[f"dropped_camera_info_{why}"] for why in PINHOLE_PROBLEMS)

    def send_info(k: list[float], width: int, height: int) -> None:
        info = CameraInfo(width=width, height=height, k=k)
        n = rejected()
        # Once: one sample in flight cannot overflow the node's history, while a resend after
        # a stalled reader would be counted twice.
        info_pub.publish(info)
        wait_for(lambda: rejected() > n, 20.0, f"CameraInfo {k} {width}x{height} to be counted")

    for _, k, (w, h) in _BAD_INFOS:
        send_info(k, w, h)
    for cause in PINHOLE_PROBLEMS:
        want = sum(1 for c, _, _ in _BAD_INFOS if c == cause)
        assert node.counts[f"dropped_camera_info_{cause}"] == want, (cause, node.counts)
    assert node._K is None
    wait_for(lambda: any(v["_message"] == f"waiting for a valid CameraInfo ({len(_BAD_INFOS)} "
                         "rejected)" for v in diag_values(diags, "egoallo_image: hands")),
             5, "the rejections on /diagnostics")

    good = CameraInfo(width=64, height=48, k=GOOD_K)
    wait_for(lambda: info_pub.publish(good) or node._K is not None, 5, "the good CameraInfo")
    send_info(_k(fx=1e39), 64, 48)  # a bad one later: counted, the good K stays
    wait_for(lambda: img_pub.publish(CompressedImage(format="jpeg", data=_grey_jpeg()))
             or seen_K, 5, "an image through the detector")
    np.testing.assert_array_equal(seen_K[0], np.reshape(GOOD_K, (3, 3)))
    assert node.counts["dropped_camera_info_focal"] == 4

    logged = [ln for ln in capfd.readouterr().err.splitlines() if "dropping CameraInfo" in ln]
    causes = [re.search(r"dropped_camera_info_(\w+)", ln).group(1) for ln in logged]
    assert sorted(causes) == sorted(PINHOLE_PROBLEMS), logged  # once per cause


#: Publishes, from its own process: 3 small images, N large ones, 2 small, at 10 Hz.
_PUBLISHER = r"""
import sys, time
from pathlib import Path
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage

small, large = (Path(p).read_bytes() for p in sys.argv[1:3])
n, topic, base_ns = int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
rclpy.init()
node = rclpy.create_node("large_image_publisher")
pub = node.create_publisher(CompressedImage, topic, qos_profile_sensor_data)
end = time.monotonic() + 30
while not pub.get_subscription_count() and time.monotonic() < end:
    time.sleep(0.05)
time.sleep(0.5)  # the reader matches this writer too
for k, data in enumerate([small] * 3 + [large] * n + [small] * 2):
    msg = CompressedImage(format="jpeg", data=data)
    stamp = base_ns + k * 100_000_000
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    msg.header.frame_id = "camera_rgb_optical"
    pub.publish(msg)
    time.sleep(0.1)
time.sleep(1.0)  # let the last samples be taken
node.destroy_node()
rclpy.shutdown()
"""


@pytest.mark.parametrize("segment", ["project_profile", "fast_dds_default_segment"])
def test_large_images_from_another_process(graph: Graph, tmp_path: Path, segment: str) -> None:
    """~1 MB JPEGs at 10 Hz from another process: all arrive; any DDS loss is counted.

    With the project's profile (4 MiB shared-memory segments) every image arrives and decodes.
    With the same profile less its segment size (Fast DDS' 512 KiB, what the issue saw as
    "images over ~520 KB lost") DDS may lose some: exactly those are `input_missing`. Small
    images lead and trail, so no loss is at an end, and the rate is declared, so no loss
    can enter a learned period.
    """
    import cv2

    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (960, 1280, 3), dtype=np.uint8)
    large = cv2.imencode(".jpg", noise, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    small = cv2.imencode(".jpg", np.full((960, 1280, 3), 128, np.uint8))[1].tobytes()
    assert len(large) >= 1_000_000 and len(small) < 100_000
    (tmp_path / "large.jpg").write_bytes(large)
    (tmp_path / "small.jpg").write_bytes(small)
    env = dict(os.environ)
    if segment == "fast_dds_default_segment":
        text = dds_env.profile_path().read_text()
        default, found = re.subn(r"\s*<segment_size>\d+</segment_size>", "", text)
        assert found == 1  # the project profile sets it
        (tmp_path / "profile.xml").write_text(default)
        for key in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE"):
            env[key] = str(tmp_path / "profile.xml")

    shapes: list[tuple[int, ...]] = []

    def detector(rgb: np.ndarray, K: np.ndarray) -> list[HandObservation]:
        shapes.append(rgb.shape)
        return []

    node = graph.add(ImageNode(context=graph.context, detector=detector, parameter_overrides=[
        Parameter("image_queue", value=64), Parameter("image_rate_hz", value=10.0),
        Parameter("max_gap_s", value=30.0)]))  # no loss in the 2.5 s run is a pause
    _, info_pub = _rgb_publishers(graph, 5)
    info = CameraInfo(width=1280, height=960, k=[600.0, 0, 639.5, 0, 600.0, 479.5, 0, 0, 1])
    wait_for(lambda: info_pub.publish(info) or node._K is not None, 5, "the camera info")
    n = 20
    sent = 3 + n + 2
    proc = subprocess.run([sys.executable, "-c", _PUBLISHER, str(tmp_path / "small.jpg"),
                           str(tmp_path / "large.jpg"), str(n),
                           "/aria/camera_rgb/image/compressed", str(BASE_NS)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    c = node.counts
    wait_for(lambda: not node._waiting and c["processed"] == c["received"], 10,
             "the images to be decoded")
    assert c["received"] >= 5, c  # the small ones
    assert c["input_missing"] == sent - c["received"], c  # every lost image counted
    assert c["decode_errors"] == 0 and len(shapes) == c["received"], c
    if segment == "project_profile":
        # A reader stalled by a loaded machine keeps them too (its DDS history is as deep as
        # the mailbox); the default segment loses a third to two thirds of the large ones.
        assert c["received"] == sent, c
    print(f"{segment}: {c['received']} of {sent} images arrived, "
          f"input_missing = {c['input_missing']}")
