"""`egoallo demo`: replay the embedded Aria bag through the real nodes over DDS and record it.

Why in one process: launch and ros2cli are not on PyPI (ros_facts.md), and with the nodes in
this process the demo knows exactly when the graph has drained. The nodes still talk only over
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

With `--hands` the image node runs too (MediaPipe on the bag's RGB frames, into the estimator's
hand guidance).

Outputs of the command: `estimate.mcap` (inputs as received and every output; log time = header
stamp), `estimate.npz` (`Estimate.to_npz_dict` keys, from the frames the node published) and
`demo.png` (`egoallo render` of the recording: the body on the floor under the head path).

Heavy imports (rclpy, torch, the renderer) happen inside the functions, so `egoallo --help` stays
fast.
"""

from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import dataclass, field
import os
from pathlib import Path
import sys
import threading
import time
from typing import Any, Callable

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
#: The embedded demo bag (real Aria sample, Apache-2.0: data/demo/ATTRIBUTION.md).
DEMO_BAG = REPO_ROOT / "data" / "demo" / "aria_sample.mcap"
#: The pose node's output as the recorder names it.
CPF_TOPIC = "/egoallo/cpf_pose"


def demo_checkpoint(explicit: str | None = None) -> str:
    """The estimator's `checkpoint` parameter: `explicit`, else "" (the shipped motion prior).

    A missing shipped prior is an error, never a silent switch to random weights.
    """
    if explicit:
        return explicit
    from egoallo_ros.model.checkpoint import CONFIG_FILE
    from egoallo_ros.pipeline.estimate import DEFAULT_CHECKPOINT

    if not (DEFAULT_CHECKPOINT / CONFIG_FILE).is_file():
        raise FileNotFoundError(f"the shipped motion prior {DEFAULT_CHECKPOINT} is missing")
    return ""


def ensure_loopback_env() -> None:
    """Keep DDS on loopback when the caller has not set the environment (tools/ros_env.sh)."""
    profile = REPO_ROOT / "config" / "fastdds_loopback.xml"
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_STATIC_PEERS", "")
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 101 + 1))
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if profile.is_file():
        os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(profile))
        os.environ.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", str(profile))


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
    from egoallo_ros.io import bags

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
    if first is None:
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


# --- the recorder -------------------------------------------------------------------------------


def header_stamp(msg: Any) -> int | None:
    """The stamp a message carries (its header, or its first transform's or marker's)."""
    from egoallo_ros.io.ros_convert import stamp_ns

    header = getattr(msg, "header", None)
    if header is not None:
        return stamp_ns(header.stamp)
    for name in ("transforms", "markers"):
        items = getattr(msg, name, None)
        if items:
            return stamp_ns(items[0].header.stamp)
    return None


def _make_recorder_class() -> type:
    """The Recorder node class (built lazily: rclpy is imported only when a replay runs)."""
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from egoallo_ros.io import bags
    from egoallo_ros.nodes.bag_player import message_class

    class Recorder(Node):
        """Record topics as the raw CDR that came over DDS; write them into a bag with rosbags.

        Why raw: the bytes are what the publishers sent (rosbags-serialized by the estimator);
        they are decoded with rosbags here (which also checks them), never re-serialized by
        rclpy, whose serializer can append bytes rosbags rejects (ros_facts.md).
        """

        def __init__(self, topics: dict[str, tuple[str, bool]], **kwargs: Any) -> None:
            """Subscribe reliable to every `topic → (type, latched)`; latched ones TL."""
            super().__init__("egoallo_demo_recorder", **kwargs)
            self.types = {t: m for t, (m, _) in topics.items()}
            self.latched = {t for t, (_, latched) in topics.items() if latched}
            self._lock = threading.Lock()
            self._records: list[tuple[str, bytes]] = []
            self._counts: Counter[str] = Counter()
            for topic, (msgtype, latched) in topics.items():
                qos = QoSProfile(depth=10 if latched else 10000,
                                 history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                             else DurabilityPolicy.VOLATILE))
                self.create_subscription(message_class(msgtype), topic,
                                         lambda raw, t=topic: self._on(t, raw), qos, raw=True)

        def _on(self, topic: str, raw: bytes) -> None:
            with self._lock:
                self._records.append((topic, bytes(raw)))
                self._counts[topic] += 1

        def count(self, topic: str) -> int:
            """Messages received so far on `topic`."""
            with self._lock:
                return self._counts[topic]

        def counts(self) -> dict[str, int]:
            """Messages received per topic."""
            with self._lock:
                return dict(self._counts)

        def messages(self, topic: str) -> list[Any]:
            """The rosbags messages received on `topic`, in arrival order."""
            with self._lock:
                raws = [r for t, r in self._records if t == topic]
            return [bags.deserialize(r, self.types[topic], topic) for r in raws]

        def write(self, path: Path | str, span: tuple[int, int]) -> dict[str, int]:
            """Write everything into an MCAP bag (replacing it); return the per-topic counts.

            Log time is the header stamp; a message without one, or stamped by the wall clock
            (diagnostics) rather than in the bag's `span`, gets the latest stamp seen before it.
            """
            with self._lock:
                records = list(self._records)
            lo, hi = span[0] - 10**9, span[1] + 10**9
            latest = span[0]
            timed = []
            for n, (topic, raw) in enumerate(records):
                stamp = header_stamp(bags.deserialize(raw, self.types[topic], topic))
                if stamp is not None and lo <= stamp <= hi and topic != "/diagnostics":
                    latest = max(latest, stamp)
                else:
                    stamp = latest
                timed.append((stamp, n, topic, raw))
            timed.sort(key=lambda e: e[:2])
            with bags.BagWriter(path, storage="mcap", overwrite=True) as writer:
                for topic, msgtype in self.types.items():
                    writer.add_topic(topic, msgtype, latched=topic in self.latched)
                for stamp, _, topic, raw in timed:
                    writer.write_raw(writer.add_topic(topic, self.types[topic]), stamp, raw)
                return dict(writer.counts)

    return Recorder


