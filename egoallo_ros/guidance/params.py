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

"""Guidance weights, flags and LM settings, with the reference's per-mode/phase defaults (§6.1)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal, NamedTuple

Phase = Literal["inner", "post"]

#: Friendly names for the three modes the CLI documents.
MODE_ALIASES: dict[str, str] = {
    "body": "no_hands", "body_only": "no_hands", "hands_wrist": "hamer_wrist",
    "hands_reproj": "hamer_reproj2", "hands_reprojection": "hamer_reproj2",
}
MODES: tuple[str, ...] = ("no_hands", "aria_wrist_only", "aria_hamer", "hamer_wrist",
                          "hamer_reproj2")


def hand_mode(images: bool, wrists: bool, image_mode: str = "hamer_wrist") -> str:
    """The guidance mode for the hand observations a sequence or window has (§6.1).

    Aria MPS wrists alone: aria_wrist_only; with image hands too: aria_hamer (the images'
    hand pose, the MPS wrists); image hands alone: `image_mode`; none: no_hands.
    """
    if wrists:
        return "aria_hamer" if images else "aria_wrist_only"
    return image_mode if images else "no_hands"


class SkatingTerm(NamedTuple):
    """A post phase skating term (`GuidanceParams`' skate_* fields of the same names)."""

    weight: float
    vertical_scale: float
    height_gate: bool = False


#: The post phase's skating term by name: the reference's (30 on all axes), and this project's
#: default, which weighs horizontal sliding more and keeps the reference's weight (30) on
#: vertical motion. On the val walks it brings foot skate from 0.84× to about half the unguided
#: value, MPJPE unchanged (docs/motion_prior.md). "streamed" is for guidance over a few new
#: frames next to held published ones (`pipeline.stream`'s "live"): there each frame's feet are
#: pulled towards frames that can no longer move, so a contact the prior predicts on a foot it
#: lifts drags the leg (the reference's term froze the feet on locomotion: 129 mm vs 57
#: unguided on a held-out walk). Gated by height, a lifted foot is let go; still, each frame
#: held to the last drags a walk that the prior has right, so the weight is the lightest that
#: keeps the stream's skating well under the mocap's (30: README, Known limits).
SKATING: dict[str, SkatingTerm] = {
    "reference": SkatingTerm(30.0, 1.0),
    "horizontal": SkatingTerm(130.0, 30.0 / 130.0),
    "streamed": SkatingTerm(30.0, 0.3, height_gate=True),
}


@dataclass(frozen=True)
class GuidanceParams:
    """Everything the optimizer needs besides data; cost = Σ (weight · residual)²."""

    # Body terms.
    prior_quat_weight: float = 1.0
    prior_pos_weight: float = 5.0
    body_quat_delta_smoothness_weight: float = 10.0
    body_quat_smoothness_weight: float = 1.0
    body_quat_vel_smoothness_weight: float = 5.0
    skate_weight: float = 30.0
    #: Weight of a foot's vertical motion relative to its horizontal sliding in the skating
    #: term (the reference: 1, all three axes alike).
    skate_vertical_scale: float = 1.0
    #: Weigh each foot joint's skating also by its height above the floor in the initial pose:
    #: (2 − 2^(z/H)) below its contact height H (`body.joints.FOOT_HEIGHTS`), 0 above it (the
    #: foot-skate metric's weight), so a foot the prior lifts is not held, whatever its
    #: predicted contact. Off in the reference.
    skate_height_gate: bool = False
    # Hand terms (hand variables exist only when hand_quat_priors is on and detections exist).
    hand_quat_priors: bool = True
    hand_quat_prior_weight: float = 0.1
    hand_quat_smoothness_weight: float = 1.0
    hamer_local_pose: bool = True
    hand_quat_weight: float = 5.0
    hamer_wrist_pose: bool = True
    hamer_abspos_weight: float = 20.0
    hamer_ori_weight: float = 5.0
    hamer_reproj: bool = False
    hand_reproj_weight: float = 1.0
    aria_wrists: bool = False
    aria_wrist_pos_weight: float = 50.0
    aria_wrist_ori_weight: float = 10.0
    aria_min_confidence: float = 0.7
    # LM (jaxls defaults at the reference's pin).
    max_iters: int = 20
    lambda_initial: float = 0.1
    lambda_factor: float = 2.0
    lambda_min: float = 1e-5
    lambda_max: float = 1e10
    step_quality_min: float = 1e-3
    cost_tolerance: float = 1e-5
    gradient_tolerance: float = 1e-4
    gradient_tolerance_start_step: int = 10
    parameter_tolerance: float = 1e-6
    #: Working precision of the optimizer ("float32" or "float64"); outputs keep the input's.
    dtype: str = "float32"

    @staticmethod
    def defaults(mode: str = "no_hands", phase: Phase = "post",
                 skating: str = "horizontal") -> GuidanceParams:
        """The reference's settings for a mode and phase (inner: 5 iterations, post: 20).

        `skating` names the post phase's skating term (`SKATING`); the inner phase always
        keeps the reference's.
        """
        mode = MODE_ALIASES.get(mode, mode)
        if mode not in MODES:
            raise ValueError(f"unknown guidance mode {mode!r}; expected one of {MODES}")
        if phase not in ("inner", "post"):
            raise ValueError(f"unknown guidance phase {phase!r}")
        if skating not in SKATING:
            raise ValueError(f"unknown skating preset {skating!r}; expected one of "
                             f"{tuple(SKATING)}")
        term = SKATING[skating if phase == "post" else "reference"]
        p = GuidanceParams(max_iters=5 if phase == "inner" else 20, skate_weight=term.weight,
                           skate_vertical_scale=term.vertical_scale,
                           skate_height_gate=term.height_gate)
        if mode == "no_hands":
            return replace(p, hand_quat_priors=False, hamer_local_pose=False,
                           hamer_wrist_pose=False, hamer_reproj=False, aria_wrists=False)
        return replace(
            p,
            hamer_local_pose=mode != "aria_wrist_only",
            hamer_wrist_pose=mode in ("hamer_wrist", "hamer_reproj2"),
            hamer_reproj=mode == "hamer_reproj2" and phase == "post",
            aria_wrists=mode in ("aria_wrist_only", "aria_hamer"),
        )
