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

"""Estimator node: a sliding buffer of 30 Hz CPF poses in, the full body out, per frame.

Why this shape: a diffusion window takes tens to hundreds of milliseconds, far longer than a
33 ms frame. Subscriptions only queue (one lock, no model work) in their own callback group and
wake the worker, a thread of the node's own, which drains that queue into the
`StreamingEstimator` (`feed`, which runs a window whenever a hop is full) and hands the
serialized outputs to the pacer (`nodes/pacer.py`), which publishes them in order. Nothing
polls: an idle node wakes only for /diagnostics, and the worker only when an input comes or an
idle flush falls due. Inputs, diagnostics and the window never block each other. All
estimator calls happen on the worker, so the estimator needs no locking of its own.

Back-pressure (`back_pressure`): when poses are still queued behind the one being fed, the
worker is behind, and the due window is deferred (`feed(defer=True)`) until the queue is
drained or half a window waits, so one window emits several hops (`windows_skipped` counts the
hops that got no window of their own; every frame is still published). If the queue still
fills (`max_queue`), the oldest poses are dropped (`dropped_queue_full`) and the stream goes on
over that gap without a reset (`gaps_bridged`): a gap we made ourselves is not a discontinuity
of the input. Idle means no pose has *arrived* for `idle_flush_s` (a worker that is behind
does not flush mid-stream).

Every emitted frame is stamped with its input CPF stamp and published as: joint states (three
revolute DOF per SMPL-H ball joint, matching the latched URDF), TF (world → body_<id> →
every URDF link, or with `publish_joint_tf: false` only world → body_<id> and the teleop
frames, leaving the joints to a robot_state_publisher that `nodes/description_push.py` gives
each latched URDF), root/head/teleop poses, markers, foot
contacts, `/humans/bodies/tracked`; URDF, β and height are latched (and the URDF is also the
`human_description_<id>` parameter). The publishers are made from `ros_convert.OUTPUT_KEYS`
and the messages come from `egoallo_ros.io.ros_convert` (the builders `process-bag` writes
into bags), published as their CDR bytes, so a live run and a processed bag carry the same
messages; a frame's messages are serialized by `ros_convert.FrameCdr` (templates patched per
frame, 6× cheaper for /tf with every joint, the same bytes as the builders'). The body keeps
the stream's held shape (`pipeline.stream.ShapeHold`): URDF, β and height are latched once
per body.

`LIVE_PARAMETERS` can be changed while the node runs (`ros2 param set`); each new value passes
the start-up checks and takes effect at the worker's next poll; the others are read-only.

With `use_hands`, the image node's hand observations (`egoallo/hands/{left,right}`, see
`hand_msgs`) join each window's guidance (`hand_guidance_mode`); the CPF → camera extrinsic
comes from `/tf_static` (`cpf_frame` and the observations' frame must be connected there, as
`aria-to-bag` writes them: both children of `aria_device`). Observations are queued like poses,
so a window uses every one that arrived before it ran; `hand_wait_s` holds each pose that
long first, so the hands of its frame (later by the detector's time) are in before the frame
is published, and `hands_late` counts the ones that came after it. `hand_source` says which
observations: the image node's (`images`, the default), the Aria MPS wrists and palms on
`mps_wrist_topic` (`mps`: std_msgs/Float64MultiArray rows as `aria-to-bag` writes them, device
frame, with the `aria_device` → `cpf_frame` extrinsic from `/tf_static`), or `both`.

`stream_mode` picks the streaming preset (`stream.STREAM_PRESETS`): `windowed` (hop 16 over 128
frames, bursts of 16, no guidance) or `low_latency` (`stream.LOW_LATENCY`: two frames every
two poses, 2 frames of lookahead, live body guidance). The preset gives the defaults of the
window parameters; any of them set explicitly wins. /diagnostics carries the latency a consumer
sees (pose received → its frame published, in the node) as p50/p95 over the last
`LATENCY_HORIZON_S`, `frames_behind` (poses queued or buffered without their frame yet), the
worker's busy seconds, and CPF poses lost before they arrived (`input_gaps`, `input_missing`:
a stamp step of 1.5 periods up to 1 s).

Frames are emitted a hop at a time; when no pose has arrived for `idle_flush_s` (a bag or
stream ended), the frames short of a hop are emitted too, so every pose after the first gets
its frame. Every input is checked before it reaches the sampler (float32): a CPF pose must be
finite, unit, within `max_abs_position_m`, and continuous (`ContinuityGate`: a step of one
period ± 10 %, a plausible speed); the floor must be finite and within `max_abs_position_m`.
Anything else is a counted drop. A discontinuity that `resync_poses` poses confirm (the pose
node restarts its grid after a gap or a clock step) first flushes the frames no window has
covered yet (one last window), then resets the estimator and clears the markers (DELETEALL).
A steady step that is not one period is a rate mismatch with the pose node: an error on the log
and on /diagnostics, never silently taken for `rate_hz`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace
from functools import partial
import importlib
import threading
import time
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_msgs.msg import Float64, Float64MultiArray
from tf2_msgs.msg import TFMessage
import torch

from egoallo_ros.body import urdf
from egoallo_ros.geometry import pose_to_wxyz_xyz
from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.bags import DEVICE_FRAME, MPS_WRIST_PALM
from egoallo_ros.io.tf_tree import StaticTfTree
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.onnx import export_in_subprocess, onnx_available, OnnxDenoiser
from egoallo_ros.nodes.common import (
    BURST_QOS,
    check_frame_id,
    check_name_token,
    CPF_STREAM_QOS,
    declare,
    declare_plausibility,
    DEFAULT_QOS,
    diagnostic_array,
    diagnostic_status,
    LATCHED_QOS,
    LiveParameters,
    reject,
    spin_alone,
    stamp_to_ns,
    TF_QOS,
    TF_STATIC_QOS,
)
from egoallo_ros.nodes.description_push import DescriptionPush
from egoallo_ros.nodes.hand_msgs import pose_array_to_hand
from egoallo_ros.nodes.pacer import OutputPacer
from egoallo_ros.pipeline.stream import (
    ContinuityGate,
    float32_safe,
    GapCounter,
    GUIDANCE_MODES,
    HAND_SOURCES,
    STREAM_PRESETS,
)

#: Relative tolerance of the CPF stamp step around one period (the pose node's grid is exact).
STEP_TOLERANCE = 0.1
#: Steady off-period steps in a row that make a rate mismatch.
_MISMATCH_RUN = 3

#: `backend` values: "auto" is ONNX Runtime where it imports, eager PyTorch until it is ready.
BACKEND_CHOICES = ("auto", "eager", "onnx")
#: Seconds of recent frames the latency percentiles on /diagnostics cover.
LATENCY_HORIZON_S = 5.0
#: A CPF stamp step of at most this is counted as lost input (`input_gaps`, `input_missing`,
#: `GapCounter`); longer breaks are stream restarts, not losses.
_MAX_LOSS_NS = 1_000_000_000

#: Why `ContinuityGate` drops a pose (each a counter on /diagnostics).
GATE_REASONS = ("stamp_backwards", "duplicate_stamp", "stamp_step", "implausible_speed")

#: Parameters that take effect while the node runs; every other one is read-only.
LIVE_PARAMETERS = ("publish_tf", "publish_joint_tf", "publish_markers", "guidance",
                   "hand_guidance_mode", *(f"teleop_{part}_frame" for part in rc.TELEOP_PARTS))


def output_qos(key: str) -> QoSProfile:
    """QoS of output `key`: latched shape, the TF broadcaster's, default or per-frame burst."""
    if key in rc.SHAPE_KEYS:
        return LATCHED_QOS
    if key == "tf":
        return TF_QOS
    return DEFAULT_QOS if key in ("diagnostics", "tracked") else BURST_QOS


