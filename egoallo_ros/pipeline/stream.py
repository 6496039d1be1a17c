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

"""Streaming estimation: the offline sampler driven over a sliding buffer of 30 Hz CPF poses.

Every `hop` new frames the last `window` frames are sampled again. The frames already emitted in
that window are pinned (inpainting in the sampler), so new frames continue the published ones
without a jump; only frames not yet emitted are returned. Nothing here knows about ROS.

The loop lives here, once: `feed` one pose at a time (it runs the window when a hop is full and
returns the new frames) and `flush` when the stream ends or breaks, so the frames short of a hop
are emitted too and no accepted pose is left without its frame. The estimator node, process-bag
and the benchmarks all drive it this way.

The body keeps one shape (`ShapeHold`): each window's sampled β only updates a running mean,
and the frames are posed with a held β that changes only when that mean's bone lengths or
height move beyond `shape_tolerance_m` — so a stream's bones and height are constant and the
latched URDF goes out once per body.

Hand observations (`push_hand`, camera frame, with `set_T_camera_cpf`) join the guidance of
every window they fall in, matched to its frames as offline does (§8.2,
`hands.observations.correspond`).
They usually arrive later than the poses (detection is slower than the head stream), so the
newest frames of a window often have none: the frames a window emits are guided by whatever
had arrived when it ran. Aria MPS wrists and palms (`push_wrist`, device frame, with
`set_T_device_cpf`) join the same way, matched to the frames as offline does
(`hands.observations.aria_wrists_along`); a window with them guides in aria_wrist_only mode, or
aria_hamer when it has image hands too (`guidance.params.hand_mode`).

Low latency (`LOW_LATENCY`, the teleoperation preset): a hop of 2, so frames come two at a
time as the poses do, never in a burst, once a stream has started. Its first window waits
for a full window of poses (`first_window` = 32, ≈ 1 s): sampled over the first 4 poses, as
it was, the start was far off (legs 0.85 m on a held-out standing clip with step 21,962) and
every later frame continued it, pinned and guided against it, so on 16 held-out 128-frame
slices the stream scored 151 mm against 86 mm with the full first window. A frame sampled as
the newest of its window has no later head motion to go on (the gait phase is read from it),
so the `lookahead` = 2 newest frames of each window stay provisional: sampled, not emitted,
re-sampled by the next sample.
They are never published (no corrections topic): a consumer would have to undo a pose it
already acted on. Each frame thus arrives 2–3 poses (≈ 0.08 s) plus one window after its
pose. Such a window must cost well under two pose periods, so it is cheap everywhere it can
be: every second window samples (`sample_every` = 2), with one network call over up to 64
frames (the pinned published frames carry the context; 32 scored 5.2 ± 1.2 mm worse on 32
held-out slices, 128 no better than 64); the window between two samples only poses
the next 2 of the last sample's provisional frames, which have seen 0–1 later poses instead of
2–3. On 16 held-out slices a lookahead of 3 was no more accurate (+0.3 ± 2.1 mm paired for 2)
for a pose period more latency; at a 64-frame window 4 was 3.1 ± 2.4 mm better than 3.
With one call there is no later step for inpainting to act through, so each sample's new
frames take over its miss on the last published frame, fading by `seam_decay` per frame
(`diffusion/sampler.py`): no step at the seams. A warm start (t_restart < 1000) would begin
from the last sample's provisional frames (`diffusion/fast.py`), but t = 200–600 froze the
motion on a held-out walk (254–264 mm MPJPE against 146 mm for two calls from t = 1000), so
the preset restarts from noise. Body guidance
`"live"` runs a few LM iterations over only the frames up to the next sample, the two
published frames before them held fixed (`guide(..., fixed_frames=...)`), with its own
skating term (`guidance.params.SKATING["streamed"]`): gated by each foot's height above the
floor, so only the feet that stand are held to the published ones. Ungated, the feet the prior
lifts were dragged back wherever it predicted contact: at the post phase's weight they froze on
locomotion (607 vs 57 mm on a held-out walk), and at the lightest weight that skated no more
than offline post guidance (25) the legs were 88 mm off against 84 gated at 80
(step 27,785). With the better prior of step 36,993 even the gated term at 100 dragged the walks
the prior had right, so its weight is now 30 (numbers at `LOW_LATENCY`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
import math
import time

import numpy as np
import torch

from egoallo_ros.body.model import BodyModel, ShapedBody
from egoallo_ros.body.urdf import height_proxy
from egoallo_ros.diffusion.fast import FastSamplerConfig, sample_fast
from egoallo_ros.diffusion.sampler import SamplerConfig
from egoallo_ros.guidance.observations import AriaWristObservations, HandObservations
from egoallo_ros.guidance.optimizer import guide, make_guidance
from egoallo_ros.guidance.params import GuidanceParams, hand_mode, MODE_ALIASES, SKATING
from egoallo_ros.hands.observations import (
    aria_wrists_along,
    correspond,
    TimedHand,
    to_guidance,
)
from egoallo_ros.io.aria import WristPalmSamples
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.state import DenoiseState
from egoallo_ros.pipeline.estimate import load_default_denoiser, local_quats_of


#: Guidance modes that consume image hand observations.
HAND_MODES = ("hamer_wrist", "hamer_reproj2")
#: Detections further than this from every frame of a window are ignored.
_HAND_MAX_DT_NS = 50_000_000
#: Where the estimator node and process-bag take hand observations from (with hand guidance
#: on): the image node's detections (`push_hand`), the Aria MPS wrists (`push_wrist`), or both.
HAND_SOURCES = ("images", "mps", "both")
#: Largest magnitude a value may have to cross into float32 (the sampler's dtype) unharmed.
_FLOAT32_MAX = float(np.finfo(np.float32).max)
#: The speed check never asks for less than this distance (tracking noise over 1 ms steps).
_MIN_JUMP_S = 0.01
#: Published frames held fixed before the emitted ones in "live" guidance: the velocity
#: smoothness term spans three frames, so two carry every seam residual.
_LIVE_CONTEXT = 2
#: Sampled β go to `ShapeHold` in batches of at least this many frames (one hop-16 window):
#: its bone-length test shapes the body model once per batch, not once per 2-frame window.
_SHAPE_BATCH = 16


def _cat_frames(a: DenoiseState, b: DenoiseState) -> DenoiseState:
    """The frames of `a` then those of `b` (both (S, ·, …))."""
    if not b.betas.shape[1]:
        return a
    if not a.betas.shape[1]:
        return b
    hand_rotmats = None
    if a.hand_rotmats is not None and b.hand_rotmats is not None:
        hand_rotmats = torch.cat((a.hand_rotmats, b.hand_rotmats), dim=1)
    return DenoiseState(torch.cat((a.betas, b.betas), dim=1),
                        torch.cat((a.body_rotmats, b.body_rotmats), dim=1),
                        torch.cat((a.contacts, b.contacts), dim=1), hand_rotmats)


def float32_safe(values: np.ndarray | float) -> bool:
    """True when every value is finite in float64 *and* after the cast to float32."""
    a = np.asarray(values, dtype=np.float64)
    return bool(np.all(np.isfinite(a)) and np.all(np.abs(a) <= _FLOAT32_MAX))


@dataclass
class GateResult:
    """What `ContinuityGate.offer` decided for one pose."""

    #: Poses to pass on, in order (usually the offered one; several when a restart is adopted).
    accepted: list[tuple[int, np.ndarray]]
    #: A new stream begins with `accepted[0]`: reset whatever follows the stream.
    restart: bool
    #: Drop reasons of the poses discarded by this call (the offered one or held ones).
    dropped: list[str]


class GapCounter:
    """Count poses lost from a stream of stamps (the pose node's input, the estimator's).

    Each step is taken from the last stamp that came; a step back counts nothing. A step beyond
    `factor` periods and at most `max_step_ns` (beyond, it is a break, not a loss) is one gap
    of round(step / period) − 1 missing poses, at least one. The period is `period_ns` where
    the rate is known (the estimator's input: the pose node's exact grid), else the median of
    the last `history` steps (a device runs at any rate), refreshed every `history // 4` steps
    so the count costs almost nothing at 1 kHz.
    """

    def __init__(self, max_step_ns: int, period_ns: float | None = None, factor: float = 1.5,
                 history: int = 128) -> None:
        """Count gaps up to `max_step_ns`, against `period_ns` or the measured one."""
        self.max_step_ns, self.factor = max_step_ns, factor
        self._period_ns = period_ns
        self._median: float | None = period_ns
        self._steps: deque[int] = deque(maxlen=history)
        self._refresh = max(history // 4, 1)
        self._since = 0
        self._last: int | None = None
        self.gaps = 0
        self.missing = 0

    def add(self, stamp_ns: int) -> None:
        """Take the next stamp of the stream."""
        last, self._last = self._last, stamp_ns
        if last is None or stamp_ns <= last:
            return
        step = stamp_ns - last
        if self._median is not None and self.factor * self._median < step <= self.max_step_ns:
            self.gaps += 1
            self.missing += max(1, round(step / self._median) - 1)
        if self._period_ns is not None:
            return
        self._steps.append(step)
        self._since += 1
        if self._median is None or self._since >= self._refresh:
            self._median, self._since = float(np.median(self._steps)), 0

    def reset(self) -> None:
        """Forget the last stamp (a stream restart: the step across it is no loss)."""
        self._last = None


class ContinuityGate:
    """Pass a pose stream that is continuous in time and space; adopt a break only once confirmed.

    Why: one bad stamp or position must not be adopted (a +3 h stamp would make every later good
    pose look backwards; a 1 km teleport would move the body), yet a real break (a device
    reboot, `play --loop`, a tracking gap, relocalisation) must be followed. A pose that breaks
    continuity (stamp not later, step outside [min_step, max_step], speed above `max_speed`) is
    held; once `confirm` held poses are continuous among themselves, the stream restarts on
    them. A pose continuous with the old stream instead discards what is held (counted drops).
    """

    def __init__(self, min_step_ns: int, max_step_ns: int, max_speed_mps: float,
                 confirm: int) -> None:
        """Steps in [min_step_ns, max_step_ns] and speeds up to max_speed_mps are continuous."""
        if not 0 < min_step_ns <= max_step_ns or max_speed_mps <= 0 or confirm < 1:
            raise ValueError("ContinuityGate needs 0 < min_step <= max_step, max_speed > 0 "
                             "and confirm >= 1")
        self.min_step_ns, self.max_step_ns = min_step_ns, max_step_ns
        self.max_speed_mps, self.confirm = max_speed_mps, confirm
        self._last: tuple[int, np.ndarray] | None = None
        self._held: list[tuple[str, tuple[int, np.ndarray]]] = []

    @property
    def last_stamp(self) -> int | None:
        """Stamp of the newest accepted pose."""
        return None if self._last is None else self._last[0]

    @property
    def held(self) -> int:
        """Poses held, waiting for a break to be confirmed."""
        return len(self._held)

    def reset(self) -> None:
        """Forget the stream; the next pose starts a new one."""
        self._last, self._held = None, []

    def expire(self) -> list[str]:
        """Discard the held poses (the stream went idle before confirming them); their reasons."""
        dropped = [why for why, _ in self._held]
        self._held = []
        return dropped

    def _break(self, prev: tuple[int, np.ndarray], stamp: int, T: np.ndarray) -> str | None:
        step = stamp - prev[0]
        if step == 0:
            return "duplicate_stamp"
        if step < 0:
            return "stamp_backwards"
        if not self.min_step_ns <= step <= self.max_step_ns:
            return "stamp_step"
        jump = float(np.linalg.norm(T[4:] - prev[1][4:]))
        if jump > self.max_speed_mps * max(step * 1e-9, _MIN_JUMP_S):
            return "implausible_speed"
        return None

    def offer(self, stamp: int, T: np.ndarray) -> GateResult:
        """Decide about one (already validated) pose: pass it, hold it, or drop it."""
        if self._last is None:
            self._last = (stamp, T)
            return GateResult([(stamp, T)], False, [])
        why = self._break(self._last, stamp, T)
        if why is None:
            self._last = (stamp, T)
            return GateResult([(stamp, T)], False, self.expire())
        if why == "duplicate_stamp":
            return GateResult([], False, [why])
        dropped: list[str] = []
        if self._held:
            chain = self._break(self._held[-1][1], stamp, T)
            if chain == "duplicate_stamp":
                return GateResult([], False, [chain])
            if chain is not None:
                dropped = self.expire()
        self._held.append((why, (stamp, T)))
        if len(self._held) < self.confirm:
            return GateResult([], False, dropped)
        poses = [p for _, p in self._held]
        self._held = []
        self._last = poses[-1]
        return GateResult(poses, True, dropped)


class ShapeHold:
    """One body shape for a stream: sampled β averaged over recent windows, held with hysteresis.

    Why: each window samples its own β, and the frames' bones and height would follow it
    (up to 6 cm of shin over 11 s of the demo bag). The held β starts at the first window's.
    It is replaced by the mean β of the windows of the last `horizon` frames only when that
    mean puts a bone length or the height further from the held body than `tolerance_m` plus
    twice the standard error of the difference (the windows' own scatter, over the windows
    behind each side): a confident, lasting difference — a different wearer, or a held shape
    from a single outlying window — not the window-to-window scatter of one wearer.
    """

    def __init__(self, body_model: BodyModel, tolerance_m: float, horizon: int) -> None:
        """Bones or height moving by more than `tolerance_m` (m) re-shape the body."""
        if tolerance_m <= 0 or horizon < 1:
            raise ValueError("ShapeHold needs tolerance_m > 0 and horizon >= 1")
        self._body_model, self.tolerance_m, self.horizon = body_model, tolerance_m, horizon
        #: (frames, β (16,), size (52,)) of the windows of the last `horizon` frames.
        self._recent: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        #: (16,) the held β; None before the first window.
        self.betas: np.ndarray | None = None
        self._held_size = np.zeros(52)
        self._held_windows = 0
        #: Times the held β changed after the first (a re-shaped body).
        self.changes = 0

    def size(self, betas: np.ndarray) -> np.ndarray:
        """(52,) the 51 bone lengths and the standing height (m) of a body with β (16,)."""
        with torch.inference_mode():
            shaped = self._body_model.with_shape(torch.as_tensor(betas, dtype=torch.float32))
            offsets = shaped.t_parent_joint.double().numpy()
        return np.append(np.linalg.norm(offsets, axis=-1), height_proxy(offsets))

    def update(self, betas: np.ndarray) -> bool:
        """Add one window's sampled β (F, 16) of its F new frames; True if the held β changed."""
        frames, window_mean = len(betas), np.asarray(betas, dtype=np.float64).mean(axis=0)
        if not frames or not float32_safe(window_mean):
            return False
        self._recent.append((frames, window_mean, self.size(window_mean)))
        while sum(n for n, _, _ in self._recent) - self._recent[0][0] >= self.horizon:
            self._recent.popleft()
        if self.betas is None:
            self._hold(window_mean, self.size(window_mean), 1)
            return True
        n = len(self._recent)
        if sum(f for f, _, _ in self._recent) < self.horizon or n < 2:
            return False
        weights = np.array([f for f, _, _ in self._recent], dtype=np.float64)
        sizes = np.stack([s for _, _, s in self._recent])
        scatter = sizes.std(axis=0, ddof=1)
        margin = self.tolerance_m + 2.0 * scatter * np.sqrt(1.0 / self._held_windows + 1.0 / n)
        if not np.any(np.abs(np.average(sizes, axis=0, weights=weights) - self._held_size)
                      > margin):
            return False
        mean = np.average(np.stack([b for _, b, _ in self._recent]), axis=0, weights=weights)
        self._hold(mean, self.size(mean), n)
        self.changes += 1
        return True

    def _hold(self, betas: np.ndarray, size: np.ndarray, windows: int) -> None:
        self.betas, self._held_size, self._held_windows = betas.copy(), size, windows


