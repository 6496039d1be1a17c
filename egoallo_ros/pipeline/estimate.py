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

"""Offline estimation: a CPF trajectory in, sampled bodies aligned to the head out.

N+1 input poses give N output frames (frame i ↔ pose i+1). The root of every frame comes from
aligning the body's CPF to the input CPF pose (paper Eq. 10), so head errors are zero by
construction and only the body below the head is the prior's job.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, TYPE_CHECKING

import numpy as np
import torch

from egoallo_ros.body.model import BodyModel, PosedBody
from egoallo_ros.diffusion.sampler import GuidanceFn, sample, SamplerConfig
from egoallo_ros.geometry import matrix_to_quat, project_to_so3, quat_to_matrix
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.checkpoint import load_denoiser
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.state import DenoiseState

if TYPE_CHECKING:  # stream.py builds on this module
    from egoallo_ros.pipeline.stream import FrameEstimate

#: The shipped default checkpoint (trained on Bandai mocap: CC BY-NC 4.0, see NOTICE).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "motion_prior"


def load_default_denoiser(path: str | Path | None = None,
                          device: str | torch.device = "cpu") -> EgoDenoiser:
    """The denoiser at `path`, or the shipped default checkpoint."""
    return load_denoiser(path if path is not None else DEFAULT_CHECKPOINT, device)


@dataclass(frozen=True)
class Estimate:
    """S sampled bodies for T output frames, with everything needed to publish or score them.

    Shapes: `timestamps_ns (T,)`, `Ts_world_cpf (T, 7)`, `Ts_world_root (S, T, 7)`,
    `joints_world (S, T, 52, 3)`, `state` with (S, T, …) fields.
    """

    timestamps_ns: np.ndarray
    Ts_world_cpf: np.ndarray
    Ts_world_root: np.ndarray
    joints_world: np.ndarray
    state: DenoiseState

    @classmethod
    def from_frames(cls, frames: Sequence[FrameEstimate]) -> Estimate:
        """One sample (S = 1) of streamed frames, e.g. what the estimator node published.

        Raises ValueError for no frames (a stream shorter than one hop).
        """
        if not frames:
            raise ValueError("no frames were estimated (is the bag shorter than one hop?)")

        def stack(name: str) -> np.ndarray:
            return np.stack([getattr(f, name) for f in frames])

        R = quat_to_matrix(torch.as_tensor(stack("local_quats"))[None]).float()  # (1, T, 51, 3, 3)
        state = DenoiseState(betas=torch.as_tensor(stack("betas"))[None].float(),
                             body_rotmats=R[:, :, :21],
                             contacts=torch.as_tensor(stack("contacts"))[None].float(),
                             hand_rotmats=R[:, :, 21:])
        return cls(timestamps_ns=np.array([f.timestamp_ns for f in frames], dtype=np.int64),
                   Ts_world_cpf=stack("T_world_cpf").astype(np.float32),
                   Ts_world_root=stack("T_world_root")[None].astype(np.float32),
                   joints_world=stack("joints_world")[None].astype(np.float32), state=state)

    def to_npz_dict(self) -> dict[str, np.ndarray]:
        """The official output keys (§11), plus `joints_world` and `stream_betas`.

        `betas (S, T, 16)` stay per frame as sampled (each window its own); `stream_betas
        (S, 16)` is their mean over the sequence, the one shape a consumer should build the
        body from (what `pipeline.stream.ShapeHold` holds with the whole sequence as its
        evidence).
        """
        S, T = self.Ts_world_root.shape[:2]
        body_quats = matrix_to_quat(self.state.body_rotmats).numpy()
        if self.state.hand_rotmats is not None:
            hands = matrix_to_quat(_orthonormal(self.state.hand_rotmats)).numpy()
        else:
            hands = np.tile(np.array([1.0, 0, 0, 0], np.float32), (S, T, 30, 1))
        return {
            "Ts_world_cpf": self.Ts_world_cpf,
            "Ts_world_root": self.Ts_world_root,
            "body_quats": body_quats,
            "left_hand_quats": hands[:, :, :15],
            "right_hand_quats": hands[:, :, 15:],
            "contacts": self.state.contacts.numpy(),
            "betas": self.state.betas.numpy(),
            "stream_betas": self.state.betas.mean(dim=-2).numpy(),
            "frame_nums": np.arange(1, T + 1),
            "timestamps_ns": self.timestamps_ns,
            "joints_world": self.joints_world,
        }


def _orthonormal(R: torch.Tensor) -> torch.Tensor:
    """Nearest rotations; the sampler leaves hand matrices unprojected, as the reference does."""
    return project_to_so3(R)


def local_quats_of(state: DenoiseState) -> torch.Tensor:
    """The 51 local joint quaternions (…, T, 51, 4): 21 body, 15 left hand, 15 right hand."""
    body = matrix_to_quat(state.body_rotmats)
    if state.hand_rotmats is None:
        hands = torch.zeros(body.shape[:-2] + (30, 4), dtype=body.dtype)
        hands[..., 0] = 1.0
    else:
        hands = matrix_to_quat(_orthonormal(state.hand_rotmats))
    return torch.cat((body, hands), dim=-2)


def pose_bodies(body_model: BodyModel, state: DenoiseState,
                Ts_world_cpf: torch.Tensor) -> PosedBody:
    """Bodies posed with per-frame betas and roots from CPF alignment (Eq. 10).

    Args:
        state: (S, T, …) sampled states.
        Ts_world_cpf: (T, 7) world CPF poses of the output frames (unshifted).

    Returns:
        A PosedBody with (S, T, …) fields.
    """
    local = local_quats_of(state)
    shaped = body_model.with_shape(state.betas)
    T_world_cpf = Ts_world_cpf.expand(local.shape[:-2] + (7,))
    return shaped.with_pose_under_cpf(T_world_cpf, local)


def estimate(
    trajectory: CpfTrajectory,
    denoiser: Denoiser | None = None,
    body_model: BodyModel | None = None,
    num_samples: int = 1,
    sampler: SamplerConfig = SamplerConfig(),
    seed: int = 0,
    guidance: GuidanceFn | None = None,
    guidance_inner: bool = False,
    guidance_post: bool = False,
) -> Estimate:
    """Sample bodies for a whole trajectory (windows of 128 with overlap 32 by default)."""
    denoiser = denoiser if denoiser is not None else load_default_denoiser()
    body_model = body_model if body_model is not None else BodyModel.load()
    Ts = torch.as_tensor(trajectory.T_world_cpf, dtype=torch.float32)
    if Ts.shape[0] < 2:
        raise ValueError("need at least 2 CPF poses to estimate one frame")
    generator = torch.Generator().manual_seed(seed)
    state = sample(denoiser, Ts, trajectory.floor_z, num_samples, sampler, generator,
                   guidance=guidance, guidance_inner=guidance_inner, guidance_post=guidance_post)
    with torch.inference_mode():
        posed = pose_bodies(body_model, state, Ts[1:])
    return Estimate(
        timestamps_ns=np.asarray(trajectory.timestamps_ns[1:], dtype=np.int64),
        Ts_world_cpf=trajectory.T_world_cpf[1:].astype(np.float32),
        Ts_world_root=posed.T_world_root.numpy(),
        joints_world=posed.joints_world().numpy(),
        state=state,
    )
