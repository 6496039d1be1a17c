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

"""The constant-body baseline: the mean training pose hung under each frame's CPF.

A motion prior earns its place only if it beats this. The mean is taken over the *train* split's
joint positions in the CPF-yaw frame (origin at the CPF, +Z up, heading of the CPF's forward
axis), which is the constant that minimizes MPJPE among poses that follow the head's position
and heading; the baseline places it under every frame's CPF with that frame's heading.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from egoallo_ros.body.model import BodyModel
from egoallo_ros.geometry import forward_yaw, quat_to_matrix, rot_z

#: The shipped mean pose (computed by `mean_pose_in_cpf_yaw` on the Bandai train split).
DEFAULT_MEAN_POSE = Path(__file__).resolve().parents[1] / "assets" / "constant_body.json"


#: Windows posed together by `mean_pose_in_cpf_yaw` (a few MB of shaped meshes per batch).
_MEAN_POSE_BATCH = 64


def cpf_yaw_frames(T_world_cpf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heading-only rotations R (T, 3, 3) and origins p (T, 3) of CPF poses (T, 7) wxyz_xyz."""
    T = torch.as_tensor(np.asarray(T_world_cpf), dtype=torch.float64)
    R_yaw = rot_z(forward_yaw(quat_to_matrix(T[..., :4])))
    return R_yaw.numpy(), T[..., 4:].numpy()


def window_joints(body_model: BodyModel, window: dict[str, np.ndarray],
                  frames: slice | np.ndarray) -> np.ndarray:
    """Ground-truth joints (n, 52, 3) of a training-set window's `frames`.

    Posed from the window's stored root, rotations and betas, as evaluation scores them.
    Windows stacked along a leading axis (betas (B, 16), frames (B, L, …)) give (B, n, 52, 3).
    """
    with torch.inference_mode():
        posed = body_model.with_shape(torch.as_tensor(window["betas"])[..., None, :]).with_pose(
            torch.as_tensor(window["T_world_root"][frames]),
            torch.cat((torch.as_tensor(window["body_quats"][frames]),
                       torch.as_tensor(window["hand_quats"][frames])), dim=-2))
        return posed.joints_world().numpy()


def mean_pose_in_cpf_yaw(data_path: str | Path, body_model: BodyModel, split: str = "train",
                         windows: int = 256, length: int = 64, seed: int = 0) -> np.ndarray:
    """Mean joint positions (52, 3) in the CPF-yaw frame over random windows of a split."""
    from egoallo_ros.motion.dataset import TrainingSet

    data = TrainingSet(data_path, split=split)
    rng = np.random.default_rng(seed)
    drawn = [data.sample_window(rng, length) for _ in range(windows)]
    total = np.zeros((52, 3))
    count = 0
    # Posed in batches of windows: one call per window spent most of its time in call overhead.
    for k in range(0, len(drawn), _MEAN_POSE_BATCH):
        w = {key: np.stack([d[key] for d in drawn[k:k + _MEAN_POSE_BATCH]])
             for key in ("betas", "T_world_root", "body_quats", "hand_quats", "T_world_cpf",
                         "mask")}
        joints = window_joints(body_model, w, slice(None)).astype(np.float64)  # (B, L, 52, 3)
        m = w["mask"]
        R, p = cpf_yaw_frames(w["T_world_cpf"][m])
        local = np.einsum("tji,tkj->tki", R, joints[m] - p[:, None])  # Rᵀ (x − p)
        total += local.sum(0)
        count += local.shape[0]
    return total / max(count, 1)


def constant_body(mean_pose: np.ndarray, T_world_cpf: np.ndarray) -> np.ndarray:
    """Baseline joints (T, 52, 3): `mean_pose` (52, 3) under each CPF pose (T, 7)."""
    R, p = cpf_yaw_frames(T_world_cpf)
    return np.einsum("tij,kj->tki", R, mean_pose) + p[:, None]


def save_mean_pose(path: str | Path, mean_pose: np.ndarray, source: str) -> None:
    """Write a mean pose as JSON (readable, and nothing in it can execute)."""
    Path(path).write_text(json.dumps({"source": source, "frame": "cpf_yaw",
                                      "joints": np.round(mean_pose, 6).tolist()}) + "\n")


def load_mean_pose(path: str | Path = DEFAULT_MEAN_POSE) -> np.ndarray:
    """Read a mean pose written by `save_mean_pose`: (52, 3) float64."""
    try:
        joints = np.asarray(json.loads(Path(path).read_text())["joints"], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a mean-pose file ({exc})") from exc
    if joints.shape != (52, 3) or not np.isfinite(joints).all():
        raise ValueError(f"{path}: expected 52 finite 3-D joints, got shape {joints.shape}")
    return joints