#: StreamConfig.guidance values.
GUIDANCE_MODES = ("off", "post", "inner", "live")


@dataclass(frozen=True)
class StreamConfig:
    """Streaming settings: a window of 128 frames re-sampled every `hop` frames."""

    window: int = 128
    hop: int = 16
    #: Newest frames of each window kept provisional: sampled, neither emitted nor pinned, so
    #: an emitted frame has seen this many later poses (flush emits them too).
    lookahead: int = 0
    #: Frames a fresh stream (a start or a reset) buffers before its first window, at least
    #: hop + lookahead and at most `window`. A window of a few frames is far from the
    #: 128-frame windows the prior trained on, and every later frame continues the ones it
    #: published (pinned, guided against them), so a bad start lingers for seconds. 0: one
    #: hop (+ lookahead). For these windowed settings a full window (≈ 4.3 s before the first
    #: frame) was 5.9 ± 1.7 mm better on 16 held-out 256-frame slices, 64 frames 4.5 ± 1.2
    #: better; the preset keeps one hop, the low-latency preset waits for its full window.
    first_window: int = 0
    #: Steps of a window with nothing to warm-start from (the first after a reset).
    steps: int = 10
    num_samples: int = 1
    seed: int = 0
    #: "off", "post" (body-only LM guidance on each window's result) or "inner" (also at
    #: every denoising step); both cost ~20 LM iterations over the whole window (see the
    #: README). "live": `guidance_iters` iterations over only the frames a window emits.
    guidance: str = "off"
    #: LM iterations of "live" guidance.
    guidance_iters: int = 4
    #: Weight of "live" guidance's height-gated skating term (`SKATING["streamed"]`'s own).
    live_skate_weight: float = SKATING["streamed"].weight
    #: Warm start (see `diffusion/fast.py`): later windows restart from the published frames,
    #: noised to `t_restart`, with `warm_steps` network calls. At t = 1000 (pure noise) only the
    #: short schedule is kept: a restart at t = 400 or 700 carried the first window's arms
    #: through the stream (held-out L = 256: 175 mm, arms 236, against 157 mm, arms 187, at
    #: t = 1000, the offline sampler's 157 / 169).
    warm_start: bool = True
    warm_steps: int = 4
    t_restart: int = 1000
    #: Seam correction (`sampler.sample`'s seam_decay): 0 is plain inpainting.
    seam_decay: float = 0.0
    #: Windows per network sample: the windows between emit the next frames of the last
    #: sample's provisional ones (guided and posed), so it needs (sample_every − 1)·hop ≤
    #: lookahead. 1: every window samples.
    sample_every: int = 1
    #: Guidance mode of windows with hand observations (`push_hand`): "hamer_wrist" (hand
    #: pose + wrist) or "hamer_reproj2" (+ keypoint reprojection). Others use "no_hands".
    hand_mode: str = "hamer_wrist"
    #: The held body shape changes only when the windows of the last `shape_horizon` frames
    #: put a bone length or the height further away than this (m) plus their own scatter
    #: (`ShapeHold`); 225 frames = 7.5 s at 30 Hz.
    shape_tolerance_m: float = 0.05
    shape_horizon: int = 225

    def __post_init__(self) -> None:
        """Reject settings that cannot stream."""
        if not 1 <= self.hop <= self.window:
            raise ValueError(f"hop must be in [1, window={self.window}], got {self.hop}")
        if not 0 <= self.lookahead <= self.window - self.hop:
            raise ValueError(f"lookahead must be in [0, window - hop = "
                             f"{self.window - self.hop}], got {self.lookahead}")
        if (self.steps < 1 or self.num_samples < 1 or self.warm_steps < 1
                or self.guidance_iters < 1):
            raise ValueError("steps, warm_steps, num_samples and guidance_iters must be ≥ 1")
        if not 1 <= self.sample_every or (self.sample_every - 1) * self.hop > self.lookahead:
            raise ValueError(f"sample_every must be >= 1 with (sample_every - 1) * hop <= "
                             f"lookahead, got {self.sample_every}")
        if not 0.0 <= self.live_skate_weight < math.inf:
            raise ValueError(f"live_skate_weight must be finite and >= 0, got "
                             f"{self.live_skate_weight}")
        if not 0.0 <= self.seam_decay < 1.0:
            raise ValueError(f"seam_decay must be in [0, 1), got {self.seam_decay}")
        if self.first_window < 0:
            raise ValueError(f"first_window must be >= 0, got {self.first_window}")
        if not self.shape_tolerance_m > 0 or self.shape_horizon < 1:
            raise ValueError("shape_tolerance_m must be > 0 and shape_horizon >= 1")
        if not 1 <= self.t_restart <= 1000:
            raise ValueError(f"t_restart must be in [1, 1000], got {self.t_restart}")
        if self.guidance not in GUIDANCE_MODES:
            raise ValueError(f"guidance must be one of {GUIDANCE_MODES}, got {self.guidance!r}")
        if MODE_ALIASES.get(self.hand_mode, self.hand_mode) not in HAND_MODES:
            raise ValueError(f"hand_mode must be one of {HAND_MODES}, got {self.hand_mode!r}")

    @property
    def startup_frames(self) -> int:
        """Frames a fresh stream buffers before its first window (`first_window`, bounded)."""
        return min(max(self.first_window, self.hop + self.lookahead), self.window)

    @property
    def fast(self) -> FastSamplerConfig:
        """The sampler settings these streaming settings imply."""
        return FastSamplerConfig(steps=self.warm_steps, t_restart=self.t_restart,
                                 cold_steps=self.steps, warm_start=self.warm_start,
                                 seam_decay=self.seam_decay)


