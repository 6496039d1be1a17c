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

"""
Per-frame training quantities from a posed body sequence (shared by BVH and AMASS).

Input: a `PosedSequence` (pelvis frame + 51 local rotations per frame, Z-up world, metres, at
the source frame rate) and a `TargetSkeleton`. Output: the arrays of the reference's training
tensors (§4.5): `T_world_root`, `body_quats`, `hand_quats`, `contacts`, `T_world_cpf`,
`T_cpf_tm1_cpf_t`, with the floor at z = 0 and raw frame 0 dropped (§3.3), at 30 fps: faster
sources by the reference's frame picking (`downsample_indices`), slower ones interpolated
(`resample`: rotations slerped, the root linear), since repeating frames would put stalls
and jumps into the motion the prior learns.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from egoallo_ros.geometry.numpy_se3 import (
    matrix_to_quat,
    quat_slerp,
    quat_to_matrix,
    se3_from_rt,
    se3_relative,
)
from egoallo_ros.motion.skeleton import (
    forward_kinematics,
    head_to_cpf,
    SMPLH_MIRROR,
    TargetSkeleton,
)

#: Contact-capable joints in the 21-joint indexing (§4.2) and their height thresholds (m).
CONTACT_HEIGHT: dict[int, float] = {3: 0.08, 4: 0.08, 6: 0.08, 7: 0.08, 9: 0.04, 10: 0.04,
                                    19: 0.08, 20: 0.08}
CONTACT_SPEED = 0.005  # m per source frame
TOE_JOINTS = (10, 11)  # 52-index
#: The reference leaves the toe joints about 1 cm above z = 0 (it subtracts floor - 0.01).
TOE_CLEARANCE = 0.01
TARGET_FPS = 30.0

_M = np.diag([-1.0, 1.0, 1.0])  # reflection x -> -x (world and SMPL body frame alike)


@dataclass(frozen=True)
class PosedSequence:
    """A body motion: Z-up world, metres."""

    R_world_root: np.ndarray  # (T, 3, 3) pelvis joint frame
    p_world_root: np.ndarray  # (T, 3)
    local_rots: np.ndarray  # (T, 51, 3, 3): 21 body, 15 left hand, 15 right hand
    fps: float

    @property
    def num_frames(self) -> int:
        """Number of frames."""
        return int(self.R_world_root.shape[0])


def mirror(seq: PosedSequence) -> PosedSequence:
    """
    Left/right mirror image through the world plane x = 0.

    With M = diag(-1, 1, 1) for both the world and the body frame (SMPL's +X is the body's
    left, so M swaps the sides of a symmetric rest skeleton): a body point x maps to
    M (R x + p), i.e. root R' = M R M, p' = M p, and each local rotation moves to its mirror
    joint as M L M (axis-angle (x, y, z) -> (x, -y, -z)). Hands included: the left hand's
    rotations become the right hand's, mirrored (the reference leaves hands untouched).
    Applying it twice is the identity.
    """
    perm = SMPLH_MIRROR[1:] - 1  # over the 51 non-root joints
    return replace(
        seq,
        R_world_root=_M @ seq.R_world_root @ _M,
        p_world_root=seq.p_world_root @ _M,
        local_rots=_M @ seq.local_rots[:, perm] @ _M,
    )


def joint_speeds(p: np.ndarray) -> np.ndarray:
    """Per-frame joint speeds (T, J), distance per frame, by central differences."""
    v = np.zeros(p.shape[:-1])
    if p.shape[0] < 2:
        return v
    d = np.linalg.norm(np.diff(p, axis=0), axis=-1)  # (T-1, J)
    v[0], v[-1] = d[0], d[-1]
    v[1:-1] = 0.5 * np.linalg.norm(p[2:] - p[:-2], axis=-1)
    return v


def estimate_floor(toe_heights: np.ndarray, toe_speeds: np.ndarray,
                   eps: float = 0.005, min_samples: int = 3) -> float:
    """
    Floor height (m) from toe joints: median of the lowest cluster of static toe heights.

    Follows the reference's recipe (static = speed < 0.005 m/frame, 1-D DBSCAN with
    eps 0.005 and 3 samples) without sklearn: in 1-D a DBSCAN cluster is a run of sorted
    values with gaps <= eps containing a core point. Falls back to the lowest 5th percentile
    of all toe heights if no toe is ever static.
    """
    h = np.sort(toe_heights[toe_speeds < CONTACT_SPEED].ravel())
    if h.size >= min_samples:
        breaks = np.nonzero(np.diff(h) > eps)[0] + 1
        for run in np.split(h, breaks):
            # core points: at least min_samples values (itself included) within eps
            if run.size >= min_samples:
                lo = np.searchsorted(run, run - eps, side="left")
                hi = np.searchsorted(run, run + eps, side="right")
                if np.any(hi - lo >= min_samples):
                    return float(np.median(run))
    return float(np.percentile(toe_heights, 5))


def contact_labels(p21: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Contacts (T, 21) bool from joint positions (T, 21, 3) above a floor at z = 0."""
    out = np.zeros(p21.shape[:2], dtype=bool)
    for j, h in CONTACT_HEIGHT.items():
        out[:, j] = (speed[:, j] < CONTACT_SPEED) & (p21[:, j, 2] < h)
    return out


