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

"""Hand observations over time: detections matched to pose stamps, and Aria MPS wrists/palms.

Why here and not in the guidance: the guidance only consumes stacked per-frame tensors
(`egoallo_ros.guidance.observations`); turning per-image detections (any rate, either side
missing) into those is the reference's `CorrespondedHamerDetections.load` (§8.2), and the MPS
wrist/palm CSV is the second source (§8.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, TYPE_CHECKING

import numpy as np

from egoallo_ros.io.aria import WristPalmSamples

if TYPE_CHECKING:  # the guidance imports torch; at run time this module stays numpy-only
    from egoallo_ros.guidance.observations import AriaWristObservations, HandObservations

SIDES = ("left", "right")


def match_nearest_mutual(target_ns: np.ndarray, source_ns: np.ndarray,
                         max_dt_ns: int | None = None) -> np.ndarray:
    """Index (N,) into ``source_ns`` for each target, or -1: nearest with a mutual check.

    A target t and source s match only if s is t's nearest source and t is s's nearest
    target (cycle consistency), so a source never serves two targets and a target between
    two sparse sources takes nothing. Both arrays are sorted int64 nanoseconds.
    """
    t = np.asarray(target_ns, dtype=np.int64)
    s = np.asarray(source_ns, dtype=np.int64)
    out = np.full(len(t), -1, dtype=np.int64)
    if len(t) == 0 or len(s) == 0:
        return out

    def nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        j = np.clip(np.searchsorted(b, a), 1, max(len(b) - 1, 1))
        if len(b) == 1:
            return np.zeros(len(a), dtype=np.int64)
        left = b[j - 1]
        right = b[j]
        return np.where(np.abs(a - left) <= np.abs(right - a), j - 1, j)

    t_to_s = nearest(t, s)
    s_to_t = nearest(s, t)
    ok = s_to_t[t_to_s] == np.arange(len(t))
    if max_dt_ns is not None:
        ok &= np.abs(s[t_to_s] - t) <= max_dt_ns
    out[ok] = t_to_s[ok]
    return out


@dataclass(frozen=True)
class TimedHand:
    """One side's detection at one image stamp (what `detect-hands` writes per frame/side).

    T_camera_wrist (7,), hand_quats (15, 4), keypoints (21, 3) camera metres (MANO order).
    """

    stamp_ns: int
    side: str
    T_camera_wrist: np.ndarray
    hand_quats: np.ndarray
    keypoints: np.ndarray
    score: float


def correspond(target_ns: np.ndarray, detections: Sequence[TimedHand],
               dedup_radius_m: float = 0.1, dedup_window: tuple[int, int] = (15, 15),
               check_rate: bool = True, frame_stamps_ns: np.ndarray | None = None,
               ) -> list[tuple[TimedHand | None, TimedHand | None]]:
    """Per target frame (left, right) detections, as the reference's §8.2.

    ``frame_stamps_ns``: every image the detector looked at, with or without a hand (the
    reference's HaMeR output has a key per image); the rate and the matching use them, so a
    few detections do not look like a fast stream. Defaults to the detections' own stamps.

    1. detection rate = count / duration must lie in (5, 40) Hz (``check_rate``);
    2. only detections within [first target − 1/fps, last target + 1/fps] take part;
    3. nearest image stamp with the mutual check (one image stamp per target);
    4. de-duplication: a detection is dropped when its wrist is within ``dedup_radius_m`` of
       any other-side detection in target frames i − 15 … i + 14 (both sides checked against
       the undropped other side, so a hand seen as both sides loses both);
    5. the first remaining detection per frame and side is kept.
    """
    target_ns = np.asarray(target_ns, dtype=np.int64)
    n = len(target_ns)
    out: list[list[TimedHand | None]] = [[None, None] for _ in range(n)]
    if n == 0 or not detections:
        return [(left, right) for left, right in out]
    stamps = np.unique(np.asarray(
        frame_stamps_ns if frame_stamps_ns is not None else [d.stamp_ns for d in detections],
        dtype=np.int64))
    if len(stamps) > 1:
        fps = len(stamps) / ((stamps[-1] - stamps[0]) * 1e-9)
        if check_rate and not 5.0 < fps < 40.0:
            raise ValueError(f"hand detections at {fps:.1f} Hz: expected 5..40 Hz "
                             "(pass check_rate=False to accept)")
        margin = int(1e9 / fps)
        keep = (stamps >= target_ns[0] - margin) & (stamps <= target_ns[-1] + margin)
        stamps = stamps[keep]
    idx = match_nearest_mutual(target_ns, stamps)
    by_stamp: dict[int, list[TimedHand]] = {}
    for d in detections:
        by_stamp.setdefault(int(d.stamp_ns), []).append(d)
    per_frame: list[list[list[TimedHand]]] = [[[], []] for _ in range(n)]
    for i, j in enumerate(idx):
        if j >= 0:
            for d in by_stamp.get(int(stamps[j]), []):
                per_frame[i][SIDES.index(d.side)].append(d)
    before, after = dedup_window
    for i in range(n):
        for s in range(2):
            lo, hi = max(0, i - before), min(n, i + after)
            others = [o.keypoints[0] for k in range(lo, hi) for o in per_frame[k][1 - s]]
            for d in per_frame[i][s]:
                if any(np.linalg.norm(d.keypoints[0] - o) < dedup_radius_m for o in others):
                    continue
                out[i][s] = d
                break
    return [(left, right) for left, right in out]


def to_guidance(frames: Sequence[tuple[TimedHand | None, TimedHand | None]],
                T_camera_cpf: np.ndarray) -> HandObservations:
    """The guidance's ``HandObservations`` from per-frame (left, right) detections."""
    import torch

    from egoallo_ros.guidance.observations import HandDetection, HandObservations

    def conv(d: TimedHand | None) -> HandDetection | None:
        if d is None:
            return None
        return HandDetection(torch.as_tensor(np.asarray(d.T_camera_wrist)),
                             torch.as_tensor(np.asarray(d.hand_quats)),
                             torch.as_tensor(np.asarray(d.keypoints)), float(d.score))

    return HandObservations.from_detections(
        [(conv(a), conv(b)) for a, b in frames],
        torch.as_tensor(np.asarray(T_camera_cpf, dtype=np.float64)))


def read_hands_npz(path: Path | str) -> tuple[list[TimedHand], np.ndarray | None]:
    """Detections written by ``egoallo detect-hands`` and its ``T_camera_cpf`` (or None)."""
    with np.load(Path(path), allow_pickle=False) as z:
        stamps = z["stamps_ns"]
        det = z["detected"]
        out = []
        for i, t in enumerate(stamps):
            for s, side in enumerate(SIDES):
                if det[i, s]:
                    out.append(TimedHand(int(t), side, z["T_camera_wrist"][i, s],
                                         z["hand_quats"][i, s], z["keypoints_cam"][i, s],
                                         float(z["score"][i, s])))
        T_cc = z["T_camera_cpf"] if "T_camera_cpf" in z.files else None
    return out, T_cc


# --- Aria MPS wrist and palm poses (§8.5) ---------------------------------------------------


def aria_wrist_observations(samples: WristPalmSamples, target_ns: np.ndarray,
                            T_world_device: np.ndarray, max_dt_s: float = 1.0 / 30.0,
                            min_confidence: float = 0.7) -> AriaWristObservations:
    """The guidance's ``AriaWristObservations`` (world frame) at the output stamps.

    Nearest CSV row per target within ``max_dt_s``; a side counts only with confidence >
    ``min_confidence`` and, since the wrist cost needs the palm normal, a finite normal (v1
    files have none, so nothing of them is valid). Positions go to the world with
    T_world_device (N, 7) of each target frame; normals are rotated by R_world_device.
    """
    import torch

    from egoallo_ros.geometry.numpy_se3 import quat_apply, se3_compose
    from egoallo_ros.guidance.observations import AriaWristObservations

    target_ns = np.asarray(target_ns, dtype=np.int64)
    T = np.asarray(T_world_device, dtype=np.float64)
    N = len(target_ns)
    if T.shape != (N, 7):
        raise ValueError(f"T_world_device must be ({N}, 7), got {T.shape}")
    s = samples.stamps_ns
    j = np.clip(np.searchsorted(s, target_ns), 1, max(len(s) - 1, 1)) if len(s) > 1 else (
        np.zeros(N, dtype=np.int64))
    if len(s) > 1:
        j = np.where(np.abs(target_ns - s[j - 1]) <= np.abs(s[j] - target_ns), j - 1, j)
    if len(s) == 0:
        raise ValueError("no wrist/palm samples")
    close = np.abs(s[j] - target_ns) <= max_dt_s * 1e9
    conf = samples.confidence[j]
    normal_dev = samples.palm_normal[j]
    valid = close[:, None] & (conf > min_confidence) & np.all(np.isfinite(normal_dev), -1)

    def to_world(p: np.ndarray) -> np.ndarray:
        pose = np.concatenate([np.tile(np.array([1.0, 0, 0, 0]), p.shape[:-1] + (1,)), p], -1)
        return se3_compose(T[:, None, :], pose)[..., 4:]

    wrist = to_world(samples.wrist[j])
    palm = to_world(samples.palm[j])
    n = np.where(np.isfinite(normal_dev), normal_dev, 0.0)
    n_world = quat_apply(np.broadcast_to(T[:, None, :4], n.shape[:-1] + (4,)), n)
    n_world = np.where(valid[..., None], n_world, np.array([0.0, 0.0, 1.0]))
    f = torch.as_tensor
    return AriaWristObservations(f(valid), f(np.where(valid, conf, 0.0)), f(wrist), f(palm),
                                 f(n_world))


def aria_wrists_along(samples: WristPalmSamples, timestamps_ns: np.ndarray,
                      T_world_cpf: np.ndarray, T_device_cpf: np.ndarray,
                      min_confidence: float = 0.7) -> AriaWristObservations:
    """
    `aria_wrist_observations` at a CPF trajectory's output frames (poses 1..N).

    timestamps_ns (N+1,), T_world_cpf (N+1, 7): the input trajectory; the device poses are
    T_world_cpf · T_device_cpf⁻¹ (the MPS rows are in the device frame).
    """
    from egoallo_ros.geometry.numpy_se3 import se3_compose, se3_inverse

    T_cpf_device = se3_inverse(np.asarray(T_device_cpf, dtype=np.float64))
    T = np.asarray(T_world_cpf, dtype=np.float64)[1:]
    T_world_device = se3_compose(T, np.broadcast_to(T_cpf_device, T.shape))
    return aria_wrist_observations(samples, np.asarray(timestamps_ns)[1:], T_world_device,
                                   min_confidence=min_confidence)
