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

"""Body metrics as the reference's evaluation defines them (§10), in numpy.

"22 points" are the pelvis plus the 21 body joints of the SMPL-H order. PA-MPJPE is given twice:
the conventional definition (prediction aligned onto ground truth) and the official variant,
which aligns ground truth onto the prediction and then measures it against ground truth.
"""

from __future__ import annotations

import numpy as np

from egoallo_ros.body.joints import FOOT_HEIGHTS, FOOT_JOINTS_52

HEAD_52 = 15
#: The 22 scored points (pelvis + 21 body joints, SMPL-H order) by body part.
BODY_PARTS: dict[str, tuple[int, ...]] = {
    "legs": (1, 2, 4, 5, 7, 8, 10, 11),
    "arms": (16, 17, 18, 19, 20, 21),
    "torso": (0, 3, 6, 9, 12, 13, 14, 15),
}


def umeyama(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Similarity (s (...,), R (..., 3, 3), t (..., 3)) minimizing ‖s·R·X + t − Y‖ over points.

    X, Y: (..., P, 3). Reflections are corrected so R is a rotation.
    """
    mx, my = X.mean(-2, keepdims=True), Y.mean(-2, keepdims=True)
    Xc, Yc = X - mx, Y - my
    var_x = (Xc ** 2).sum((-1, -2)) / X.shape[-2]
    cov = np.swapaxes(Yc, -1, -2) @ Xc / X.shape[-2]
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(D.shape)
    S[..., 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    S[S == 0] = 1.0
    R = U @ (S[..., :, None] * Vt)
    s = (D * S).sum(-1) / np.maximum(var_x, 1e-12)
    t = my[..., 0, :] - s[..., None] * (R @ mx[..., 0, :, None])[..., 0]
    return s, R, t


def _apply_similarity(s: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    return s[..., None, None] * (X @ np.swapaxes(R, -1, -2)) + t[..., None, :]


def mpjpe_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean over frames and the 22 points of the world-frame error, in mm. Inputs (T, 52, 3)."""
    return float(np.linalg.norm(pred[:, :22] - gt[:, :22], axis=-1).mean() * 1000.0)


def part_mpjpe_mm(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """MPJPE (mm) of each body part in `BODY_PARTS`: `mpjpe_legs_mm`, …; inputs (T, 52, 3)."""
    return {f"mpjpe_{name}_mm": float(np.linalg.norm(pred[:, idx] - gt[:, idx], axis=-1).mean()
                                      * 1000.0)
            for name, idx in BODY_PARTS.items()}


def pa_mpjpe_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Conventional PA-MPJPE: per frame, align the prediction onto ground truth (mm)."""
    P, G = pred[:, :22], gt[:, :22]
    s, R, t = umeyama(P, G)
    return float(np.linalg.norm(_apply_similarity(s, R, t, P) - G, axis=-1).mean() * 1000.0)


def pa_mpjpe_official_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    """The reference's variant: ground truth aligned onto the prediction, compared to itself."""
    P, G = pred[:, :22], gt[:, :22]
    s, R, t = umeyama(G, P)
    return float(np.linalg.norm(_apply_similarity(s, R, t, G) - G, axis=-1).mean() * 1000.0)


def head_translation_error_m(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean head-joint position error (m)."""
    return float(np.linalg.norm(pred[:, HEAD_52] - gt[:, HEAD_52], axis=-1).mean())


def ground_contact(pred: np.ndarray, floor_z: float = 0.0) -> float:
    """GND: 1 if any foot joint is below its contact height at any frame, else 0."""
    z = pred[:, FOOT_JOINTS_52, 2] - floor_z
    return float(np.any(z < np.asarray(FOOT_HEIGHTS)))


def foot_skate(pred: np.ndarray) -> float:
    """Summed horizontal foot sliding near the ground, weighted by (2 − 2^(z/H)) (EgoEgo).

    H is each foot joint's contact height (ankles 8 cm, toes 4 cm), as the reference's metric
    uses; the sequence is first shifted down by its lowest point, as the reference does.
    """
    feet = pred[:, FOOT_JOINTS_52]
    feet = feet - np.array([0.0, 0.0, pred[..., 2].min()])
    z = feet[1:, :, 2]
    disp = np.abs(feet[1:, :, :2] - feet[:-1, :, :2]).sum(-1)
    H = np.asarray(FOOT_HEIGHTS)
    weight = np.where(z < H, 2.0 - 2.0 ** np.clip(z / H, 0, 1), 0.0)
    return float((disp * weight).sum())


def acceleration_mm(pred: np.ndarray) -> float:
    """Mean norm of the 22 points' second differences, mm per frame² (inputs (T, 52, 3)).

    Why: a streamed body can track the mocap and still shake from frame to frame; this is
    the shake, to set beside the mocap's own (0 for frames in uniform motion).
    """
    p = pred[:, :22]
    if p.shape[0] < 3:
        raise ValueError(f"acceleration needs at least 3 frames, got {p.shape[0]}")
    return float(np.linalg.norm(p[2:] - 2.0 * p[1:-1] + p[:-2], axis=-1).mean() * 1000.0)


def body_metrics(pred_joints: np.ndarray, gt_joints: np.ndarray,
                 floor_z: float = 0.0) -> dict[str, float]:
    """All metrics for one sample: pred and gt joints (T, 52, 3) on the same frames."""
    if pred_joints.shape != gt_joints.shape:
        raise ValueError(f"prediction {pred_joints.shape} and ground truth {gt_joints.shape} "
                         "cover different frames or joints")
    return {
        "mpjpe_mm": mpjpe_mm(pred_joints, gt_joints),
        **part_mpjpe_mm(pred_joints, gt_joints),
        "pa_mpjpe_mm": pa_mpjpe_mm(pred_joints, gt_joints),
        "pa_mpjpe_official_mm": pa_mpjpe_official_mm(pred_joints, gt_joints),
        "t_head_m": head_translation_error_m(pred_joints, gt_joints),
        "gnd": ground_contact(pred_joints, floor_z),
        "foot_skate": foot_skate(pred_joints),
    }