def message_class(msgtype: str) -> type:
    """The rclpy class of a message type name ("pkg/msg/Name")."""
    pkg, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except ImportError as exc:
        raise ImportError(f"output type {msgtype} is not importable ({exc}); on a venv "
                          f"install run tools/gen_{pkg}.py") from exc


#: Builds the estimator from the node's settings (tests pass their own).
EstimatorFactory = Callable[[Any], Any]


def default_estimator_factory(settings: Any) -> Any:
    """Build a StreamingEstimator from the node's settings.

    `checkpoint`: "" = the shipped default, "random:<config>" = random weights of a named
    config (tests, smoke runs; meaningless output), else a checkpoint folder.
    """
    from egoallo_ros.pipeline.stream import StreamingEstimator

    # From the preset, so whatever else it sets (now or later) comes with it.
    config = replace(STREAM_PRESETS[settings.stream_mode], window=settings.window,
                     hop=settings.hop, lookahead=settings.lookahead, steps=settings.steps,
                     num_samples=settings.num_samples, seed=settings.seed,
                     guidance=settings.guidance, guidance_iters=settings.guidance_iters,
                     live_skate_weight=settings.live_skate_weight,
                     seam_decay=settings.seam_decay,
                     warm_start=settings.warm_start, warm_steps=settings.warm_steps,
                     t_restart=settings.t_restart, hand_mode=settings.hand_guidance_mode,
                     shape_tolerance_m=settings.shape_tolerance_m,
                     shape_horizon=settings.shape_horizon)
    if settings.threads > 0:
        torch.set_num_threads(settings.threads)
    denoiser = None
    if settings.checkpoint.startswith("random:"):
        from egoallo_ros.model.config import NAMED_CONFIGS
        from egoallo_ros.model.network import EgoDenoiser

        torch.manual_seed(settings.seed)
        denoiser = EgoDenoiser(NAMED_CONFIGS[settings.checkpoint.split(":", 1)[1]]).eval()
    elif settings.checkpoint:
        from egoallo_ros.model.checkpoint import load_denoiser

        denoiser = load_denoiser(settings.checkpoint)
    backend: Denoiser | None = denoiser
    if settings.backend == "onnx" or (settings.backend == "auto" and onnx_available()):
        from egoallo_ros.model.backends import BackendOptions, open_denoiser
        from egoallo_ros.pipeline.estimate import load_default_denoiser

        eager = denoiser if denoiser is not None else load_default_denoiser()
        # "auto" takes a cached export only; without one the node exports in the background.
        try:
            backend = open_denoiser("onnx", eager, BackendOptions(
                threads=max(settings.threads, 1), export=settings.backend == "onnx"))
        except FileNotFoundError:
            backend = eager
    body_model = None
    if settings.body_model:
        from egoallo_ros.body.model import BodyModel

        body_model = BodyModel.load(settings.body_model)
    return StreamingEstimator(backend, body_model, config)


