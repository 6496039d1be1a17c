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

"""Synthetic data for guidance tests and benchmarks: an SMPL-H-layout npz and motion clips.

The npz exists so the tests run before (or without) the shipped body model: 52 joints with
human-like rest offsets, one vertex per joint (one-hot regressor), four eye vertices for the
CPF. Clips give a ground-truth motion whose feet are planted, the CPF poses it implies, and a
perturbed "x̂₀" in which the legs and spine drift so that the feet skate.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from egoallo_ros.body.joints import SMPLH_PARENT_INDICES
from egoallo_ros.body.model import BodyModel
from egoallo_ros.geometry import (
    quat_multiply,
    quat_to_matrix,
    se3_apply,
    se3_compose,
    se3_inverse,
    so3_exp,
)
from egoallo_ros.guidance.observations import HandDetection, HandObservations
from egoallo_ros.model.state import DenoiseState

# Rest offsets from the parent (SMPL-H joint indexing, y up, +x = body left, +z = forward).
_BODY_OFFSETS = {
    1: (0.09, -0.08, 0.0), 2: (-0.09, -0.08, 0.0), 3: (0.0, 0.11, -0.02),
    4: (0.0, -0.38, 0.0), 5: (0.0, -0.38, 0.0), 6: (0.0, 0.13, 0.0),
    7: (0.0, -0.40, -0.03), 8: (0.0, -0.40, -0.03), 9: (0.0, 0.05, 0.02),
    10: (0.0, -0.05, 0.12), 11: (0.0, -0.05, 0.12), 12: (0.0, 0.21, -0.03),
    13: (0.07, 0.12, -0.01), 14: (-0.07, 0.12, -0.01), 15: (0.0, 0.09, 0.05),
    16: (0.11, 0.03, -0.01), 17: (-0.11, 0.03, -0.01), 18: (0.26, 0.0, -0.02),
    19: (-0.26, 0.0, -0.02), 20: (0.25, 0.01, 0.0), 21: (-0.25, 0.01, 0.0),
}
_FINGER_BASES = ((0.09, 0.0, 0.03), (0.095, 0.0, 0.01), (0.08, 0.0, -0.03),
                 (0.09, 0.0, -0.01), (0.03, -0.01, 0.03))  # index, middle, pinky, ring, thumb


def rest_offsets() -> np.ndarray:
    """(52, 3) offsets of each joint from its parent (the pelvis row is its position)."""
    off = np.zeros((52, 3))
    off[0] = (0.0, 0.95, 0.0)
    for j, o in _BODY_OFFSETS.items():
        off[j] = o
    for side, first in ((1.0, 22), (-1.0, 37)):
        for f, base in enumerate(_FINGER_BASES):
            for k in range(3):
                rel = np.array(base) if k == 0 else np.array((0.03, 0.0, 0.0))
                off[first + 3 * f + k] = rel * np.array((side, 1.0, 1.0))
    return off


def write_synthetic_body_model(path: str | Path, seed: int = 0) -> Path:
    """Write a small SMPL-H-layout npz (56 vertices) that `BodyModel.load` accepts."""
    rng = np.random.default_rng(seed)
    parents52 = np.array([-1] + [p + 1 for p in SMPLH_PARENT_INDICES])
    off = rest_offsets()
    joints = np.zeros((52, 3))
    for j in range(52):
        joints[j] = off[j] + (joints[parents52[j]] if j > 0 else 0.0)
    head = joints[15]
    eyes = head + np.array([(-0.03, 0.08, 0.09), (-0.035, 0.08, 0.09),
                            (0.03, 0.08, 0.09), (0.035, 0.08, 0.09)])
    verts = np.concatenate((joints, eyes)).astype(np.float32)
    V = verts.shape[0]
    regressor = np.zeros((52, V), np.float32)
    regressor[np.arange(52), np.arange(52)] = 1.0
    weights = np.zeros((V, 52), np.float32)
    weights[np.arange(52), np.arange(52)] = 1.0
    weights[52:, 15] = 1.0
    shapedirs = (0.01 * rng.standard_normal((V, 3, 16))).astype(np.float32)
    kintree = np.stack((parents52.astype(np.int64) % (2 ** 32), np.arange(52))).astype(np.uint32)
    path = Path(path)
    np.savez(path, v_template=verts, shapedirs=shapedirs,
             posedirs=np.zeros((V, 3, 459), np.float32), J_regressor=regressor,
             weights=weights, f=np.array([[0, 1, 2]], np.int32), kintree_table=kintree,
             cpf_vertex_ids=np.array([52, 53, 54, 55]))
    return path


def load_body_model(tmp_dir: str | Path | None = None) -> BodyModel:
    """The shipped model if present, else a synthetic one written under tmp_dir."""
    try:
        return BodyModel.load()
    except FileNotFoundError:
        if tmp_dir is None:
            raise
        return BodyModel.load(write_synthetic_body_model(Path(tmp_dir) / "synthetic_smplh.npz"))


@dataclass
class Clip:
    """A test clip: ground truth, the CPF poses it implies, and a perturbed initial state.

    gt_quats (T, 51, 4); T_world_root (T, 7); T_world_cpf (T, 7) (output frames, unshifted);
    init: DenoiseState (S, T, …) with skating legs and perturbed arms/hands; betas (16,).
    """

    gt_quats: Tensor
    T_world_root: Tensor
    T_world_cpf: Tensor
    init: DenoiseState
    betas: Tensor


def _smooth_noise(gen: torch.Generator, S: int, T: int, J: int, amp: float,
                  period: float) -> Tensor:
    """Random smooth axis-angle curves (S, T, J, 3): sums of two sinusoids per component."""
    t = torch.arange(T, dtype=torch.float64)[:, None, None]
    out = torch.zeros(S, T, J, 3, dtype=torch.float64)
    for k in (1.0, 2.3):
        phase = 2 * math.pi * torch.rand(S, 1, J, 3, generator=gen, dtype=torch.float64)
        a = amp / k * (2 * torch.rand(S, 1, J, 3, generator=gen, dtype=torch.float64) - 1)
        out = out + a * torch.sin(2 * math.pi * k * t / period + phase)
    return out


def make_clip(model: BodyModel, T: int, S: int = 1, seed: int = 0, skate: float = 0.15,
              arm_noise: float = 0.0, hand_noise: float = 0.0) -> Clip:
    """GT: planted feet and pelvis, moving spine/neck/arms; init: GT plus smooth leg/spine drift.

    skate scales the leg/spine drift (rad), arm_noise a constant-ish arm offset (rad), and
    hand_noise the finger perturbation. Contacts are 1 on the feet, 0 elsewhere.
    """
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    betas = 0.5 * torch.randn(16, generator=gen, dtype=f64)
    t = torch.arange(T, dtype=f64)
    aa = torch.zeros(T, 51, 3, dtype=f64)
    for j, amp, per in ((2, 0.10, 60.0), (5, 0.08, 45.0), (11, 0.2, 50.0), (14, 0.15, 35.0),
                        (15, 0.5, 40.0), (16, 0.5, 43.0), (17, 0.6, 30.0), (18, 0.6, 33.0)):
        aa[:, j, (j % 3)] = amp * torch.sin(2 * math.pi * t / per + j)
        aa[:, j, ((j + 1) % 3)] = 0.5 * amp * torch.cos(2 * math.pi * t / per)
    aa[:, 21:] = 0.2 * torch.sin(2 * math.pi * t / 25.0)[:, None, None]
    aa[:, 15, 1] -= 1.4  # arms forward (in view of the camera), elbows bent
    aa[:, 16, 1] += 1.4
    aa[:, 17, 1] -= 0.5
    aa[:, 18, 1] += 0.5
    gt_quats = so3_exp(aa)
    shaped = model.with_shape(betas.float()[None])
    # Pelvis fixed: body y-up turned into world z-up, standing 0.95 m above z = 0.
    root_q = torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0], dtype=f64)
    T_world_root = torch.cat((root_q, torch.tensor([0.3, -0.2, 0.95], dtype=f64)))
    T_world_root = T_world_root.expand(T, 7).clone()
    posed = shaped.with_pose(T_world_root.float(), gt_quats.float())
    T_world_cpf = posed.T_world_cpf().double()

    drift = torch.zeros(S, T, 51, 3, dtype=f64)
    legs = [0, 1, 3, 4, 6, 7]
    drift[:, :, legs] = _smooth_noise(gen, S, T, len(legs), skate, 24.0)
    drift[:, :, [2, 5, 8]] = _smooth_noise(gen, S, T, 3, 0.3 * skate, 30.0)
    arms = [15, 16, 17, 18]
    if arm_noise:
        drift[:, :, arms] = arm_noise * (
            torch.sign(torch.randn(S, 1, 4, 3, generator=gen, dtype=f64))
            + _smooth_noise(gen, S, T, 4, 0.3, 80.0))
    if hand_noise:
        drift[:, :, 21:] = hand_noise * torch.randn(S, 1, 30, 3, generator=gen, dtype=f64)
    init_q = quat_multiply(gt_quats.expand(S, T, 51, 4), so3_exp(drift))
    R = quat_to_matrix(init_q).float()
    contacts = torch.zeros(S, T, 21)
    contacts[..., [6, 7, 9, 10]] = 1.0
    init = DenoiseState(betas.float().expand(S, T, 16).clone(), R[:, :, :21], contacts,
                        R[:, :, 21:].contiguous())
    return Clip(gt_quats, T_world_root, T_world_cpf, init, betas)


def clip_hand_observations(model: BodyModel, clip: Clip, keypoints: bool = True
                           ) -> HandObservations:
    """Perfect HaMeR-style observations of the GT wrists and fingers in every frame."""
    shaped = model.with_shape(clip.betas.float()[None])
    posed = shaped.with_pose(clip.T_world_root.float(), clip.gt_quats.float())
    T = clip.gt_quats.shape[0]
    # Camera a few cm from the CPF, pitched 30° down towards the hands (z forward in both).
    c, s = math.cos(math.radians(-15)), math.sin(math.radians(-15))
    T_camera_cpf = torch.tensor([c, s, 0.0, 0.0, 0.05, -0.01, 0.0], dtype=torch.float64)
    T_cam_world = se3_compose(T_camera_cpf.expand(T, 7), se3_inverse(clip.T_world_cpf))
    frames: list[tuple[HandDetection | None, HandDetection | None]] = []
    Ts = posed.Ts_world_joint.double()  # (T, 51, 7)
    for i in range(T):
        pair: list[HandDetection] = []
        for side, (wrist, sl) in enumerate(((19, slice(21, 36)), (20, slice(36, 51)))):
            T_cw = se3_compose(T_cam_world[i], Ts[i, wrist])
            idx = [wrist, *range(sl.start, sl.stop)]
            kp = se3_apply(T_cam_world[i].expand(len(idx), 7), Ts[i, idx, 4:])
            kp = torch.cat((kp, kp[-5:] + 0.01), dim=0)  # fake fingertips (unused by costs)
            pair.append(HandDetection(T_cw, clip.gt_quats[i, sl], kp if keypoints else None))
        frames.append((pair[0], pair[1]))
    return HandObservations.from_detections(frames, T_camera_cpf)