# --- the replay ---------------------------------------------------------------------------------


@dataclass
class ReplayResult:
    """What one replay produced: the recorder (every message), the frames, the node counts."""

    recorder: Any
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


def run_replay(bag: Path | str = DEMO_BAG, *, checkpoint: str = "", steps: int = 10,
               seed: int = 0, window: int = 128, hop: int = 16, rate: float = 1.0,
               body_model: str = "", timeout_s: float = 600.0, guidance: str = "off",
               hands: bool = False, mps_hands: bool = False,
               log: Callable[[str], None] = lambda s: None) -> ReplayResult:
    """Play `bag` → pose node → estimator → recorder over DDS, in a context of its own.

    `guidance`: the estimator's (off, post, inner). `hands`: also run the image node
    (MediaPipe on the bag's RGB frames) and let the estimator guide with its hands
    (`use_hands`; guidance "off" then means "post"). `mps_hands`: the estimator guides with the
    bag's Aria MPS wrists too (`hand_source` mps, or both with `hands`; the bag must have the
    topic, as aria-to-bag writes it). The DDS environment must already be
    loopback-only (tools/ros_env.sh, the test conftest or `ensure_loopback_env`). Raises
    ValueError for an unreadable bag, TimeoutError if the graph stalls.
    """
    import rclpy
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from egoallo_ros.io import bags, ros_convert as rc
    from egoallo_ros.nodes.bag_player import BagPlayer
    from egoallo_ros.nodes.estimator_node import default_estimator_factory, EstimatorNode
    from egoallo_ros.nodes.image_node import ImageNode
    from egoallo_ros.nodes.pose_node import PoseNode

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
    try:
        recorder = _make_recorder_class()(topics, context=context)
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
            Parameter("window", value=window), Parameter("hop", value=hop),
            Parameter("diagnostics_period_s", value=0.2),
            Parameter("back_pressure", value=False),  # same windows in every run, any load
            Parameter("guidance", value="post" if (hands or mps_hands) and guidance == "off"
                      else guidance),
            Parameter("use_hands", value=hands or mps_hands),
            Parameter("hand_source", value=("both" if hands else "mps") if mps_hands
                      else "images")])
        nodes.append(est)
        image = None
        if hands:
            image = ImageNode(context=context)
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
        out_pubs = [p for p in (est.joint_pub, est.tf_pub, est.root_pub, est.head_pub,
                                est.urdf_pub, est.marker_pub, est.betas_pub, est.height_pub,
                                est.contacts_pub, *est.teleop_pubs.values()) if p is not None]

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
        return ReplayResult(recorder=recorder, frames=frames, bag=info, checkpoint=checkpoint,
                            cpf_published=pose.published, pose_drops=dict(pose.drop_counts),
                            estimator_counts=dict(est.counts),
                            seconds=time.perf_counter() - t_start, output_topics=outputs,
                            image_counts={} if image is None else dict(image.counts))
    finally:
        for ex in executors:
            ex.shutdown(timeout_sec=5.0)
        for node in reversed(nodes):
            node.destroy_node()
        context.try_shutdown()
        for thread in threads:
            thread.join(timeout=5.0)


