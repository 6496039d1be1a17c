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

"""The demo's replay driver: a bag → pose node → estimator (→ image node) → recorder, over DDS.

Why in one process: launch and ros2cli are not on PyPI (ros_facts.md), and with the nodes in
this process the replay knows exactly when the graph has drained. The nodes still talk only over
DDS topics (loopback only), as under `egoallo_bringup`::

    bag player --/aria/device_pose, /tf_static--> pose node --egoallo/cpf_pose--> estimator
         |                                            |                               |
         +--------------------------------------------+---- every topic ----> recorder (rosbags)

Why two playback phases: the pose node needs `T_device_cpf` (from `/tf_static`) and the
estimator the floor height before the first pose, or the first poses are dropped or sampled
above the wrong floor, and a second run would differ. So the latched topics are played first,
the streams only once both nodes report (on `/diagnostics`) that they hold them; every hop is
reliable. Two runs with one seed then give the same messages. The estimator emits whole hops
while poses arrive and the rest once the stream has been idle for its `idle_flush_s`, so every
CPF pose after the first gets a frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import threading
import time
from typing import Any, Callable

import numpy as np
import rclpy
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.parameter import Parameter

from egoallo_ros.io import bags
from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.demo_data import DEMO_BAG
from egoallo_ros.nodes.bag_player import BagPlayer
from egoallo_ros.nodes.common import stop_spinning
from egoallo_ros.nodes.estimator_node import default_estimator_factory, EstimatorNode
from egoallo_ros.nodes.image_node import ImageNode
from egoallo_ros.nodes.pose_node import PoseNode
from egoallo_ros.nodes.recorder import Recorder

#: The pose node's output as the recorder names it.
CPF_TOPIC = "/egoallo/cpf_pose"
#: Seconds the estimator holds each pose in a replay with hands (`hand_wait_s`): the detector
#: takes the images one at a time (its first detection took 2.9 s on a loaded 2-core machine),
#: and a replay wants every detection in the frames it renders, not low latency: the replay
#: takes about this much longer (less where the estimator is behind the poses anyway).
HAND_WAIT_S = 10.0
#: Images a replay's image node keeps waiting for the detector (`image_queue`): every frame of a
#: recording's few seconds of hands (about 77 MB of 300 KB JPEGs), not only the newest.
IMAGE_QUEUE = 256


# --- the bag ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BagInfo:
    """What the replay needs to know about its input bag (every message checked decodable)."""

    topics: dict[str, tuple[str, int, bool]]  # topic → (type, count, latched)
    start_ns: int
    end_ns: int
    floor_z: float
    pose_topic: str  # what the pose node subscribes to
    cpf_source: str  # the pose node's cpf_source


def check_bag(path: Path | str) -> BagInfo:
    """Read the whole bag once: a truncated or corrupt bag is a ValueError naming it, before DDS.

    Why up front: the player publishes raw bytes; a payload it cannot read would otherwise only
    show up as a deserialization failure inside a subscriber, far from the bag.
    """
    path = Path(path)
    summary = bags.bag_summary(path)
    floor: float | None = None
    first = last = None
    with bags.open_bag(path) as reader:
        for conn, stamp, raw in bags.iter_messages(reader):
            msg = bags.deserialize(raw, conn.msgtype, path)
            first = stamp if first is None else first
            last = stamp
            if conn.topic == bags.FLOOR_HEIGHT:
                floor = float(msg.data)
    if first is None or last is None:
        raise ValueError(f"{path}: the bag holds no messages")
    if floor is None:
        raise ValueError(f"{path}: no {bags.FLOOR_HEIGHT} message (the estimator needs the floor)")
    if bags.DEVICE_POSE in summary and bags.TF_STATIC in summary:
        pose_topic, cpf_source = bags.DEVICE_POSE, "tf_static"
    elif bags.CPF_POSE in summary:
        pose_topic, cpf_source = bags.CPF_POSE, "identity"
    else:
        raise ValueError(f"{path}: needs {bags.DEVICE_POSE} + {bags.TF_STATIC} or {bags.CPF_POSE}"
                         f" (has {sorted(summary)})")
    return BagInfo(summary, int(first), int(last), floor, pose_topic, cpf_source)


# --- the replay ---------------------------------------------------------------------------------


@dataclass
class ReplayResult:
    """What one replay produced: the recorder (every message), the frames, the node counts."""

    recorder: Recorder
    frames: list[Any]
    bag: BagInfo
    checkpoint: str
    cpf_published: int
    pose_drops: dict[str, int]
    estimator_counts: dict[str, int]
    seconds: float
    output_topics: dict[str, str] = field(default_factory=dict)
    #: The image node's counts (received, processed, left, right, ...); empty without hands.
    image_counts: dict[str, int] = field(default_factory=dict)
    #: Stamp of each window's first frame, in publishing order (the estimator node's).
    window_stamps: list[int] = field(default_factory=list)
    #: Messages written per topic into the `record` bag (empty without one).
    recorded: dict[str, int] = field(default_factory=dict)


class _CapturingEstimator:
    """The node's StreamingEstimator, keeping every frame it hands to the node to publish."""

    def __init__(self, inner: Any, sink: list[Any]) -> None:
        self._inner = inner
        self._sink = sink

    def feed(self, timestamp_ns: int, T_world_cpf: np.ndarray, defer: bool = False) -> list[Any]:
        frames = self._inner.feed(timestamp_ns, T_world_cpf, defer)
        self._sink.extend(frames)
        return frames

    def flush(self) -> list[Any]:
        frames = self._inner.flush()
        self._sink.extend(frames)
        return frames

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def _wait(pred: Callable[[], bool], timeout_s: float, what: Callable[[], str]) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"demo replay: timed out after {timeout_s:.0f} s waiting for "
                               f"{what()}")
        time.sleep(0.02)