#: Teleoperation: after a start-up of 32 poses (≈ 1 s), two frames every two poses, each 2–3
#: poses late, never a burst (module docstring). One network call from t = 1000 every second
#: window over up to 64 frames, the seam carried over (seam_decay 0.7: at 0.9 the old miss
#: lingered and the frames lagged their own window's estimate, 6.0 ± 0.8 mm worse on 48 val
#: slices); live guidance with the height-gated "streamed" skating term and one LM iteration
#: (a second changed nothing measurable). On 32 held-out 128-frame slices (step 31,785,
#: skating weight 100): 67.9 mm, foot skate 0.27 (offline + post guidance: 44.9 mm, 0.31;
#: mocap 0.73); step 36,993: 70.2 mm, 0.28 (offline 35.2, 0.33); on 24 slices with step
#: 36,993, weight 30 (now): 60.0 mm, 0.59 against weight 100's 66.5, 0.22 (unguided 59.6,
#: 1.89; mocap 0.81); on 48 slices with step 42,121: 52.3 mm, 0.53 (offline + post
#: guidance: 33.4 mm, 0.37); step 45,721: 49.7 mm, 0.52 (34.0, 0.38); the soup
#: `checkpoints_47996` (now): 48.0 mm, 0.52 (33.3, 0.36) (README).
LOW_LATENCY = StreamConfig(window=64, hop=2, lookahead=2, first_window=32, steps=10,
                           warm_steps=1, t_restart=1000, seam_decay=0.7, sample_every=2,
                           guidance="live", guidance_iters=1)