def _graph_ready(recorder: Any, info: BagInfo) -> bool:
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


# --- products -----------------------------------------------------------------------------------


def estimate_npz(frames: list[Any]) -> dict[str, np.ndarray]:
    """The official npz keys (`Estimate.to_npz_dict`) for streamed frames, one sample (S = 1)."""
    import torch

    from egoallo_ros.geometry import quat_to_matrix
    from egoallo_ros.model.state import DenoiseState
    from egoallo_ros.pipeline.estimate import Estimate

    if not frames:
        raise ValueError("no frames were estimated (is the bag shorter than one hop?)")

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(f, name) for f in frames])

    R = quat_to_matrix(torch.as_tensor(stack("local_quats"))[None]).float()  # (1, T, 51, 3, 3)
    state = DenoiseState(betas=torch.as_tensor(stack("betas"))[None].float(),
                         body_rotmats=R[:, :, :21], contacts=torch.as_tensor(
                             stack("contacts"))[None].float(), hand_rotmats=R[:, :, 21:])
    return Estimate(timestamps_ns=np.array([f.timestamp_ns for f in frames], dtype=np.int64),
                    Ts_world_cpf=stack("T_world_cpf").astype(np.float32),
                    Ts_world_root=stack("T_world_root")[None].astype(np.float32),
                    joints_world=stack("joints_world")[None].astype(np.float32),
                    state=state).to_npz_dict()


# --- the command --------------------------------------------------------------------------------


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `demo`."""
    p = subparsers.add_parser(
        "demo", help="replay the embedded Aria bag through the nodes over loopback DDS; record "
        "estimate.mcap, estimate.npz and render demo.png")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    p.add_argument("--bag", type=Path, default=DEMO_BAG, help="input bag (default: the demo)")
    p.add_argument("--checkpoint", default=None,
                   help="denoiser checkpoint (default: the shipped motion prior; "
                   "random:<tiny|small|official> = random weights, plumbing only)")
    p.add_argument("--body-model", default="", help="SMPL-H-layout npz (default: shipped)")
    p.add_argument("--steps", type=int, default=10, help="sampler steps per window")
    p.add_argument("--seed", type=int, default=0, help="sampler seed")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="give up when the graph has not drained S seconds after playing")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: the estimator shares small machines)")
    p.add_argument("--hands", action="store_true",
                   help="also run the image node on the bag's RGB frames (MediaPipe) and guide "
                   "the estimator with its hands (post guidance)")
    p.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    import torch

    ensure_loopback_env()
    torch.set_num_threads(max(1, args.threads))
    checkpoint = demo_checkpoint(args.checkpoint)
    if checkpoint.startswith("random:"):
        print(f"egoallo demo: {checkpoint} weights, so the body is plumbing, not an estimate",
              file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = run_replay(args.bag, checkpoint=checkpoint, steps=args.steps, seed=args.seed,
                        rate=args.rate, body_model=args.body_model, timeout_s=args.timeout,
                        hands=args.hands, log=lambda s: print(s, file=sys.stderr))
    t_replay = time.perf_counter() - t0
    counts = result.recorder.write(out / "estimate.mcap", (result.bag.start_ns,
                                                           result.bag.end_ns))
    npz = estimate_npz(result.frames)
    np.savez(out / "estimate.npz", **npz)
    from egoallo_ros.body.joints import FOOT_JOINTS_52

    feet = npz["joints_world"][0][:, list(FOOT_JOINTS_52), 2].min(axis=1) - result.bag.floor_z
    from egoallo_ros.viz.render import render

    picture = render(out / "estimate.mcap", out / "demo.png")  # floor, points, RGB from the bag
    print(f"replayed {args.bag} in {t_replay:.1f} s: {result.cpf_published} CPF poses -> "
          f"{len(result.frames)} frames; lowest foot joint {np.median(feet):+.3f} m above the "
          f"floor (median)")
    print(f"wrote {out / 'estimate.mcap'} ({sum(counts.values())} messages), "
          f"{out / 'estimate.npz'}, {picture.path} ({picture.frames} {picture.mode} tiles) in "
          f"{time.perf_counter() - t0:.1f} s")
    for topic, n in sorted(counts.items()):
        print(f"  {topic}: {n}")
    if result.image_counts:
        print(f"image node: {result.image_counts}; estimator hands: "
              f"{ {k: v for k, v in result.estimator_counts.items() if k.startswith('hands')} }")
    return 0