def run_replay(bag: Path | str = DEMO_BAG, *, record: Path | str | None = None,
               checkpoint: str = "", steps: int = 10, seed: int = 0, window: int = 128,
               hop: int = 16, rate: float = 1.0, body_model: str = "",
               timeout_s: float = 600.0, guidance: str = "off", hands: bool = False,
               mps_hands: bool = False,
               log: Callable[[str], None] = lambda s: None) -> ReplayResult:
    """Play `bag` → pose node → estimator → recorder over DDS, in a context of its own.

    The estimator runs `stream_mode` windowed with the given `window` and `hop` (a replay
    renders a recording; it needs no low latency). `record`: the MCAP bag the recorder logs
    into as messages arrive (`nodes/recorder.py`; closed when the replay ends, its counts in
    `ReplayResult.recorded`), or None. `guidance`: the estimator's (off, post, inner).
    `hands`: also run the image node (MediaPipe on the bag's RGB frames) and let the
    estimator guide with its hands (`use_hands`, each pose held `HAND_WAIT_S` for the
    detector; guidance "off" then means "post"). `mps_hands`: the estimator guides with the
    bag's Aria MPS wrists too (`hand_source` mps, or both with `hands`; the bag must have the
    topic, as aria-to-bag writes it). The DDS environment must already be
    loopback-only (`nodes/dds_env.py`: tools/ros_env.sh, the test conftest, `egoallo demo`).
    Raises ValueError for an unreadable bag, TimeoutError if the graph stalls.
    """
    t_start = time.perf_counter()

    def log_t(text: str) -> None:
        log(f"[{time.perf_counter() - t_start:5.1f} s] {text}")

    info = check_bag(bag)
    if mps_hands and bags.MPS_WRIST_PALM not in info.topics:
        raise ValueError(f"{bag}: no {bags.MPS_WRIST_PALM} topic for the MPS wrists")
    names = rc.OutputNames()
    outputs = names.topics()
    topics = {t: (m, latched) for t, (m, _, latched) in info.topics.items()}
    topics[CPF_TOPIC] = (rc.POSE_STAMPED, False)
    for topic, msgtype in outputs.items():
        if topic in topics and topics[topic][0] != msgtype:
            raise ValueError(f"{bag}: input topic {topic} is {topics[topic][0]}, but the "
                             f"estimator publishes {msgtype} there")
        topics.setdefault(topic, (msgtype, topic in names.latched()))
    if hands:
        for side in ("left", "right"):
            topics[f"/egoallo/hands/{side}"] = ("geometry_msgs/msg/PoseArray", False)
    latched_in = sorted(t for t, (_, _, latched) in info.topics.items() if latched)
    streams_in = sorted(t for t, (_, _, latched) in info.topics.items() if not latched)
    frames: list[Any] = []

    def factory(settings: Any) -> Any:
        return _CapturingEstimator(default_estimator_factory(settings), frames)

    context = rclpy.Context()
    rclpy.init(context=context)
    executors = [SingleThreadedExecutor(context=context), SingleThreadedExecutor(context=context),
                 MultiThreadedExecutor(num_threads=2, context=context)]
    if hands:  # the detector gets threads of its own, so it never holds up the estimator
        executors.append(MultiThreadedExecutor(num_threads=2, context=context))
    nodes: list[Any] = []
    threads: list[threading.Thread] = []
    recorded: dict[str, int] = {}
    opened: list[Recorder] = []  # closed after the executors stop
    try:
        recorder = Recorder(topics, (info.start_ns, info.end_ns), record,
                            shape_topics=frozenset(names.topic(k) for k in rc.SHAPE_KEYS),
                            joint_topic=names.topic("joint_states"), context=context)
        opened.append(recorder)
        nodes.append(recorder)
        pose = PoseNode(context=context, parameter_overrides=[
            Parameter("input_topic", value=info.pose_topic),
            Parameter("cpf_source", value=info.cpf_source),
            Parameter("input_reliability", value="reliable"),
            Parameter("diagnostics_period_s", value=0.2)])
        nodes.append(pose)
        est = EstimatorNode(context=context, estimator_factory=factory, parameter_overrides=[
            Parameter("checkpoint", value=checkpoint), Parameter("body_model", value=body_model),
            Parameter("steps", value=steps), Parameter("seed", value=seed),
            Parameter("stream_mode", value="windowed"),  # a replay takes its window and hop
            Parameter("window", value=window), Parameter("hop", value=hop),
            Parameter("diagnostics_period_s", value=0.2),
            Parameter("back_pressure", value=False),  # same windows in every run, any load
            # and the same network: "auto" could swap to ONNX Runtime mid-replay.
            Parameter("backend", value="eager"),
            Parameter("guidance", value="post" if (hands or mps_hands) and guidance == "off"
                      else guidance),
            Parameter("use_hands", value=hands or mps_hands),
            Parameter("hand_wait_s", value=HAND_WAIT_S if hands else 0.0),
            Parameter("hand_source", value=("both" if hands else "mps") if mps_hands
                      else "images")])
        nodes.append(est)
        image = None
        if hands:
            image = ImageNode(context=context, parameter_overrides=[
                Parameter("image_queue", value=IMAGE_QUEUE)])
            if image.detector is None:
                raise ValueError(f"hands requested, but {image.detector_note}")
            nodes.append(image)
        players = [BagPlayer(context=context, node_name=f"egoallo_demo_{kind}_player",
                             parameter_overrides=[
                                 Parameter("bag", value=str(bag)),
                                 Parameter("topics", Parameter.Type.STRING_ARRAY, sel),
                                 Parameter("rate", value=float(rate)),
                                 Parameter("wait_timeout_s", value=30.0)])
                   for kind, sel in (("latched", latched_in), ("stream", streams_in))]
        nodes.extend(players)
        executors[0].add_node(pose)
        executors[1].add_node(recorder)
        for node in players:
            executors[1].add_node(node)
        executors[2].add_node(est)
        if image is not None:
            executors[3].add_node(image)
        threads = [threading.Thread(target=ex.spin, daemon=True) for ex in executors]
        for thread in threads:
            thread.start()

        # Every hop matched before anything is sent (reliable + volatile: nothing is resent).
        out_pubs = list(est.output_pubs.values())

        def matched() -> bool:
            # With hands: the estimator and the recorder take them, the image node the frames.
            if image is not None and (
                    any(p.get_subscription_count() < 2 for p in image.hand_pubs.values())
                    or players[1].count_subscribers(image.image_topic) < 2):
                return False
            if mps_hands and players[1].count_subscribers(bags.MPS_WRIST_PALM) < 2:
                return False
            return (pose.cpf_pub.get_subscription_count() >= 2
                    and all(p.get_subscription_count() >= 1 for p in out_pubs)
                    and players[1].count_subscribers(info.pose_topic) >= 2)

        _wait(matched, 30.0, lambda: "the nodes to match")
        log_t(f"replaying {bag}: latched {latched_in}")
        players[0].play()
        _wait(lambda: _graph_ready(recorder, info), 30.0,
              lambda: "the pose node's T_device_cpf and the estimator's floor height")
        log_t(f"replaying {bag}: {streams_in} at {rate}x")
        played = players[1].play()
        log_t(f"played {played} messages; draining")
        n_poses = players[1].published[info.pose_topic]
        per_frame = [names.topic(k) for k in ("joint_states", "root_pose", "head_pose",
                                              "foot_contacts", "markers")]

        def drained() -> bool:
            n = pose.published
            if pose.received < n_poses or est.counts["received"] < n:
                return False
            published = est.counts["frames_published"]
            if est.counts["resets"] == 0 and published < n - 1:
                return False
            return all(recorder.count(t) >= published for t in per_frame)

        _wait(drained, timeout_s, lambda: (
            f"the graph to drain (pose node: {pose.received}/{n_poses} received, "
            f"{pose.published} published; estimator: {est.counts}; recorder: "
            f"{ {t: recorder.count(t) for t in per_frame} })"))
        time.sleep(0.3)  # diagnostics and latched updates in flight
        log_t(f"played {played} messages; {len(frames)} frames estimated")
        result = ReplayResult(recorder=recorder, frames=frames, bag=info, checkpoint=checkpoint,
                              cpf_published=pose.published, pose_drops=dict(pose.drop_counts),
                              estimator_counts=dict(est.counts),
                              seconds=time.perf_counter() - t_start, output_topics=outputs,
                              image_counts={} if image is None else dict(image.counts),
                              window_stamps=list(est.window_first_stamps))
    finally:
        stop_spinning(executors, threads, reversed(nodes))
        context.try_shutdown()
        for rec in opened:
            recorded = rec.close()
    result.recorded = recorded
    return result


def _graph_ready(recorder: Recorder, info: BagInfo) -> bool:
    """The pose node holds T_device_cpf and the estimator the floor (their /diagnostics)."""
    pose_ok = est_ok = info.cpf_source != "tf_static"
    for msg in recorder.messages("/diagnostics"):
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.endswith("pose input") and not status.message.startswith("waiting"):
                pose_ok = True
            if status.name.endswith(": estimator") and values.get("floor_z", "unset") != "unset":
                est_ok = True
    return pose_ok and est_ok
