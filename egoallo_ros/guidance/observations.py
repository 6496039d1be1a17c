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

"""Hand observations the guidance consumes, per output frame and side (0 = left, 1 = right).

Loaders (HaMeR pickles, Aria MPS wrist/palm CSVs) fill these; the guidance only reads them, so
the containers hold plain tensors with explicit masks instead of per-frame Optionals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from egoallo_ros.geometry import identity_quat, identity_se3


@dataclass(frozen=True)
class HandDetection:
    """One HaMeR-style detection of one hand in one frame (camera frame, metres).

    T_camera_wrist (7,): wrist position (keypoint 0) and MANO global orientation;
    hand_quats (15, 4): MANO local joint rotations, used as SMPL-H hand joints directly;
    keypoints (21, 3) in MANO joint order (wrist, 15 joints, 5 tips) or None; score: detector
    confidence (kept for gating upstream; the reference weights no HaMeR term by it).
    """

    T_camera_wrist: Tensor
    hand_quats: Tensor
    keypoints: Tensor | None = None
    score: float = 1.0


@dataclass(frozen=True)
class HandObservations:
    """HaMeR-style detections for N frames × 2 sides, stacked with masks.

    T_camera_cpf (7,): maps CPF-frame points into the RGB camera frame (the inverse of Aria's
    T_cpf_camera). detected (N, 2) bool; T_camera_wrist (N, 2, 7); hand_quats (N, 2, 15, 4);
    keypoints (N, 2, 21, 3) with has_keypoints (N, 2) bool; score (N, 2). Entries where the mask
    is False are placeholders (identity / zeros) and never enter a cost.
    """

    T_camera_cpf: Tensor
    detected: Tensor
    T_camera_wrist: Tensor
    hand_quats: Tensor
    keypoints: Tensor
    has_keypoints: Tensor
    score: Tensor

    @property
    def num_frames(self) -> int:
        return int(self.detected.shape[0])

    @classmethod
    def from_detections(
        cls, frames: Sequence[tuple[HandDetection | None, HandDetection | None]],
        T_camera_cpf: Tensor,
    ) -> HandObservations:
        """Stack per-frame (left, right) detections (None = not detected) for N frames."""
        N = len(frames)
        detected = torch.zeros(N, 2, dtype=torch.bool)
        has_kp = torch.zeros(N, 2, dtype=torch.bool)
        T_cw = identity_se3(N, 2, dtype=torch.float64)
        quats = identity_quat(N, 2, 15, dtype=torch.float64)
        kps = torch.zeros(N, 2, 21, 3, dtype=torch.float64)
        kps[..., 2] = 1.0
        score = torch.zeros(N, 2, dtype=torch.float64)
        for i, pair in enumerate(frames):
            for s, det in enumerate(pair):
                if det is None:
                    continue
                detected[i, s] = True
                T_cw[i, s] = torch.as_tensor(det.T_camera_wrist, dtype=torch.float64)
                quats[i, s] = torch.as_tensor(det.hand_quats, dtype=torch.float64)
                score[i, s] = float(det.score)
                if det.keypoints is not None:
                    has_kp[i, s] = True
                    kps[i, s] = torch.as_tensor(det.keypoints, dtype=torch.float64)
        return cls(torch.as_tensor(T_camera_cpf, dtype=torch.float64), detected, T_cw, quats,
                   kps, has_kp, score)

    def to(self, dtype: torch.dtype, device: torch.device | str | None = None) -> HandObservations:
        """Float fields cast to dtype (masks stay bool), all moved to device."""
        def f(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype if x.is_floating_point() else x.dtype)
        return HandObservations(*(f(getattr(self, k)) for k in (
            "T_camera_cpf", "detected", "T_camera_wrist", "hand_quats", "keypoints",
            "has_keypoints", "score")))


@dataclass(frozen=True)
class AriaWristObservations:
    """Aria MPS wrist/palm estimates in the world frame for N frames × 2 sides.

    valid (N, 2) bool; confidence (N, 2); wrist (N, 2, 3), palm (N, 2, 3), palm_normal (N, 2, 3)
    world positions / unit normal. The cost uses a side only where valid and confidence > the
    threshold (0.7 in the reference), weighted by the confidence.
    """

    valid: Tensor
    confidence: Tensor
    wrist: Tensor
    palm: Tensor
    palm_normal: Tensor

    @property
    def num_frames(self) -> int:
        return int(self.valid.shape[0])

    def target_rotations(self) -> Tensor:
        """R̂ (N, 2, 3, 3) with columns [f, −n, n × f]; f = palm − wrist (negated for right).

        f is Gram–Schmidt-orthogonalized against the unit normal n, so R̂ is a rotation
        [assumed: the spec leaves which vector is orthogonalized implicit].
        """
        n = torch.nn.functional.normalize(self.palm_normal, dim=-1)
        f = torch.nn.functional.normalize(self.palm - self.wrist, dim=-1)
        f = f * f.new_tensor([1.0, -1.0])[:, None]
        f = torch.nn.functional.normalize(f - (f * n).sum(-1, keepdim=True) * n, dim=-1)
        return torch.stack((f, -n, torch.linalg.cross(n, f, dim=-1)), dim=-1)

    def to(self, dtype: torch.dtype,
           device: torch.device | str | None = None) -> AriaWristObservations:
        def f(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype if x.is_floating_point() else x.dtype)
        return AriaWristObservations(f(self.valid), f(self.confidence), f(self.wrist),
                                     f(self.palm), f(self.palm_normal))