#: The estimator's `stream_mode` → its preset, whose settings are the defaults of the node's
#: window, hop, lookahead, steps, warm_start, warm_steps, t_restart, guidance, guidance_iters,
#: live_skate_weight and seam_decay parameters.
STREAM_PRESETS: dict[str, StreamConfig] = {"windowed": StreamConfig(), "low_latency": LOW_LATENCY}


@dataclass(frozen=True)
class FrameEstimate:
    """One output frame (numpy float64), stamped with the input pose's stamp."""

    timestamp_ns: int
    #: (7,) wxyz_xyz CPF pose of this frame.
    T_world_cpf: np.ndarray
    #: (7,) wxyz_xyz body root (pelvis) pose.
    T_world_root: np.ndarray
    #: (51, 4) wxyz local joint rotations: 21 body, 15 left hand, 15 right hand.
    local_quats: np.ndarray
    #: (51, 7) wxyz_xyz world poses of joints 1..51.
    Ts_world_joint: np.ndarray
    #: (52, 3) world joint positions, pelvis first.
    joints_world: np.ndarray
    #: (16,) body shape coefficients: the stream's held β (`ShapeHold`), not the window's.
    betas: np.ndarray
    #: (21,) raw predicted contact values.
    contacts: np.ndarray
    #: Index of the window that produced this frame.
    window_index: int