def resample(seq: PosedSequence, dst_fps: float = TARGET_FPS) -> PosedSequence:
    """
    The motion at `dst_fps` by interpolation: every rotation slerped, the root position linear.

    Output frame k is at time k / dst_fps (frame 0 is the source's first); the last is the
    last at or before the source's end, so no frame is extrapolated.
    """
    n = seq.num_frames
    if n < 2:
        return replace(seq, fps=dst_fps)
    t = np.arange(int(np.floor((n - 1) * dst_fps / seq.fps + 1e-9)) + 1) * (seq.fps / dst_fps)
    i = np.minimum(np.floor(t + 1e-9).astype(np.int64), n - 2)
    a = np.clip(t - i, 0.0, 1.0)
    p = (1.0 - a)[:, None] * seq.p_world_root[i] + a[:, None] * seq.p_world_root[i + 1]
    q_root, q_local = matrix_to_quat(seq.R_world_root), matrix_to_quat(seq.local_rots)
    return PosedSequence(quat_to_matrix(quat_slerp(q_root[i], q_root[i + 1], a)), p,
                         quat_to_matrix(quat_slerp(q_local[i], q_local[i + 1], a[:, None])),
                         dst_fps)


def downsample_indices(n: int, src_fps: float, dst_fps: float = TARGET_FPS) -> np.ndarray:
    """Frame indices for resampling n frames from src_fps >= dst_fps (reference: linspace)."""
    if abs(src_fps - dst_fps) < 1e-3:
        return np.arange(n)
    return np.linspace(0, n - 1, int(n * dst_fps / src_fps)).astype(np.int64)


def training_arrays(seq: PosedSequence, target: TargetSkeleton, floor_z: float | None = None,
                    drop_first: bool = True) -> dict[str, np.ndarray]:
    """
    The stored per-frame fields of one sequence (float32; contacts bool).

    The floor is estimated (unless given) and moved to z = 0 with the toes ~1 cm above it;
    a source under 30 fps is first interpolated to 30 fps (`resample`); contacts use speeds
    at the (then) source rate; the result is then resampled to 30 fps and raw
    frame 0 is dropped from every field after computing the relative CPF motion (§3.3);
    with `drop_first=False` every frame is kept and frame 0's relative motion is the
    identity (for trajectories handed to evaluation, which drop it themselves). Also
    returns `joints_world` (T, 52, 3) and the `floor_z` that was subtracted.
    """
    if seq.fps < TARGET_FPS - 1e-3:
        seq = resample(seq)
    R, p = forward_kinematics(seq.R_world_root, seq.p_world_root, seq.local_rots,
                              target.t_parent_joint)
    speed = joint_speeds(p)
    if floor_z is None:
        floor_z = estimate_floor(p[:, TOE_JOINTS, 2], speed[:, TOE_JOINTS]) - TOE_CLEARANCE
    shift = np.array([0.0, 0.0, floor_z])
    p = p - shift
    contacts = contact_labels(p[:, 1:22], speed[:, 1:22])
    idx = downsample_indices(seq.num_frames, seq.fps)
    R_cpf, p_cpf = head_to_cpf(R[idx, 15], p[idx, 15], target.T_head_cpf)
    T_world_cpf = se3_from_rt(R_cpf, p_cpf)
    rel = se3_relative(T_world_cpf[np.maximum(np.arange(len(idx)) - 1, 0)], T_world_cpf)
    quats = matrix_to_quat(seq.local_rots[idx])
    k = 1 if drop_first else 0
    out = {
        "T_world_root": se3_from_rt(seq.R_world_root[idx], seq.p_world_root[idx] - shift)[k:],
        "body_quats": quats[k:, :21],
        "hand_quats": quats[k:, 21:],
        "contacts": contacts[idx][k:],
        "T_world_cpf": T_world_cpf[k:],
        "T_cpf_tm1_cpf_t": rel[k:],
        "joints_world": p[idx][k:],
    }
    res = {k: v.astype(np.float32) if v.dtype != bool else v for k, v in out.items()}
    res["floor_z"] = np.float64(floor_z)
    return res