class EstimatorNode(Node):
    """Run the streaming estimator on CPF poses and publish REP-155 body outputs."""

    def __init__(self, *, node_name: str = "egoallo_estimator",
                 estimator_factory: EstimatorFactory = default_estimator_factory,
                 start_worker: bool = True, **kwargs: Any) -> None:
        """Declare and check every parameter, build the estimator, wire topics and timers.

        `start_worker=False` leaves the input queue undrained: a node built to inspect how
        its callbacks validate and queue input, with no worker thread racing it.
        """
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self.estimator = estimator_factory(self)
        bid = self.body_id
        self._period_ns = 1e9 / self.rate_hz

        self._lock = threading.Lock()
        self._queue: deque[tuple[str, Any]] = deque()
        self._recv_wall: dict[int, float] = {}
        self._last_recv: float | None = None  # monotonic time the newest pose arrived
        self._gate = ContinuityGate(
            int(self._period_ns * (1 - STEP_TOLERANCE)),
            int(self._period_ns * (1 + STEP_TOLERANCE)), self.max_speed_mps, self.resync_poses)
        self._prev_offered: int | None = None
        self._off_step: int | None = None
        self._off_run = 0
        #: Set while the CPF stream's steady step is not one period (a rate_hz mismatch).
        self.rate_error = ""
        self._names = self._output_names(self.teleop_frames)
        self._frame_cdr = rc.FrameCdr(self._names)
        self._shape_latch = rc.ShapeLatch(self.urdf_beta_tolerance)
        #: Rest offsets (51, 3) of the latched URDF: the joint transforms on /tf use them.
        self._offsets: np.ndarray | None = None
        self.counts = {"received": 0, "frames_published": 0, "windows": 0, "resets": 0,
                       "dropped_queue_full": 0, "dropped_invalid": 0,
                       **{f"dropped_{why}": 0 for why in GATE_REASONS},
                       "floor_dropped_invalid": 0, "window_errors": 0, "idle_flushes": 0,
                       "windows_skipped": 0, "gaps_bridged": 0, "input_gaps": 0,
                       "input_missing": 0}
        if self.use_hands and self.hand_source != "mps":
            self.counts |= {"hands_received": 0, "hands_used": 0, "hands_late": 0,
                            "hands_dropped_invalid": 0, "hands_dropped_no_extrinsic": 0,
                            "hands_dropped_queue_full": 0}
        if self._use_wrists:
            self.counts |= {"wrists_received": 0, "wrists_used": 0, "wrists_dropped_invalid": 0,
                            "wrists_dropped_queue_full": 0}
        self._tf_static = StaticTfTree()
        #: Hands whose camera has no extrinsic yet (oldest dropped, counted, beyond 256).
        self._hands_waiting: deque[tuple[str, Any]] = deque(maxlen=256)
        self._camera_frame: str | None = None
        self._hand_frames = 0
        #: Poses the worker holds for `hand_wait_s` (worker-only): ((stamp, T, recv), bridge).
        self._held: deque[tuple[tuple[int, np.ndarray, float], bool]] = deque()
        #: Stamp of the newest published frame (a hand older than it is late), per stream.
        self._last_published: int | None = None
        self.window_first_stamps: deque[int] = deque(maxlen=1000)
        self._window_s: deque[float] = deque(maxlen=50)
        self._latency_s = 0.0
        #: (monotonic publish time, latency s) of the frames of the last `LATENCY_HORIZON_S`.
        self._recent_latency: deque[tuple[float, float]] = deque()
        #: Seconds the worker spent feeding, sampling and publishing (busy fraction, RTF).
        self.worker_busy_s = 0.0
        #: CPF poses lost before they arrived (the pose node's grid: a known period).
        self._loss = GapCounter(_MAX_LOSS_NS, period_ns=self._period_ns)
        self._stamp_latency_s = 0.0
        self._floor_z: float | None = None

        #: Publishes the worker's messages in order on its own thread, frames spaced.
        self._pacer = OutputPacer(1.0 / (3.0 * self.rate_hz) if self.pace_frames else 0.0,
                                  self._on_publish_error)
        self._io_group = MutuallyExclusiveCallbackGroup()
        #: Set by every input (and the ONNX export) for the worker thread; see `_run_worker`.
        self._wake = threading.Event()
        self._stopping = False
        self._bridge = False  # the queue dropped poses: take the next one across the gap
        #: `ros_convert.OUTPUT_KEYS` key → publisher: every output, made from the one table.
        self.output_pubs: dict[str, Any] = {
            key: self.create_publisher(message_class(msgtype), self._names.node_topic(key),
                                       output_qos(key))
            for key, (_, msgtype) in rc.OUTPUT_KEYS.items()}
        self.create_subscription(PoseStamped, self.cpf_pose_topic, self._on_cpf_pose,
                                 CPF_STREAM_QOS, callback_group=self._io_group)
        self.create_subscription(Float64, self.floor_topic, self._on_floor, LATCHED_QOS,
                                 callback_group=self._io_group)
        if self.use_hands and self.hand_source != "mps":
            for side in ("left", "right"):
                self.create_subscription(
                    PoseArray, f"{self.hands_topic}/{side}",
                    partial(self._on_hand, side=side), BURST_QOS,
                    callback_group=self._io_group)
        if self._use_wrists:
            self.create_subscription(Float64MultiArray, self.mps_wrist_topic, self._on_wrist,
                                     BURST_QOS, callback_group=self._io_group)
        if self.use_hands:
            self.create_subscription(TFMessage, "/tf_static", self._on_tf_static,
                                     TF_STATIC_QOS, callback_group=self._io_group)
        self.create_timer(self.diagnostics_period_s, self.publish_diagnostics,
                          callback_group=self._io_group)
        self._description_push: DescriptionPush | None = None
        if self.robot_state_publisher:
            try:
                self._description_push = DescriptionPush(self, self.robot_state_publisher,
                                                         callback_group=self._io_group)
            except Exception as exc:  # noqa: B902 - rclpy's name errors share no base class
                reject(self, "robot_state_publisher", self.robot_state_publisher,
                       f"is not a usable node name ({exc})")
        self._live = LiveParameters(self, LIVE_PARAMETERS, self._check_live, self._queue_live)
        #: Set once the denoiser backend is final ("auto": after the background export).
        self.backend_ready = threading.Event()
        denoiser = getattr(self.estimator, "denoiser", None)
        #: Set by `destroy_node`: an export still running is killed, not left behind.
        self._export_stop = threading.Event()
        self._exporter: threading.Thread | None = None
        if (self.backend == "auto" and isinstance(denoiser, EgoDenoiser)
                and onnx_available()):
            self._exporter = threading.Thread(target=self._export_backend, args=(denoiser,),
                                              daemon=True, name="egoallo_onnx_export")
            self._exporter.start()
        else:
            self.backend_ready.set()
        self._worker = threading.Thread(target=self._run_worker, daemon=True,
                                        name="egoallo_estimator_worker")
        if start_worker:
            self._worker.start()
        self.get_logger().info(
            f"body '{bid}': {self.cpf_pose_topic} -> {self._names.prefix}/* (window "
            f"{self.window}, hop "
            f"{self.hop}, {self.steps} steps, checkpoint {self.checkpoint or 'default'})")

    def _declare_parameters(self) -> None:
        self.body_id: str = check_name_token(self, "body_id", declare(
            self, "body_id", "wearer", "REP-155 body id: topics /humans/bodies/<id>/, frames "
            "body_<id> and <joint>_<id>."))
        self.world_frame: str = check_frame_id(self, "world_frame", declare(
            self, "world_frame", "world", "Fixed frame of the CPF poses and every output."))
        self.cpf_pose_topic: str = declare(
            self, "cpf_pose_topic", "egoallo/cpf_pose", "30 Hz CPF poses (from the pose node).")
        self.floor_topic: str = declare(
            self, "floor_topic", "/aria/floor_height",
            "Floor height z in world_frame (std_msgs/Float64, latched).")
        self.rate_hz: float = declare(
            self, "rate_hz", 30.0, "Rate of the CPF stream; any other stamp step resets.",
            float_range=(1.0, 1000.0))
        self.stream_mode: str = declare(
            self, "stream_mode", "low_latency",
            "Streaming preset: " + "; ".join(
                f"{name} (hop {c.hop} over {c.window} frames, {c.lookahead} frames of "
                f"lookahead, guidance {c.guidance})" for name, c in STREAM_PRESETS.items())
            + ". It gives the "
            "defaults of window, hop, lookahead, steps, warm_start, warm_steps, t_restart, "
            "guidance, guidance_iters, live_skate_weight and seam_decay; any of them set "
            "explicitly wins.",
            choices=tuple(STREAM_PRESETS))
        preset = STREAM_PRESETS[self.stream_mode]
        self.window: int = declare(self, "window", preset.window,
                                   "Frames per diffusion window.", int_range=(2, 4096))
        self.hop: int = declare(self, "hop", preset.hop,
                                "New frames between windows (<= window).", int_range=(1, 4096))
        self.lookahead: int = declare(
            self, "lookahead", preset.lookahead,
            "Newest frames of each window kept provisional (sampled, not published, re-sampled "
            "by the next window): each published frame has seen this many later poses.",
            int_range=(0, 4095))
        self.steps: int = declare(
            self, "steps", preset.steps,
            "Denoising steps of a window started from noise (the first).", int_range=(1, 1000))
        self.warm_start: bool = declare(
            self, "warm_start", preset.warm_start,
            "Start later windows from the published frames, partially re-noised.")
        self.warm_steps: int = declare(self, "warm_steps", preset.warm_steps,
                                       "Network calls of a warm-started window.",
                                       int_range=(1, 1000))
        self.t_restart: int = declare(self, "t_restart", preset.t_restart,
                                      "Noise level a warm window restarts from.",
                                      int_range=(1, 1000))
        self.threads: int = declare(
            self, "threads", 1,
            "torch intra-op threads (0 = torch's default); one is fastest on 2 busy cores.",
            int_range=(0, 256))
        self.backend: str = declare(
            self, "backend", "auto",
            "Denoiser backend: auto (ONNX Runtime where it imports, 1.3x less CPU per "
            "low-latency frame; eager PyTorch until a first export, made in a niced child "
            "process, is ready), eager (PyTorch) or onnx (ONNX Runtime; a first export blocks "
            "start-up for tens of seconds).", choices=BACKEND_CHOICES)
        self.num_samples: int = declare(self, "num_samples", 1,
                                        "Samples per window (the first is published).",
                                        int_range=(1, 64))
        self.seed: int = declare(self, "seed", 0, "Sampler seed.", int_range=(0, 2**31 - 1))
        self.guidance: str = declare(
            self, "guidance", preset.guidance,
            "LM guidance: off, post (each window's result, 20 iterations over the window), "
            "inner (every step too) or live (guidance_iters iterations over only the frames "
            "a window publishes, the published ones before them held).",
            choices=GUIDANCE_MODES, live=True)
        self.guidance_iters: int = declare(
            self, "guidance_iters", preset.guidance_iters,
            "LM iterations of live guidance per window.", int_range=(1, 100))
        self.live_skate_weight: float = declare(
            self, "live_skate_weight", preset.live_skate_weight,
            "Weight of live guidance's height-gated foot-skating term: heavier skates less "
            "and drags the legs more (README, Known limits).", float_range=(0.0, 10_000.0))
        self.seam_decay: float = declare(
            self, "seam_decay", preset.seam_decay,
            "Per-frame factor by which a new sample's frames keep its miss on the last "
            "published frame (0: not carried over): higher is smoother and lags more "
            "(README, Known limits).", float_range=(0.0, 0.99))
        self.use_hands: bool = declare(
            self, "use_hands", False,
            "Guide with hand observations (hand_source; needs guidance post, inner or live, and "
            "/tf_static connecting cpf_frame to the camera frame or aria_device).")
        self.hand_source: str = declare(
            self, "hand_source", "images",
            "Hand observations of use_hands: the image node's, the Aria MPS wrists on "
            "mps_wrist_topic, or both.", choices=HAND_SOURCES)
        self._use_wrists = self.use_hands and self.hand_source != "images"
        self.mps_wrist_topic: str = declare(
            self, "mps_wrist_topic", MPS_WRIST_PALM,
            "Aria MPS wrist/palm rows (std_msgs/Float64MultiArray, as aria-to-bag writes them).")
        self.hands_topic: str = declare(
            self, "hands_topic", "egoallo/hands",
            "Prefix of the hand observation topics (<prefix>/left, <prefix>/right).")
        self.hand_guidance_mode: str = declare(
            self, "hand_guidance_mode", "hamer_wrist",
            "Guidance of windows with hands: hamer_wrist (hand pose + wrist) or "
            "hamer_reproj2 (+ keypoint reprojection).", choices=("hamer_wrist", "hamer_reproj2"),
            live=True)
        self.hand_wait_s: float = declare(
            self, "hand_wait_s", 0.0,
            "With use_hands: hold each CPF pose this long after it arrives before a window may "
            "use it, so the hand observations of its frame (later by the detector's time) are "
            "in before the frame is published; adds this much latency (replays with hands "
            "hold; live teleop keeps 0 and counts hands_late).", float_range=(0.0, 60.0))
        self.cpf_frame: str = check_frame_id(self, "cpf_frame", declare(
            self, "cpf_frame", "aria_cpf", "CPF frame in /tf_static (for the camera extrinsic)."))
        self.checkpoint: str = declare(
            self, "checkpoint", "",
            "Denoiser checkpoint folder; empty = shipped default; random:<tiny|small|official> "
            "= random weights (tests only).")
        self.body_model: str = declare(self, "body_model", "",
                                       "Body model npz; empty = shipped default.")
        self.teleop_frames: dict[str, str] = {
            part: declare(self, f"teleop_{part}_frame", rc.teleop_frame(part, self.body_id),
                          f"TF child frame (of world_frame) for the teleop {part} pose.",
                          live=True)
            for part in rc.TELEOP_PARTS}
        self.publish_tf: bool = declare(
            self, "publish_tf", True, "Publish TF at all (see publish_joint_tf).", live=True)
        self.publish_joint_tf: bool = declare(
            self, "publish_joint_tf", True,
            "Publish every URDF link below body_<id> on /tf; false leaves them to "
            "robot_state_publisher (see the robot_state_publisher parameter), while world -> "
            "body_<id> and the teleop frames are still published.", live=True)
        self.robot_state_publisher: str = declare(
            self, "robot_state_publisher", "",
            "Node name of a robot_state_publisher to give every latched URDF as its "
            "robot_description parameter (for publish_joint_tf: false on a real install: "
            "Jazzy's reads it only from that parameter); empty: none.")
        self.publish_markers: bool = declare(self, "publish_markers", True,
                                             "Publish the skeleton MarkerArray.", live=True)
        self.shape_tolerance_m: float = declare(
            self, "shape_tolerance_m", 0.05,
            "The held body shape (bones, height, URDF) changes only when recent windows put a "
            "bone or the height further away than this (m) plus their own scatter.",
            float_range=(1e-4, 1.0))
        self.shape_horizon: int = declare(
            self, "shape_horizon", 225,
            "Frames of recent windows whose mean β may replace the held shape.",
            int_range=(1, 1_000_000))
        self.urdf_beta_tolerance: float = declare(
            self, "urdf_beta_tolerance", 0.05,
            "Republish the URDF when any beta moves by more than this.",
            float_range=(0.0, 100.0))
        self.back_pressure: bool = declare(
            self, "back_pressure", True,
            "When poses are queued behind the one fed, defer the due window so one window "
            "emits several hops (windows then depend on load: off for reproducible replays).")
        self.pace_frames: bool = declare(
            self, "pace_frames", True,
            "Publish frames at least a third of an input period apart (`nodes/pacer.py`): a "
            "window's frames, and a backlog after a late one, never leave in one clump.")
        self.max_queue: int = declare(self, "max_queue", 4096,
                                      "Bound on queued inputs (the oldest pose or hand is "
                                      "dropped, counted).",
                                      int_range=(1, 1_000_000))
        self.idle_flush_s: float = declare(
            self, "idle_flush_s", 1.0,
            "Once no CPF pose has arrived for this long (end of a stream or bag), emit the "
            "frames no window has covered yet; 0 = never (whole hops only).",
            float_range=(0.0, 3600.0))
        self.diagnostics_period_s: float = declare(
            self, "diagnostics_period_s", 1.0, "Period of /diagnostics, s.",
            float_range=(0.01, 3600.0))
        self.max_abs_position_m, self.max_speed_mps, self.resync_poses = declare_plausibility(
            self, "CPF poses and floor heights", resync_default=3)
        if self.hop > self.window:
            reject(self, "hop", self.hop, f"must not exceed window ({self.window})")
        if self.lookahead > self.window - self.hop:
            reject(self, "lookahead", self.lookahead,
                   f"must not exceed window - hop ({self.window - self.hop})")
        for name in ("cpf_pose_topic", "floor_topic", "hands_topic", "mps_wrist_topic"):
            if not getattr(self, name):
                reject(self, name, "", "must not be empty")
        self._check_live({name: self.get_parameter(name).value for name in LIVE_PARAMETERS})
        if self.checkpoint.startswith("random:"):
            from egoallo_ros.model.config import NAMED_CONFIGS

            if self.checkpoint.split(":", 1)[1] not in NAMED_CONFIGS:
                reject(self, "checkpoint", self.checkpoint,
                       f"names no config; use random:{{{','.join(NAMED_CONFIGS)}}}")

    def _check_live(self, values: dict[str, Any]) -> None:
        """Check the live parameters, at start-up and on every change.

        `values`: all of them, the changed ones new; raises `ParameterValueError`.
        """
        if self.use_hands and values["guidance"] == "off":
            reject(self, "use_hands", True,
                   "needs guidance post, inner or live (guidance is 'off')")
        frames = [values[f"teleop_{part}_frame"] for part in rc.TELEOP_PARTS]
        for part, frame in zip(rc.TELEOP_PARTS, frames):
            check_frame_id(self, f"teleop_{part}_frame", frame)
        if len(set(frames)) != len(frames):
            reject(self, "teleop_*_frame", frames, "must be distinct")
        if self.world_frame in frames:
            reject(self, "teleop_*_frame", frames,
                   f"must differ from world_frame ({self.world_frame!r})")
        taken = set(urdf.link_names(self.body_id)) & set(frames)
        if taken:
            reject(self, "teleop_*_frame", frames,
                   f"must not be links of the body's URDF ({sorted(taken)}: those already have "
                   "a parent in the TF tree)")

    def _queue_live(self, values: dict[str, Any]) -> None:
        """Hand accepted live values to the worker (which applies them between windows)."""
        with self._lock:
            self._queue.append(("params", values))

    def _apply_live(self, values: dict[str, Any]) -> None:
        """Apply live parameter values (on the worker, so never inside a window)."""
        for name in ("publish_tf", "publish_joint_tf", "publish_markers"):
            if name in values:
                setattr(self, name, values[name])
        teleop = {part: values.get(f"teleop_{part}_frame", frame)
                  for part, frame in self.teleop_frames.items()}
        if teleop != self.teleop_frames:
            self.teleop_frames = teleop
            self._names = self._output_names(teleop)
            self._frame_cdr = rc.FrameCdr(self._names)
        if "guidance" in values or "hand_guidance_mode" in values:
            self.guidance = values.get("guidance", self.guidance)
            self.hand_guidance_mode = values.get("hand_guidance_mode", self.hand_guidance_mode)
            self.estimator.config = replace(self.estimator.config, guidance=self.guidance,
                                            hand_mode=self.hand_guidance_mode)
        self.get_logger().info(f"parameters set: {values}")

    def _output_names(self, teleop_frames: dict[str, str]) -> rc.OutputNames:
        return rc.OutputNames(body_id=self.body_id, world_frame=self.world_frame,
                              **{f"{part}_frame": f for part, f in teleop_frames.items()})

    # -- inputs (io group): queue only ------------------------------------------------------
    def _on_cpf_pose(self, msg: PoseStamped) -> None:
        p, r = msg.pose.position, msg.pose.orientation
        T = pose_to_wxyz_xyz((p.x, p.y, p.z), (r.x, r.y, r.z, r.w))
        with self._lock:
            self.counts["received"] += 1
            frame = msg.header.frame_id
            if (not float32_safe(T) or float(np.max(np.abs(T[4:]))) > self.max_abs_position_m
                    or abs(float(np.linalg.norm(T[:4])) - 1.0) > 0.01
                    or (frame and frame != self.world_frame)):
                self.counts["dropped_invalid"] += 1
                self.get_logger().warn("dropping an invalid CPF pose (non-finite, non-unit, "
                                       "implausible position or wrong frame)",
                                       throttle_duration_sec=5.0)
                return
            T[:4] /= np.linalg.norm(T[:4])
            stamp = stamp_to_ns(msg.header.stamp)
            self._loss.add(stamp)
            self.counts["input_gaps"] = self._loss.gaps
            self.counts["input_missing"] = self._loss.missing
            self._make_room()
            self._last_recv = time.monotonic()
            self._queue.append(("pose", (stamp, T, self._last_recv)))
        self._wake.set()

    def _make_room(self) -> None:
        """At `max_queue`, drop the oldest pose or hand (counted); floor and /tf_static stay."""
        if len(self._queue) < self.max_queue:
            return
        for i, (kind, _) in enumerate(self._queue):
            if kind in ("pose", "hand", "wrist"):
                del self._queue[i]
                if kind == "pose":
                    self.counts["dropped_queue_full"] += 1
                    self._bridge = True
                else:
                    self.counts[f"{kind}s_dropped_queue_full"] += 1
                return

    def _on_hand(self, msg: PoseArray, side: str) -> None:
        with self._lock:
            self.counts["hands_received"] += 1
            try:
                item = pose_array_to_hand(msg, side)
            except ValueError as exc:
                self.counts["hands_dropped_invalid"] += 1
                self.get_logger().warn(f"dropping {side} hand: {exc}", throttle_duration_sec=5.0)
                return
            self._make_room()
            self._queue.append(("hand", item))
        self._wake.set()

    def _on_wrist(self, msg: Float64MultiArray) -> None:
        with self._lock:
            self.counts["wrists_received"] += 1
            try:
                row = rc.wrist_palm_from_array(msg.data)
            except ValueError as exc:
                self.counts["wrists_dropped_invalid"] += 1
                self.get_logger().warn(f"dropping an MPS wrist row: {exc}",
                                       throttle_duration_sec=5.0)
                return
            self._make_room()
            self._queue.append(("wrist", row))
        self._wake.set()

    def _on_tf_static(self, msg: Any) -> None:
        with self._lock:
            self._queue.append(("tf_static", list(msg.transforms)))
        self._wake.set()

    def _on_floor(self, msg: Float64) -> None:
        with self._lock:
            if not float32_safe(msg.data) or abs(msg.data) > self.max_abs_position_m:
                self.counts["floor_dropped_invalid"] += 1
                self.get_logger().warn(f"dropping floor height {msg.data!r}: not finite or "
                                       f"beyond max_abs_position_m = {self.max_abs_position_m}",
                                       throttle_duration_sec=5.0)
                return
            self._queue.append(("floor", float(msg.data)))
        self._wake.set()

    def _export_backend(self, model: EgoDenoiser) -> None:
        """Backend auto without a cached export: export in a child process, then swap."""
        self.get_logger().info("exporting the denoiser to ONNX Runtime in the background "
                               "(once per checkpoint); eager PyTorch until it is ready")
        t0 = time.monotonic()
        try:
            denoiser = OnnxDenoiser(export_in_subprocess(model, stop=self._export_stop),
                                    model.config, threads=max(self.threads, 1))
        except Exception as exc:  # noqa: B902 - any failure leaves the eager backend working
            if not self._export_stop.is_set():
                self.get_logger().warn(f"staying on eager PyTorch: {exc}")
            self.backend_ready.set()
            return
        self.get_logger().info(f"ONNX export ready after {time.monotonic() - t0:.0f} s")
        with self._lock:
            self._queue.append(("backend", denoiser))
        self._wake.set()

    # -- worker thread -----------------------------------------------------------------------
    def _run_worker(self) -> None:
        """The worker thread: sleep until an input comes or an idle flush falls due; `_work`.

        A thread of its own rather than an executor callback: each wake through rclpy's
        executor rebuilds its wait set in Python, a quarter of this process's CPU at 30 Hz
        (py-spy, low_latency over DDS). It only times out while there is something to flush.
        """
        while not self._stopping:
            timeout = None
            if self.idle_flush_s > 0 and self._last_recv is not None and (
                    bool(getattr(self.estimator, "pending_frames", 0)) or self._gate.held):
                timeout = max(0.0, self._last_recv + self.idle_flush_s - time.monotonic())
            if self._held:
                release = max(0.0, self._held[0][0][2] + self._hold_s - time.monotonic())
                timeout = release if timeout is None else min(timeout, release)
            self._wake.wait(timeout)
            self._wake.clear()
            if self._stopping:
                return
            try:
                self._work()
            except Exception as exc:  # noqa: B902 - a bug must not stop the worker for good
                self.get_logger().error(f"estimator worker: {exc!r}", throttle_duration_sec=5.0)

    def _work(self) -> None:
        """Feed queued poses to the estimator; run (and publish) every window that is due.

        Runs when an input arrives, when a held pose is due and when an idle flush is due.
        Held poses (`hand_wait_s`) are offered one at a time, each only once the queue is
        drained: every input that came before a pose was offered, its frame's hands among
        them, is in before it, even when the worker is behind by more than the hold (a pose
        then is due as it is dequeued) or a held pose's window takes long.
        With the queue empty and no pose for `idle_flush_s`, the frames short of a hop are
        emitted too (a later pose continues from them, as from any window). `worker_busy_s`
        adds up the time each input and flush took, as it goes (a worker that is behind never
        returns).
        """
        while True:
            with self._lock:
                if not self._queue:
                    idle = (self._last_recv is not None and not self._held
                            and time.monotonic() - self._last_recv >= self.idle_flush_s)
                    kind = None
                else:
                    kind, item = self._queue.popleft()
                    behind = any(k == "pose" for k, _ in self._queue)
                    bridge = kind == "pose" and self._bridge
                    self._bridge = self._bridge and not bridge
            t0 = time.perf_counter()
            released = False
            if kind is None:
                released = self._release_held()
            elif kind == "pose" and self._hold_s > 0:
                self._held.append((item, bridge))
            else:
                self._handle(kind, item, behind, bridge)
            self.worker_busy_s += time.perf_counter() - t0
            if kind is None and not released:
                break
        if idle and self.idle_flush_s > 0:
            t0 = time.perf_counter()
            self._count_drops(self._gate.expire())  # a break nothing confirmed
            if self._guarded(self._flush):
                self.counts["idle_flushes"] += 1
            self.worker_busy_s += time.perf_counter() - t0

    @property
    def _hold_s(self) -> float:
        """Seconds each pose is held (`hand_wait_s`; only where hands come)."""
        return self.hand_wait_s if self.use_hands else 0.0

    def _release_held(self) -> bool:
        """Offer the oldest held pose if its `hand_wait_s` is over; whether one was."""
        if not self._held or self._held[0][0][2] + self._hold_s > time.monotonic():
            return False
        item, bridge = self._held.popleft()
        with self._lock:
            queued = any(k == "pose" for k, _ in self._queue)
        self._offer(*item, behind=bool(self._held) or queued, bridge=bridge)
        return True

    def _handle(self, kind: str, item: Any, behind: bool, bridge: bool) -> None:
        """Take one queued input (`_work`); `behind`/`bridge` as `_offer` takes them."""
        if kind == "floor":
            self._floor_z = item
            self.estimator.set_floor_z(item)
        elif kind == "tf_static":
            self._add_tf_static(item)
        elif kind == "hand":
            self._add_hand(*item)
        elif kind == "wrist":
            self._add_wrist(item)
        elif kind == "params":
            self._apply_live(item)
        elif kind == "backend":
            self.estimator.set_denoiser(item)
            self.get_logger().info("denoiser backend: ONNX Runtime")
            self.backend_ready.set()
        else:
            stamp, T, recv = item
            self._offer(stamp, T, recv, behind=behind, bridge=bridge)

    def _offer(self, stamp: int, T: np.ndarray, recv: float, behind: bool = False,
               bridge: bool = False) -> None:
        """Pass one queued pose through the continuity gate into the estimator.

        `behind`: more poses are queued (defer the window). `bridge`: the queue dropped poses
        before this one; a forward gap is then ours and is crossed without a reset.
        """
        self._check_rate(stamp)
        last = self._gate.last_stamp
        if bridge and last is not None and stamp > last:
            self._gate.reset()  # forget the old stream's last pose: no break to confirm
            self.counts["gaps_bridged"] += 1
        result = self._gate.offer(stamp, T)
        self._count_drops(result.dropped)
        if result.restart:
            assert last is not None  # a restart breaks away from an accepted pose
            self._guarded(self._flush)
            self._reset(f"CPF stream discontinuity ({(result.accepted[0][0] - last) * 1e-9:.3f}"
                        f" s step, confirmed by {len(result.accepted)} poses)")
        for s, T_s in result.accepted:
            self._recv_wall[s] = recv
            frames = self._guarded(lambda: self.estimator.feed(
                s, T_s, defer=behind and self.back_pressure))
            if frames:
                # The hops this window emitted beyond its own (the pending frames would also
                # count the lookahead's, which wait for the next window).
                self.counts["windows_skipped"] += max(0, len(frames) // self.hop - 1)
                self._publish_frames(frames)

    def _guarded(self, run: Callable[[], Any]) -> Any:
        """Run an estimator call; a failure is counted and resets the stream, never kills us.

        Inputs are validated before they get here, so a failure is a bug or a numerical
        breakdown; the node must go on with the next poses either way.
        """
        try:
            return run()
        except Exception as exc:  # noqa: B902 - see the docstring
            self.counts["window_errors"] += 1
            self.get_logger().error(f"estimator window failed: {exc!r}",
                                    throttle_duration_sec=5.0)
            self._gate.reset()
            self._reset(f"window error ({type(exc).__name__})")
            return None

    def _count_drops(self, reasons: list[str]) -> None:
        for why in reasons:
            self.counts[f"dropped_{why}"] += 1
            self.get_logger().warn(f"dropping a CPF pose: {why}", throttle_duration_sec=5.0)

    def _check_rate(self, stamp: int) -> None:
        """Flag a steady stamp step other than one period: the pose node's rate_hz differs."""
        prev, self._prev_offered = self._prev_offered, stamp
        if prev is None:
            return
        step = stamp - prev
        off = step > 0 and abs(step - self._period_ns) > STEP_TOLERANCE * self._period_ns
        steady = off and self._off_step is not None and abs(step - self._off_step) <= 0.01 * step
        self._off_step = step if off else None
        self._off_run = self._off_run + 1 if steady else 0
        if self._off_run >= _MISMATCH_RUN:
            self.rate_error = (
                f"CPF poses arrive every {step * 1e-9:.4f} s ({1e9 / step:.2f} Hz) but rate_hz "
                f"is {self.rate_hz}: give the pose node and the estimator the same rate_hz")
            self.get_logger().error(self.rate_error, throttle_duration_sec=5.0)
        elif not off:
            self.rate_error = ""

    def _add_tf_static(self, transforms: list[Any]) -> None:
        for error in self._tf_static.add_transforms(transforms):
            self.get_logger().warn(f"ignoring a /tf_static transform: {error}")
        self._camera_frame = None  # look the extrinsic up again
        T_device_cpf = self._tf_static.lookup(DEVICE_FRAME, self.cpf_frame)
        if self._use_wrists and T_device_cpf is not None:
            try:
                self.estimator.set_T_device_cpf(T_device_cpf)
            except ValueError as exc:  # finite in float64, not in float32
                self.get_logger().warn(f"ignoring {DEVICE_FRAME} -> {self.cpf_frame}: {exc}")
        waiting = list(self._hands_waiting)
        self._hands_waiting.clear()
        for frame, hand in waiting:
            self._add_hand(frame, hand)

    def _add_hand(self, frame: str, hand: Any) -> None:
        if frame != self._camera_frame:
            T_camera_cpf = self._tf_static.lookup(frame, self.cpf_frame)
            if T_camera_cpf is None:
                # /tf_static may still be on its way: hold the hand (bounded) until it comes.
                if len(self._hands_waiting) == self._hands_waiting.maxlen:
                    self.counts["hands_dropped_no_extrinsic"] += 1
                self._hands_waiting.append((frame, hand))
                self.get_logger().warn(
                    f"no /tf_static path from {self.cpf_frame} to {frame} yet: hand held",
                    throttle_duration_sec=5.0)
                return
            self.estimator.set_T_camera_cpf(T_camera_cpf)
            self._camera_frame = frame
        try:
            self.estimator.push_hand(hand)
        except ValueError as exc:
            self.counts["hands_dropped_invalid"] += 1
            self.get_logger().warn(f"dropping hand: {exc}", throttle_duration_sec=5.0)
            return
        self.counts["hands_used"] += 1
        if self._last_published is not None and hand.stamp_ns <= self._last_published:
            self.counts["hands_late"] += 1
            self.get_logger().warn("a hand came after its frame was published (hand_wait_s "
                                   "holds poses for the detector)", throttle_duration_sec=5.0)

    def _add_wrist(self, row: tuple[Any, ...]) -> None:
        """Hand one MPS row to the estimator (it needs the extrinsic only when a window runs)."""
        try:
            self.estimator.push_wrist(*row)
        except ValueError as exc:
            self.counts["wrists_dropped_invalid"] += 1
            self.get_logger().warn(f"dropping an MPS wrist row: {exc}", throttle_duration_sec=5.0)
            return
        self.counts["wrists_used"] += 1

    def _flush(self) -> bool:
        """Emit the buffered frames no window has covered yet; False when there were none."""
        frames = self.estimator.flush()
        if frames:
            self._publish_frames(frames)
        return bool(frames)

    def _reset(self, why: str) -> None:
        self.counts["resets"] += 1
        self.get_logger().warn(f"resetting the estimator: {why}")
        self.estimator.reset()
        self._recv_wall.clear()
        self._last_published = None
        if self.publish_markers:
            self._send("markers", rc.delete_all_markers(self.get_clock().now().nanoseconds,
                                                        self.world_frame))
        self.publish_diagnostics(reset_reason=why)

    # -- outputs -----------------------------------------------------------------------------
    def _send(self, key: str, msg: Any) -> None:
        """Publish a `ros_convert` (rosbags) message as CDR bytes on `key`, in output order."""
        data, pub = rc.to_cdr(msg), self.output_pubs[key]
        self._pacer.put(lambda: pub.publish(data), frame=False)

    def _emit(self, outputs: dict[str, bytes], stamp_ns: int, recv: float | None) -> None:
        """Publish one frame's messages (on the pacer's thread) and note its latency."""
        for key, data in outputs.items():
            self.output_pubs[key].publish(data)
        self.counts["frames_published"] += 1
        now = time.monotonic()
        if recv is not None:
            self._latency_s = now - recv
            self._recent_latency.append((now, self._latency_s))
        while self._recent_latency and self._recent_latency[0][0] < now - LATENCY_HORIZON_S:
            self._recent_latency.popleft()
        self._stamp_latency_s = (self.get_clock().now().nanoseconds - stamp_ns) * 1e-9

    def _on_publish_error(self, exc: Exception) -> None:
        self.get_logger().error(f"publishing an output failed: {exc!r}",
                                throttle_duration_sec=5.0)

    def destroy_node(self) -> None:
        """Stop the worker and any export, let the frames made go out (briefly), stop the pacer."""
        self._stopping = True
        exporter = getattr(self, "_exporter", None)
        if exporter is not None:
            self._export_stop.set()
            exporter.join(timeout=5.0)
        wake, worker = getattr(self, "_wake", None), getattr(self, "_worker", None)
        if wake is not None:  # both absent when __init__ failed before them
            wake.set()
        if (worker is not None and worker.is_alive()
                and threading.current_thread() is not worker):
            worker.join(timeout=5.0)
        pacer = getattr(self, "_pacer", None)
        if pacer is not None:
            pacer.drain(1.0)
            pacer.close()
        super().destroy_node()

    def _publish_frames(self, frames: list[Any]) -> None:
        """Hand every output of each frame (one window's) to the pacer; latched ones on change.

        The messages are serialized here, on the worker; the pacer only sends the bytes.
        """
        self.counts["windows"] += 1
        window = self.estimator.last_window
        if window is not None:
            self._window_s.append(window.wall_s)
            self._hand_frames = window.hand_frames
        self.window_first_stamps.append(frames[0].timestamp_ns)
        if self._shape_latch(frames[-1].betas):
            self._offsets = rc.shape_offsets(frames[-1])
            shape = rc.shape_outputs(frames[-1], self._names)
            for key, msg in shape.items():
                self._send(key, msg)
            self._set_description(shape["urdf"].data)
        for f in frames:
            outputs = self._frame_cdr(f, offsets=self._offsets, tf=self.publish_tf,
                                      joint_tf=self.publish_joint_tf,
                                      markers=self.publish_markers)
            stamp, recv = f.timestamp_ns, self._recv_wall.get(f.timestamp_ns)
            self._pacer.put(partial(self._emit, outputs, stamp, recv), frame=True)
        newest = self._last_published = frames[-1].timestamp_ns
        for s in [s for s in self._recv_wall if s <= newest]:
            del self._recv_wall[s]

    def _set_description(self, urdf_text: str) -> None:
        """`human_description_<id>`: the URDF as a parameter too (ROS4HRI's convention)."""
        self._live.set_internal(f"human_description_{self.body_id}", urdf_text,
                                "URDF of the body (as on the latched urdf topic).")
        if self._description_push is not None:
            self._description_push.offer(urdf_text)

    @property
    def frames_behind(self) -> int:
        """Poses whose frame is not published yet: queued, held, buffered or in the pacer.

        On /diagnostics; the soak samples it.
        """
        with self._lock:
            queued_poses = sum(kind == "pose" for kind, _ in self._queue) + len(self._held)
        return queued_poses + self.estimator.pending_frames + self._pacer.frames_waiting

    def publish_diagnostics(self, reset_reason: str = "") -> None:
        """Latency, buffer fill, drops, time per window on /diagnostics."""
        with self._lock:
            counts, queued = dict(self.counts), len(self._queue)
        win = list(self._window_s)
        now = time.monotonic()
        recent = [lat for t, lat in list(self._recent_latency) if t >= now - LATENCY_HORIZON_S]
        p50, p95 = (np.percentile(recent, [50, 95]).tolist() if recent else (0.0, 0.0))
        if self.rate_error:
            level, text = DiagnosticStatus.ERROR, self.rate_error
        elif reset_reason:
            level, text = DiagnosticStatus.WARN, f"reset: {reset_reason}"
        else:
            level, text = DiagnosticStatus.OK, "ok"
        status = diagnostic_status(
            f"{self.get_name()}: estimator", self.body_id, level, text,
            [*counts.items(), ("queued", queued),
             ("buffer_fill", self.estimator.buffer_fill), ("window", self.window),
             ("latency_s", self._latency_s), ("latency_p50_s", float(p50)),
             ("latency_p95_s", float(p95)), ("latency_frames", len(recent)),
             ("frames_behind", self.frames_behind),
             ("backend", "onnx" if isinstance(getattr(self.estimator, "denoiser", None),
                                              OnnxDenoiser) else "eager"),
             ("stamp_latency_s", self._stamp_latency_s),
             ("worker_busy_s", self.worker_busy_s),
             ("window_time_s_mean", float(np.mean(win)) if win else 0.0),
             ("window_time_s_max", float(np.max(win)) if win else 0.0),
             ("window_hand_frames", self._hand_frames),
             ("shape_changes", self.estimator.shape.changes),
             ("hands_waiting_extrinsic", len(self._hands_waiting)),
             *(self._description_push.counts.items() if self._description_push else ()),
             ("floor_z", "unset" if self._floor_z is None else self._floor_z)])
        self.output_pubs["diagnostics"].publish(diagnostic_array(self, status))


def main(args: list[str] | None = None) -> None:
    """Run the estimator node alone (console script `estimator_node`)."""
    spin_alone(EstimatorNode, lambda: MultiThreadedExecutor(num_threads=2), args)


if __name__ == "__main__":
    main()