@dataclass(frozen=True)
class WindowRun:
    """What the last window did: for diagnostics and benchmarks, never for the estimates."""

    #: Stamp of the newest pose in the buffer when it ran.
    stamp_ns: int
    wall_s: float
    cpu_s: float
    #: Poses in the buffer (window + 1 once full).
    buffer_fill: int
    frames: int
    #: Frames of the window that had a hand observation (either side).
    hand_frames: int
    #: Frames of the window that had a confident MPS wrist (either side).
    wrist_frames: int = 0


class StreamingEstimator:
    """A sliding buffer of CPF poses and the windowed sampler over it."""

    def __init__(self, denoiser: Denoiser | None = None, body_model: BodyModel | None = None,
                 config: StreamConfig = StreamConfig()) -> None:
        """Load the shipped defaults for whatever is not given.

        `denoiser` is any backend of `egoallo_ros.model.backends` (eager, ONNX Runtime, device).
        """
        self.config = config
        self._denoiser = denoiser if denoiser is not None else load_default_denoiser()
        self._body_model = body_model if body_model is not None else BodyModel.load()
        self._generator = torch.Generator().manual_seed(config.seed)
        self._floor_z = 0.0
        # window + 1 poses give window frames.
        self._stamps: deque[int] = deque(maxlen=config.window + 1)
        self._poses: deque[np.ndarray] = deque(maxlen=config.window + 1)
        self._emitted: dict[int, np.ndarray] = {}  # stamp → packed x₀ (S, D) of emitted frames
        #: stamp → packed x₀ (S, D) the last window sampled for its provisional frames.
        self._provisional: dict[int, np.ndarray] = {}
        self._new_frames = 0
        self._window_index = 0
        #: Windows since the last one that sampled (`sample_every`).
        self._since_sample = 0
        self._hands: deque[TimedHand] = deque(maxlen=4 * (config.window + 1))
        self._T_camera_cpf: np.ndarray | None = None
        self._hand_frames = 0
        #: MPS rows (stamp, (2, 10): confidence, wrist, palm, palm normal per side).
        self._wrists: deque[tuple[int, np.ndarray]] = deque(maxlen=4 * (config.window + 1))
        self._T_device_cpf: np.ndarray | None = None
        self._wrist_frames = 0
        #: The stream's body shape; kept over `reset` (the same wearer).
        self.shape = ShapeHold(self._body_model, config.shape_tolerance_m, config.shape_horizon)
        #: (F, 16) sampled β of emitted frames not yet given to `shape`.
        self._shape_rows: list[np.ndarray] = []
        #: The body model shaped with the held β (reshaped only when `shape` changes it).
        self._shaped: ShapedBody | None = None
        #: The last window run (None before the first).
        self.last_window: WindowRun | None = None

    @property
    def body_model(self) -> BodyModel:
        """The body model the estimates are posed with."""
        return self._body_model

    @property
    def buffer_fill(self) -> int:
        """Poses in the buffer (at most window + 1)."""
        return len(self._poses)

    def set_floor_z(self, z: float) -> None:
        """Floor height in the world frame (subtracted for conditioning only)."""
        if not float32_safe(z):
            raise ValueError(f"floor height must be finite in float32, got {z}")
        self._floor_z = float(z)

    def reset(self) -> None:
        """Forget the buffer and what was emitted (e.g. after a tracking gap).

        Hand observations and MPS wrists stay: they are matched by stamp, and those that
        arrived ahead of the poses after the gap are still needed. The held body shape stays
        too: a gap or a clock step does not change the wearer.
        """
        self._stamps.clear()
        self._poses.clear()
        self._emitted.clear()
        self._provisional.clear()
        self._new_frames = 0
        self._since_sample = 0

    def set_T_camera_cpf(self, T_camera_cpf: np.ndarray) -> None:
        """The CPF → camera extrinsic (7,) wxyz_xyz the hand observations need."""
        T = np.asarray(T_camera_cpf, dtype=np.float64).reshape(7)
        if not float32_safe(T):
            raise ValueError("T_camera_cpf has NaN or Inf")
        self._T_camera_cpf = T

    def push_hand(self, hand: TimedHand) -> None:
        """Add one side's detection (camera frame); used by the windows that cover its stamp."""
        if hand.side not in ("left", "right"):
            raise ValueError(f"hand side must be left or right, got {hand.side!r}")
        for name, shape in (("T_camera_wrist", (7,)), ("hand_quats", (15, 4)),
                            ("keypoints", (21, 3))):
            value = np.asarray(getattr(hand, name))
            if value.shape != shape or not float32_safe(value):
                raise ValueError(f"hand {name} must be finite {shape}, got {value.shape}")
        self._hands.append(hand)

    def _hand_observations(self, stamps: list[int]) -> HandObservations | None:
        """The window's hand observations (T frames), or None when no frame has one."""
        if self._T_camera_cpf is None or not self._hands:
            return None
        lo, hi = stamps[0] - _HAND_MAX_DT_NS, stamps[-1] + _HAND_MAX_DT_NS
        hands = sorted((h for h in self._hands if lo <= h.stamp_ns <= hi),
                       key=lambda h: h.stamp_ns)
        if not hands:
            return None
        frames = correspond(np.asarray(stamps, dtype=np.int64), hands, check_rate=False)
        self._hand_frames = sum(a is not None or b is not None for a, b in frames)
        if not self._hand_frames:
            return None
        return to_guidance(frames, self._T_camera_cpf)

    def set_T_device_cpf(self, T_device_cpf: np.ndarray) -> None:
        """The CPF → device extrinsic (7,) wxyz_xyz the MPS wrists need (they are device-frame)."""
        T = np.asarray(T_device_cpf, dtype=np.float64).reshape(7)
        if not float32_safe(T):
            raise ValueError("T_device_cpf has NaN or Inf")
        self._T_device_cpf = T

    def push_wrist(self, stamp_ns: int, confidence: np.ndarray, wrist: np.ndarray,
                   palm: np.ndarray, palm_normal: np.ndarray) -> None:
        """Add one MPS wrist/palm row (device frame); used by the windows that cover its stamp.

        confidence (2,) left, right (-1: not tracked); wrist, palm (2, 3) m; palm_normal (2, 3)
        unit, NaN where unknown (v1 files: such a side never guides).
        """
        row = np.concatenate([np.asarray(confidence, dtype=np.float64).reshape(2, 1),
                              np.asarray(wrist, dtype=np.float64).reshape(2, 3),
                              np.asarray(palm, dtype=np.float64).reshape(2, 3),
                              np.asarray(palm_normal, dtype=np.float64).reshape(2, 3)], axis=1)
        normal = row[:, 7:]
        if not float32_safe(row[:, :7]) or not float32_safe(normal[~np.isnan(normal)]):
            raise ValueError("MPS wrist/palm row has Inf, or NaN outside the palm normals")
        self._wrists.append((int(stamp_ns), row))

    def _wrist_observations(self, window: CpfTrajectory) -> AriaWristObservations | None:
        """The window's confident MPS wrists (T frames, world), or None when no frame has one."""
        if self._T_device_cpf is None or not self._wrists:
            return None
        stamps = window.timestamps_ns
        lo, hi = stamps[1] - _HAND_MAX_DT_NS, stamps[-1] + _HAND_MAX_DT_NS
        rows = sorted((r for r in self._wrists if lo <= r[0] <= hi), key=lambda r: r[0])
        if not rows:
            return None
        a = np.stack([r for _, r in rows])
        samples = WristPalmSamples(np.array([t for t, _ in rows], dtype=np.int64), a[..., 0],
                                   a[..., 1:4], a[..., 4:7], a[..., 7:10])
        aria = aria_wrists_along(samples, stamps, window.T_world_cpf, self._T_device_cpf)
        assert isinstance(aria, AriaWristObservations)
        self._wrist_frames = int(aria.valid.any(dim=-1).sum())
        return aria if self._wrist_frames else None

    @property
    def denoiser(self) -> Denoiser:
        """The network backend the windows call."""
        return self._denoiser

    def set_denoiser(self, denoiser: Denoiser) -> None:
        """Swap the backend between windows (the same network, e.g. eager → ONNX Runtime)."""
        if denoiser.config != self._denoiser.config:
            raise ValueError("set_denoiser needs a backend of the same network config")
        self._denoiser = denoiser

    @property
    def pending_frames(self) -> int:
        """Frames buffered that no window has emitted yet."""
        return self._new_frames

    def _guide_live(self, state: DenoiseState, first_new: int,
                    stamps: list[int]) -> DenoiseState:
        """`state` (S, N, …) up to the next sample's frames, guided from `first_new` on.

        The LM sees only those frames and up to `_LIVE_CONTEXT` published ones before them,
        so its cost follows the hop, not the window.
        """
        lo = max(first_new - _LIVE_CONTEXT, 0)
        hands = self._hand_observations(stamps[lo:])
        mode = "no_hands" if hands is None else self.config.hand_mode
        params = replace(GuidanceParams.defaults(mode, "post", skating="streamed"),
                         max_iters=self.config.guidance_iters,
                         skate_weight=self.config.live_skate_weight)
        T_world_cpf = torch.from_numpy(np.stack(list(self._poses)[1 + lo:1 + len(stamps)]))
        guided, _ = guide(self._body_model, T_world_cpf, state.apply(lambda x: x[:, lo:]),
                          params, hands=hands, fixed_frames=first_new - lo,
                          floor_z=self._floor_z)
        return _cat_frames(state.apply(lambda x: x[:, :lo]), guided)

    def _held_shape(self, betas: np.ndarray) -> ShapedBody:
        """Give the new frames' sampled β (F, 16) to `shape`; the body with the held β."""
        self._shape_rows.append(betas)
        if self.shape.betas is None or sum(len(b) for b in self._shape_rows) >= _SHAPE_BATCH:
            if self.shape.update(np.concatenate(self._shape_rows)):
                self._shaped = None
            self._shape_rows = []
        if self._shaped is None:
            assert self.shape.betas is not None
            with torch.inference_mode():
                self._shaped = self._body_model.with_shape(
                    torch.as_tensor(self.shape.betas, dtype=torch.float32))
        return self._shaped

    def feed(self, timestamp_ns: int, T_world_cpf: np.ndarray,
             defer: bool = False) -> list[FrameEstimate]:
        """Append one 30 Hz CPF pose (7,) wxyz_xyz; the frames of the window it completes.

        Stamps must increase. Usually no window is due and the list is empty. `defer`
        (back-pressure: the caller has more poses waiting) postpones a due window while fewer
        than `window // 2` frames wait, so one window then emits several hops: fewer windows
        per frame, every frame still emitted and pinned to the ones before.
        """
        self._push(timestamp_ns, T_world_cpf)
        if defer and self._emitted and self._new_frames < self.config.window // 2:
            return []
        return self._run_window() if self._due() else []

    def flush(self) -> list[FrameEstimate]:
        """Emit the frames no window has covered yet (end of a stream, or before a reset).

        Empty when there are none; a later `feed` continues from them as from any window.
        """
        if len(self._poses) < 2 or not self._new_frames:
            return []
        return self._run_window(final=True)

    def _push(self, timestamp_ns: int, T_world_cpf: np.ndarray) -> None:
        T = np.asarray(T_world_cpf, dtype=np.float64).reshape(7)
        if not float32_safe(T):
            raise ValueError("CPF pose has NaN or Inf (in float64 or float32)")
        if self._stamps and timestamp_ns <= self._stamps[-1]:
            raise ValueError(f"stamp {timestamp_ns} does not follow {self._stamps[-1]}")
        self._stamps.append(int(timestamp_ns))
        self._poses.append(T)
        if len(self._poses) >= 2:
            self._new_frames += 1

    def _due(self) -> bool:
        """A window is due: `hop` new frames, or the first frames of a fresh buffer."""
        if len(self._poses) < 2:
            return False
        if not self._emitted:
            return self._new_frames >= self.config.startup_frames
        return self._new_frames >= self.config.hop + self.config.lookahead

    def _sample(self, stamps: list[int], Ts: torch.Tensor, prefix_rows: list[np.ndarray],
                guess_rows: list[np.ndarray]) -> DenoiseState:
        """The window sampled (S, N, …): the emitted frames pinned, warm from the last sample."""
        prefix = (torch.as_tensor(np.stack(prefix_rows, axis=1), dtype=torch.float32)
                  if prefix_rows else None)
        guess = (torch.as_tensor(np.stack(guess_rows, axis=1), dtype=torch.float32)
                 if guess_rows else None)
        # The buffer never holds more than one window: no overlap, so no second, truncated
        # window over its last frames (a third more network work for less context).
        cfg = SamplerConfig(steps=self.config.steps, window=self.config.window, overlap=0)
        guidance = None
        if self.config.guidance in ("post", "inner"):
            window = CpfTrajectory(np.array(self._stamps, dtype=np.int64),
                                   np.stack(self._poses), self._floor_z)
            hands = self._hand_observations(stamps)
            aria = self._wrist_observations(window)
            guidance = make_guidance(self._body_model, window, hands=hands, aria=aria,
                                     mode=hand_mode(hands is not None, aria is not None,
                                                    self.config.hand_mode))
        return sample_fast(self._denoiser, Ts, self._floor_z, self.config.num_samples, cfg,
                           self._generator, guidance=guidance,
                           guidance_inner=self.config.guidance == "inner",
                           guidance_post=guidance is not None, x_0_prefix=prefix,
                           fast=self.config.fast, x_0_guess=guess)

    def _run_window(self, final: bool = False) -> list[FrameEstimate]:
        """Sample the buffer's window and return the frames not emitted before, in order.

        All but the `lookahead` newest of them, unless `final`. Between samples (with
        `sample_every` > 1) the frames come from the last sample's provisional ones instead.
        """
        wall, cpu = time.perf_counter(), time.process_time()
        self._hand_frames = self._wrist_frames = 0
        stamps = list(self._stamps)[1:]
        Ts = torch.as_tensor(np.stack(self._poses), dtype=torch.float32)
        prefix_rows = []
        for s in stamps:
            if s not in self._emitted:
                break
            prefix_rows.append(self._emitted[s])
        first_new = len(prefix_rows)
        end = len(stamps) if final else len(stamps) - self.config.lookahead
        guess_rows = []
        for s in stamps[first_new:]:
            if s not in self._provisional:
                break
            guess_rows.append(self._provisional[s])
        self._since_sample += 1
        if (not final and prefix_rows and self._since_sample < self.config.sample_every
                and len(guess_rows) >= end - first_new):
            # What the last sample (and its live guidance) made of these frames, seen then
            # with fewer later poses.
            state = DenoiseState.unpack(torch.as_tensor(np.stack(
                prefix_rows + guess_rows[:end - first_new], axis=1)),
                self._denoiser.config.include_hands)
        else:
            self._since_sample = 0
            state = self._sample(stamps, Ts, prefix_rows, guess_rows)
            # Live guidance covers the frames the windows up to the next sample emit.
            guided = end if final else min(end + (self.config.sample_every - 1)
                                           * self.config.hop, len(stamps))
            if self.config.guidance == "live":
                state = _cat_frames(self._guide_live(state.apply(lambda x: x[:, :guided]),
                                                     first_new, stamps[:guided]),
                                    state.apply(lambda x: x[:, guided:]))
            provisional = state.apply(lambda x: x[:, end:]).pack().numpy()
            self._provisional = {stamps[end + k]: provisional[:, k]
                                 for k in range(len(stamps) - end)}
            state = state.apply(lambda x: x[:, :end])
        new = state.apply(lambda x: x[:, first_new:])
        body = self._held_shape(new.betas.mean(dim=0).double().numpy())
        assert self.shape.betas is not None
        held = torch.as_tensor(self.shape.betas, dtype=torch.float32).expand(new.betas.shape)
        with torch.inference_mode():
            local = local_quats_of(new)
            batch = local.shape[:-2]
            shaped = ShapedBody(body.model, *(v.expand(batch + v.shape) for v in (
                body.betas, body.verts_zero, body.joints_zero, body.t_parent_joint,
                body.root_offset)))
            T_world_cpf = Ts[1 + first_new:1 + end].expand(local.shape[:-2] + (7,))
            posed = shaped.with_pose_under_cpf(T_world_cpf, local)
            Ts_world_root, joints = posed.T_world_root, posed.joints_world()
            local, Ts_world_joint = posed.local_quats, posed.Ts_world_joint
        # What is pinned is what was published: the new frames with the held β.
        betas = state.betas.clone()
        betas[:, first_new:] = held
        packed = replace(state, betas=betas).pack().numpy()
        for k in range(first_new, end):
            self._emitted[stamps[k]] = packed[:, k]
        # Keep only what a future window can still pin.
        live = set(stamps)
        self._emitted = {s: v for s, v in self._emitted.items() if s in live}
        self._new_frames = len(stamps) - end
        self._window_index += 1
        frames = [
            FrameEstimate(
                timestamp_ns=stamps[first_new + k],
                T_world_cpf=Ts[1 + first_new + k].double().numpy(),
                T_world_root=Ts_world_root[0, k].double().numpy(),
                local_quats=local[0, k].double().numpy(),
                Ts_world_joint=Ts_world_joint[0, k].double().numpy(),
                joints_world=joints[0, k].double().numpy(),
                betas=self.shape.betas.copy(),
                contacts=new.contacts[0, k].double().numpy(),
                window_index=self._window_index,
            )
            for k in range(end - first_new)
        ]
        self.last_window = WindowRun(stamps[-1], time.perf_counter() - wall,
                                     time.process_time() - cpu, len(self._poses), len(frames),
                                     self._hand_frames, self._wrist_frames)
        return frames
