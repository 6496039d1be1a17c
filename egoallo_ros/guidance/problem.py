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

"""The guidance least-squares problem: residuals (§6.1) and their analytic, per-frame Jacobians.

Variables are the local joint rotations of every frame, 21 body joints (+ 30 hand joints when a
hand mode has detections), retracted on the right: q ← q ⊗ exp(δ). The root is not a variable:
it follows from aligning the body's CPF to the input CPF pose (Eq. 10), so the head frame is
fixed in the world and a rotation of a head-chain joint (spine1..head) swings the rest of the
body around that joint instead of the head. With that, the derivative of a joint's world
position / orientation with respect to δ_j is a signed 3×3 block (see `_sign_matrix`), and every
Jacobian here is closed-form; `dense.py` checks them against autograd.

Residual terms touch one, two or three consecutive frames, so JᵀJ is block-banded with
bandwidth 2; `linearize` assembles it directly in banded form (never as a T×T matrix).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
import weakref

import numpy as np
import torch
from torch import Tensor

from egoallo_ros.body.joints import FOOT_HEIGHTS, FOOT_JOINTS, HEAD, LEFT_WRIST, RIGHT_WRIST
from egoallo_ros.body.model import BodyModel, level_plan
from egoallo_ros.geometry import (
    matrix_to_quat,
    quat_normalize,
    quat_to_matrix,
    se3_log,
    so3_exp,
    so3_log,
)
from egoallo_ros.guidance.banded import block_jacobi_pcg, BlockBanded
from egoallo_ros.guidance.lie import q2m, qconj, qmul, se3_jl_inv, skew, so3_jr_inv
from egoallo_ros.guidance.observations import AriaWristObservations, HandObservations
from egoallo_ros.guidance.params import GuidanceParams

NUM_BODY = 21
TORSO_JOINTS: tuple[int, ...] = (0, 1, 2, 5, 8)  # hips, spine1..3 (21-joint indexing)
WRISTS: tuple[int, int] = (LEFT_WRIST, RIGHT_WRIST)
#: Where the conjugate-gradient solve stops: this fraction of the starting preconditioned
#: residual norm, or this many iterations. On the hand-reprojection systems (synthetic clip,
#: T = 128) two iterations reach it; one already gives 99.997 % of the exact step's model
#: decrease.
PCG_RTOL = 1e-3
PCG_MAX_ITERS = 10
#: Reprojected joints per side: the wrist, then its 15 SMPL-H hand joints (= MANO 0..15).
REPROJ_JOINTS: tuple[tuple[int, ...], tuple[int, ...]] = (
    (LEFT_WRIST, *range(21, 36)), (RIGHT_WRIST, *range(36, 51)))


def _ancestors(parents: tuple[int, ...], j: int) -> list[int]:
    """j and its ancestors (51-joint indexing, root excluded)."""
    out = []
    while j >= 0:
        out.append(j)
        j = parents[j]
    return out


def _sign_matrix(parents: tuple[int, ...], num: int) -> np.ndarray:
    """A (num, num): how δ_j (world axis ω_j = R_j δ_j) moves joint k under CPF alignment.

    Without alignment, rotating joint j rotates its subtree about p_j by ω_j (A = +1 where j is
    k or an ancestor of k). The head is pinned to the CPF, so for j on the head chain the
    subtree of j (which holds the head) stays put and everything else rotates by −ω_j
    (A = −1 where k is not in j's subtree). Then dp_k/dδ_j = A·[p_j − p_k]×·R_j and
    dω_k/dδ_j = A·R_j.
    """
    head_chain = set(_ancestors(parents, HEAD))
    A = np.zeros((num, num))
    for k in range(num):
        anc = set(_ancestors(parents, k))
        for j in range(num):
            if j in head_chain:
                A[k, j] = 0.0 if j in anc else -1.0
            elif j in anc:
                A[k, j] = 1.0
    return A


class _Layout:
    """What a problem's structure needs that depends only on the body tree and the term set.

    Built once per (body model, joint count, kinematic terms, dtype, device) and shared by every
    problem of that kind: the streaming guidance builds a small problem for every window, where
    rebuilding these tables cost as much as the LM itself.
    """

    def __init__(self, parents: tuple[int, ...], J: int, wrists: bool, reproj: bool,
                 dtype: torch.dtype, device: torch.device) -> None:
        sign = _sign_matrix(parents, J)
        # A joint's own rotation never moves its position: position terms see sign without
        # its diagonal, so e.g. the fingertip joints (no child is reprojected) stay out of the
        # coupled blocks.
        sign_pos = sign.copy()
        np.fill_diagonal(sign_pos, 0.0)
        self.sign = torch.as_tensor(sign, dtype=dtype, device=device)
        self.sign_pos = torch.as_tensor(sign_pos, dtype=dtype, device=device)
        positions = list(TORSO_JOINTS) + list(FOOT_JOINTS)
        if reproj:
            positions += [j for side in REPROJ_JOINTS for j in side]
        touched = np.abs(sign_pos[positions]).sum(0) > 0
        if wrists:
            touched |= np.abs(sign[list(WRISTS)]).sum(0) > 0
        # Hand joints first: only body joints carry the velocity term (the second band), and
        # the banded solver wants those variables last (`BlockBanded.off2` holds just them).
        self.coupled_joints = sorted((j for j in range(J) if touched[j]),
                                     key=lambda j: (j < NUM_BODY, j))
        self.free_joints = [j for j in range(J) if not touched[j]]
        # Coupled hand joints (reprojection) meet the body's only through the arm chains, whose
        # reprojected keypoints weigh little against the body terms: the conjugate-gradient
        # solve's preconditioner treats each hand and the body as separate systems.
        side = {j: k for k, w in enumerate(WRISTS) for j in range(J) if j >= NUM_BODY
                and sign[j, w] != 0}
        members: dict[int, list[int]] = {}
        for i, j in enumerate(self.coupled_joints):
            members.setdefault(side.get(j, -1), []).append(i)
        #: Ranges of the coupled variables (3 per joint): one per hand, then the body (the
        #: coupled order keeps each contiguous); empty where no hand joint is coupled (the
        #: system is then solved exactly).
        self.coupled_groups: list[slice] = [] if len(members) < 2 else [
            slice(3 * members[k][0], 3 * members[k][-1] + 3)
            for k in sorted(members, key=lambda k: (k < 0, k))]
        assert sum(g.stop - g.start for g in self.coupled_groups) in (0, 3 * len(
            self.coupled_joints)), "coupled groups must be contiguous"
        # FK in level order: each level is a contiguous slice, its parents one gather.
        plan, unorder = level_plan(parents, J)
        self.fk_order = torch.tensor([j for joints, _ in plan for j in joints], device=device)
        self.fk_unorder = torch.tensor(unorder, device=device)
        #: (start, end, parents' indices within the previous level or None for the first).
        self.fk_levels: list[tuple[int, int, Tensor | None]] = []
        start = 0
        for joints, slots in plan:
            par = torch.tensor(slots, device=device) if slots else None
            self.fk_levels.append((start, start + len(joints), par))
            start += len(joints)
        self.sign_cache: dict[tuple, Tensor] = {}
        self.deps_cache: dict[tuple[tuple[int, ...], bool], tuple[list[int], Tensor]] = {}


#: Layouts and shape maps by body model (id, with a weak reference to tell a reused id).
_LAYOUTS: dict[tuple, tuple[weakref.ref, _Layout]] = {}
_SHAPE_MAPS: dict[tuple, tuple[weakref.ref, tuple[Tensor, Tensor]]] = {}


def _cached(cache: dict[tuple, tuple[weakref.ref, Any]], model: BodyModel, key: tuple,
            build: Callable[[], Any]) -> Any:
    full = (id(model),) + key
    hit = cache.get(full)
    if hit is not None and hit[0]() is model:
        return hit[1]
    value = build()
    cache[full] = (weakref.ref(model), value)
    return value


def _shape_map(body_model: BodyModel, device: torch.device) -> tuple[Tensor, Tensor]:
    """The shaped quantities guidance needs as an affine map of the betas.

    base (51·3 + 3,) at β = 0 and dirs (B, 51·3 + 3), the change per unit β_i; columns the
    parent offsets (51, 3) then the head → CPF offset (3). `BodyModel.with_shape` is affine in
    β, so this is exact; it saves shaping the whole mesh for every problem.
    """
    def build() -> tuple[Tensor, Tensor]:
        B = body_model.num_betas
        betas = torch.cat((torch.zeros(1, B), torch.eye(B)))
        shaped = body_model.with_shape(betas)
        out = torch.cat((shaped.t_parent_joint.reshape(B + 1, -1),
                         shaped.T_head_cpf()[..., 4:]), dim=-1)
        return out[0].to(device), (out[1:] - out[0]).to(device)
    return _cached(_SHAPE_MAPS, body_model, (str(device),), build)


def _log_of_matrix(R: Tensor) -> Tensor:
    return so3_log(matrix_to_quat(R))


def _embed_blockdiag(blocks: Tensor, out: Tensor | None = None) -> Tensor:
    """(..., J, 3, 3) per-joint blocks -> (..., 3J, 3J) block-diagonal matrix (into `out`)."""
    J = blocks.shape[-3]
    shape = blocks.shape[:-3] + (3 * J, 3 * J)
    out = blocks.new_zeros(shape) if out is None else out.zero_()
    out.view(blocks.shape[:-3] + (J, 3, J, 3)).diagonal(dim1=-4, dim2=-2).copy_(
        blocks.movedim(-3, -1))
    return out


def _tt(a: Tensor, b: Tensor) -> Tensor:
    """aᵀ b over the last two dims."""
    return a.transpose(-1, -2) @ b


def _gram(blocks: list[Tensor], r: Tensor) -> Tensor:
    """[J₁ … J_k r]ᵀ [J₁ … J_k r] (..., K + 1, K + 1), K the blocks' total columns.

    Every JᵢᵀJⱼ and Jᵢᵀr of a kinematic term in one matmul (r (..., m), each Jᵢ (..., m, kᵢ)).
    Not for the per-joint 3×3 rotation blocks: at large T the wider products cost more there
    than the kernels they save.
    """
    K = torch.cat([*blocks, r[..., None]], dim=-1)
    return K.transpose(-1, -2) @ K


@dataclass
class Evaluation:
    """Residuals at one point, plus what the linearization reuses.

    quats (S, T, J, 4); R (S, T, J, 3, 3) and p (S, T, J, 3) world joint frames; terms maps a
    cost term to its weighted residual tensor; aux holds unweighted logs and rotations the
    Jacobians need; cost (S,) = Σ over terms of the squared weighted residuals.
    """

    quats: Tensor
    R: Tensor
    p: Tensor
    terms: dict[str, Tensor]
    aux: dict[str, Tensor] = field(default_factory=dict)

    @property
    def cost(self) -> Tensor:
        return self.residual_vector().square().sum(-1)

    def residual_vector(self) -> Tensor:
        """All weighted residuals flattened, (S, m) (for the dense reference)."""
        S = self.quats.shape[0]
        return torch.cat([r.reshape(S, -1) for r in self.terms.values()], dim=-1)


@dataclass
class Step:
    """An LM step δ (S, T, J, 3) and, where it was solved inexactly, δᵀr (S,).

    r = −g − (JᵀJ + λI)δ is the solve's residual, so δᵀJᵀJδ = −gᵀδ − λ‖δ‖² − δᵀr; None: the
    solve was exact (r = 0).
    """

    delta: Tensor
    residual_dot: Tensor | None = None


@dataclass
class LinearSystem:
    """JᵀJ and g = Jᵀr at one point, split by structure.

    Only the joints that a kinematic term (torso, feet, wrists, reprojected joints) depends on
    are coupled within a frame; they form one banded system `coupled` (S, T, 3C) with bandwidth
    2. Every other joint has rotation terms only, so it is an independent chain of 3×3 blocks:
    `chains` (S·F, T, 3). g is (S, T, J, 3); coupled / free list the joints of each part.
    """

    coupled: BlockBanded | None
    chains: BlockBanded | None
    coupled_joints: list[int]
    free_joints: list[int]
    g: Tensor
    #: Groups of coupled variables for `block_jacobi_pcg`'s preconditioner; empty: exact.
    groups: list[slice] = field(default_factory=list)

    def _split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        S, T, _, _ = x.shape
        xc = x[:, :, self.coupled_joints].reshape(S, T, -1)
        xf = x[:, :, self.free_joints].permute(0, 2, 1, 3).reshape(-1, T, 3)
        return xc, xf

    def _merge(self, xc: Tensor, xf: Tensor) -> Tensor:
        S, T, J, _ = self.g.shape
        out = self.g.new_zeros(S, T, J, 3)
        if self.coupled_joints:
            out[:, :, self.coupled_joints] = xc.reshape(S, T, -1, 3)
        if self.free_joints:
            out[:, :, self.free_joints] = xf.reshape(S, -1, T, 3).permute(0, 2, 1, 3)
        return out

    def solve(self, damping: Tensor, exact: bool = False) -> Tensor:
        """δ (S, T, J, 3) solving (JᵀJ + λI) δ = −g, λ (S,) (`step`'s δ)."""
        return self.step(damping, exact).delta

    def step(self, damping: Tensor, exact: bool = False) -> Step:
        """`solve`'s δ, and δᵀr where the solve is inexact.

        With `groups` the coupled part is solved by preconditioned conjugate gradients, to
        `PCG_RTOL`, whose residual gives δᵀr (the chains are solved exactly: r = 0 there) for
        the LM's predicted decrease. `exact` factors it whole instead.
        """
        bc, bf = self._split(-self.g)
        xc, xf = bc, bf
        residual_dot = None
        if self.coupled is not None:
            if self.groups and not exact:
                xc, rc = block_jacobi_pcg(self.coupled, bc, damping, self.groups, PCG_RTOL,
                                          PCG_MAX_ITERS)
                residual_dot = (xc * rc).reshape(xc.shape[0], -1).sum(-1)
            else:
                xc = self.coupled.solve(bc, damping)
        if self.chains is not None:
            xf = self.chains.solve(bf, damping.repeat_interleave(len(self.free_joints)))
        return Step(self._merge(xc, xf), residual_dot)

    def quadratic(self, x: Tensor) -> Tensor:
        """xᵀ(JᵀJ)x per sample, (S,)."""
        S = x.shape[0]
        xc, xf = self._split(x)
        out = x.new_zeros(S)
        if self.coupled is not None:
            out = out + (xc * self.coupled.matvec(xc)).reshape(S, -1).sum(-1)
        if self.chains is not None:
            out = out + (xf * self.chains.matvec(xf)).reshape(S, -1).sum(-1)
        return out

    def to_dense(self) -> Tensor:
        """JᵀJ (S, T·J·3, T·J·3) in (frame, joint, axis) order; small T only."""
        S, T, J, _ = self.g.shape
        H = self.g.new_zeros(S, T, J, 3, T, J, 3)
        c = self.coupled_joints
        if self.coupled is not None:
            Hc = self.coupled.to_dense().reshape(S, T, len(c), 3, T, len(c), 3)
            for a, ja in enumerate(c):
                for b, jb in enumerate(c):
                    H[:, :, ja, :, :, jb, :] = Hc[:, :, a, :, :, b, :]
        if self.chains is not None:
            Hf = self.chains.to_dense().reshape(S, -1, T, 3, T, 3)
            for k, j in enumerate(self.free_joints):
                H[:, :, j, :, :, j, :] = Hf[:, k]
        return H.reshape(S, T * J * 3, T * J * 3)


class GuidanceProblem:
    """One guidance solve: fixed data (CPF poses, shape, contacts, observations) + init pose.

    Args:
        body_model: the SMPL-H-layout model.
        T_world_cpf: (T, 7) world CPF poses of the output frames (unshifted).
        betas: (S, T, 16); the mean over time is the fixed shape.
        body_rotmats: (S, T, 21, 3, 3) initial body rotations (x̂₀).
        contacts: (S, T, 21) raw predicted contacts (not thresholded).
        hand_rotmats: (S, T, 30, 3, 3) initial hand rotations (may be non-orthogonal) or None.
        hands / aria: observations for the hand terms, or None.
        dtype: working precision.
        floor_z: the floor's world height (for `GuidanceParams.skate_height_gate`).
    """

    def __init__(self, body_model: BodyModel, T_world_cpf: Tensor, betas: Tensor,
                 body_rotmats: Tensor, contacts: Tensor, hand_rotmats: Tensor | None,
                 params: GuidanceParams, hands: HandObservations | None = None,
                 aria: AriaWristObservations | None = None,
                 dtype: torch.dtype = torch.float32, floor_z: float = 0.0) -> None:
        device = body_rotmats.device
        self.params = params
        self.dtype = dtype
        S, T = body_rotmats.shape[:2]
        self.S, self.T = S, T
        if T_world_cpf.shape != (T, 7):
            raise ValueError(f"T_world_cpf must be ({T}, 7) for {T} frames, "
                             f"got {tuple(T_world_cpf.shape)}")
        for name, obs in (("hands", hands), ("aria", aria)):
            if obs is not None and obs.num_frames != T:
                raise ValueError(f"{name} observations cover {obs.num_frames} frames, "
                                 f"the state has {T}")
        self.optimize_hands = bool(params.hand_quat_priors and hands is not None
                                   and hand_rotmats is not None)
        self.use_hamer_pose = self.optimize_hands and params.hamer_local_pose
        self.use_hamer_wrist = self.optimize_hands and params.hamer_wrist_pose
        self.use_reproj = self.optimize_hands and params.hamer_reproj
        self.use_aria = bool(params.aria_wrists and aria is not None)
        J = 51 if self.optimize_hands else NUM_BODY
        self.J = J

        wrists = self.use_hamer_wrist or self.use_aria
        layout = _cached(_LAYOUTS, body_model, (J, wrists, self.use_reproj, dtype, str(device)),
                         lambda: _Layout(body_model.parent_indices, J, wrists, self.use_reproj,
                                         dtype, device))
        self.layout = layout
        self.sign, self.sign_pos = layout.sign, layout.sign_pos
        self.coupled_joints, self.free_joints = layout.coupled_joints, layout.free_joints
        self._buffers: dict[str, Tensor] = {}

        base, dirs = _shape_map(body_model, device)
        mean_betas = betas.to(device=device, dtype=torch.float32).mean(dim=1)  # (S, B')
        shaped = base + mean_betas @ dirs[:mean_betas.shape[-1]]  # (S, 51·3 + 3)
        t_parent = shaped[:, :-3].reshape(S, 1, -1, 3)[:, :, :J].to(dtype)  # (S, 1, J, 3)
        self.t_parent_ordered = t_parent[:, :, layout.fk_order]
        self.cpf_offset = shaped[:, None, -3:].to(dtype)  # (S, 1, 3) p_cpf − p_head
        T_world_cpf = T_world_cpf.to(device=device, dtype=dtype)
        self.R_world_cpf = quat_to_matrix(T_world_cpf[:, :4])  # (T, 3, 3)
        self.p_world_cpf = T_world_cpf[:, 4:]
        # The CPF frame has the head's orientation; the head sits at the CPF minus its offset.
        self.p_world_head = self.p_world_cpf - (self.R_world_cpf @ self.cpf_offset[..., None]
                                                )[..., 0]  # (S, T, 3)
        self.fk_bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype, device=device)

        q0 = matrix_to_quat(body_rotmats.to(dtype))
        if self.optimize_hands and hand_rotmats is not None:  # optimize_hands implies it
            q0 = torch.cat((q0, matrix_to_quat(hand_rotmats.to(dtype))), dim=2)
        self.q_init = q0  # (S, T, J, 4)
        w_prior = [params.prior_quat_weight] * NUM_BODY + \
            [params.hand_quat_prior_weight] * (J - NUM_BODY)
        w_smooth = [params.body_quat_smoothness_weight] * NUM_BODY + \
            [params.hand_quat_smoothness_weight] * (J - NUM_BODY)
        self.w_prior = torch.tensor(w_prior, dtype=dtype, device=device)
        self.w_smooth = torch.tensor(w_smooth, dtype=dtype, device=device)
        feet = list(FOOT_JOINTS)
        c = contacts.to(device=device, dtype=dtype)[..., feet]
        self.contact_pair = 0.5 * (c[:, :-1] + c[:, 1:])  # (S, T-1, 4)
        #: Which axes of a foot's frame-to-frame motion the skating term penalizes (3,).
        self.skate_axes = torch.tensor([1.0, 1.0, params.skate_vertical_scale],
                                       dtype=dtype, device=device)
        # The LM starts by evaluating q_init: keep its FK (a streamed window's problem is tiny,
        # so every pass over the tree shows).
        self._fk_init = self.forward_kinematics(q0)
        p0 = self._fk_init[1]
        self.p_torso_init = p0[:, :, list(TORSO_JOINTS)]
        if params.skate_height_gate:
            H = torch.tensor(FOOT_HEIGHTS, dtype=dtype, device=device)
            z = (p0[:, :, feet, 2] - floor_z) / H  # (S, T, 4), in contact heights
            gate = torch.where(z < 1.0, 2.0 - 2.0 ** z.clamp(0.0, 1.0), torch.zeros_like(z))
            self.contact_pair = self.contact_pair * 0.5 * (gate[:, :-1] + gate[:, 1:])

        if hands is not None and (self.use_hamer_pose or self.use_hamer_wrist
                                  or self.use_reproj):
            h = hands.to(dtype, device)
            T_cam_cpf = h.T_camera_cpf
            R_cam_cpf = quat_to_matrix(T_cam_cpf[:4])
            # T_cam_world(t) = T_cam_cpf · T_world_cpf(t)⁻¹.
            self.R_cam_world = R_cam_cpf @ self.R_world_cpf.transpose(-1, -2)  # (T, 3, 3)
            self.t_cam_world = T_cam_cpf[4:] - (self.R_cam_world @ self.p_world_cpf[..., None]
                                                )[..., 0]
            det = h.detected.to(dtype)  # (T, 2)
            self.mask_hamer = det
            self.hamer_quats = h.hand_quats.reshape(T, 30, 4)  # left 15 then right 15
            self.R_obs_wrist = quat_to_matrix(h.T_camera_wrist[..., :4])  # (T, 2, 3, 3)
            self.t_obs_wrist = h.T_camera_wrist[..., 4:]
            kp = h.keypoints[:, :, :16]
            self.uv_obs = kp[..., :2] / kp[..., 2:].clamp_min(1e-6)  # (T, 2, 16, 2)
            self.mask_reproj = (h.detected & h.has_keypoints).to(dtype)
        if self.use_aria and aria is not None:  # use_aria implies it
            a = aria.to(dtype, device)
            self.aria_R = a.target_rotations()  # (T, 2, 3, 3)
            self.aria_p = a.wrist
            ok = a.valid & (a.confidence > params.aria_min_confidence)
            self.aria_conf = torch.where(ok, a.confidence, torch.zeros_like(a.confidence))

    # ----------------------------------------------------------------------------------------
    # Kinematics

    def forward_kinematics(self, quats: Tensor) -> tuple[Tensor, Tensor]:
        """World rotations (S, T, J, 3, 3) and positions (S, T, J, 3) under CPF alignment.

        FK with the root at identity, one batched step per tree level; then Eq. 10: the root is
        the pose that puts T_root_head · T_head_cpf onto T_world_cpf.
        """
        lay = self.layout
        R_loc = q2m(quats.index_select(2, lay.fk_order))
        # Local 4×4 transforms [R t; 0 1], world ones as their top 3×4 rows: one gather and one
        # matmul per tree level.
        t = self.t_parent_ordered.expand(R_loc.shape[:-1])
        M = torch.cat((torch.cat((R_loc, t[..., None]), dim=-1),
                       self.fk_bottom.expand(R_loc.shape[:-2] + (1, 4))), dim=-2)
        Ws: list[Tensor] = []
        for a, b, par in lay.fk_levels:
            if par is None:  # children of the root
                Ws.append(M[:, :, a:b, :3])
            else:  # parents all sit on the previous level
                Ws.append(Ws[-1].index_select(2, par) @ M[:, :, a:b])
        W = torch.cat(Ws, dim=2).index_select(2, lay.fk_unorder)  # (S, T, J, 3, 4)
        W_head = W[:, :, HEAD]
        R_wr = self.R_world_cpf @ W_head[..., :3].transpose(-1, -2)
        p_wr = self.p_world_head - (R_wr @ W_head[..., 3:])[..., 0]
        W_w = R_wr[:, :, None] @ W
        R_w = W_w[..., :3]
        p_w = W_w[..., 3] + p_wr[:, :, None]
        return R_w, p_w

    def retract(self, quats: Tensor, delta: Tensor) -> Tensor:
        """q ⊗ exp(δ), normalized; quats (S, T, J, 4), delta (S, T, J, 3)."""
        return quat_normalize(qmul(quats, so3_exp(delta)))

    # ----------------------------------------------------------------------------------------
    # Residuals

    def evaluate(self, quats: Tensor) -> Evaluation:
        """All weighted residuals at `quats` (S, T, J, 4).

        The rotation residuals' quaternions are logged in one batched call (op count, not
        flops, bounds this at T ≤ 1024); rotation matrices the Jacobians need are left to
        `linearize`, so rejected LM steps never pay for them.
        """
        P = self.params
        R, p = self._fk_init if quats is self.q_init else self.forward_kinematics(quats)
        terms: dict[str, Tensor] = {}
        aux: dict[str, Tensor] = {}
        nb = NUM_BODY

        qi = qconj(quats)
        d = qmul(qi, self.q_init)  # prior: log(q⁻¹ ⊗ q_init)
        rel = qmul(qi[:, :-1], quats[:, 1:])  # smoothness: log(q_t⁻¹ q_{t+1})
        db = d[:, :, :nb]
        dd = qmul(qconj(db[:, :-1]), db[:, 1:])  # delta smoothness: log(d_t⁻¹ d_{t+1})
        va, vb = rel[:, :-1, :nb], rel[:, 1:, :nb]
        vM = qmul(qconj(va), vb)  # velocity smoothness: log((q_t⁻¹q_{t+1})⁻¹ (q_{t+1}⁻¹q_{t+2}))
        parts = {"prior": d, "smooth": rel, "delta": dd, "vel": vM}
        if self.use_hamer_pose:
            parts["hamer_pose"] = qmul(qi[:, :, nb:], self.hamer_quats)
        flat = torch.cat([v.reshape(-1, 4) for v in parts.values()])
        logs = so3_log(flat)
        aux["logs"] = logs
        offset = 0
        for name, v in parts.items():
            size = v[..., 0].numel()
            aux[name] = logs[offset:offset + size].reshape(v.shape[:-1] + (3,))
            offset += size
        aux["delta_next"] = db[:, 1:]
        aux["vel_b"] = vb
        aux["vel_M"] = vM

        terms["prior_quat"] = self.w_prior[:, None] * aux["prior"]
        terms["prior_pos"] = P.prior_pos_weight * (p[:, :, list(TORSO_JOINTS)]
                                                   - self.p_torso_init)
        terms["smooth"] = self.w_smooth[:, None] * aux["smooth"]
        terms["delta_smooth"] = P.body_quat_delta_smoothness_weight * aux["delta"]
        terms["vel_smooth"] = P.body_quat_vel_smoothness_weight * aux["vel"]
        # Foot skating, weighted by the mean raw contact of the two frames.
        pf = p[:, :, list(FOOT_JOINTS)]
        terms["skate"] = (P.skate_weight * self.contact_pair[..., None] * self.skate_axes
                          * (pf[:, :-1] - pf[:, 1:]))

        if self.use_hamer_pose:
            w = P.hand_quat_weight * self.mask_hamer.repeat_interleave(15, dim=1)  # (T, 30)
            terms["hamer_pose"] = w[..., None] * aux["hamer_pose"]
        if self.use_hamer_wrist:
            Rw, pw = R[:, :, list(WRISTS)], p[:, :, list(WRISTS)]  # (S, T, 2, ...)
            Rcw = self.R_cam_world[:, None]
            R_pred = Rcw @ Rw
            t_pred = (Rcw @ pw[..., None])[..., 0] + self.t_cam_world[:, None]
            R_E = R_pred.transpose(-1, -2) @ self.R_obs_wrist
            t_E = (R_pred.transpose(-1, -2) @ (self.t_obs_wrist - t_pred)[..., None])[..., 0]
            e = se3_log(torch.cat((matrix_to_quat(R_E), t_E), dim=-1))
            aux["wrist_se3"] = e
            scale = e.new_tensor([P.hamer_abspos_weight] * 3 + [P.hamer_ori_weight] * 3)
            terms["hamer_wrist"] = self.mask_hamer[..., None] * scale * e
        if self.use_reproj:
            idx = [j for side in REPROJ_JOINTS for j in side]
            pc = (self.R_cam_world[:, None] @ p[:, :, idx, :, None])[..., 0] \
                + self.t_cam_world[:, None]
            pc = pc.reshape(pc.shape[:2] + (2, 16, 3))
            aux["reproj_pc"] = pc
            uv = pc[..., :2] / pc[..., 2:].clamp_min(1e-6)
            w = P.hand_reproj_weight * self.mask_reproj  # (T, 2)
            terms["reproj"] = w[..., None, None] * (uv - self.uv_obs)
        if self.use_aria:
            Rw, pw = R[:, :, list(WRISTS)], p[:, :, list(WRISTS)]
            r_rot = _log_of_matrix(self.aria_R.transpose(-1, -2) @ Rw)
            aux["aria_rot"] = r_rot
            c = self.aria_conf[..., None]
            terms["aria_wrist"] = torch.cat(
                (c * P.aria_wrist_pos_weight * (pw - self.aria_p),
                 c * P.aria_wrist_ori_weight * r_rot), dim=-1)
        return Evaluation(quats, R, p, terms, aux)

    # ----------------------------------------------------------------------------------------
    # Linearization

    def _blockdiag_buffer(self, name: str, blocks: Tensor) -> Tensor:
        """`_embed_blockdiag(blocks)` written into a buffer this problem reuses.

        The coupled blocks are the largest tensors of an iteration (96 MB each at T = 1024);
        a fresh allocation of that size pays its page faults every time. So the system
        `linearize` returns is only valid until the next `linearize` (as the LM uses it).
        """
        J = blocks.shape[-3]
        shape = blocks.shape[:-3] + (3 * J, 3 * J)
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape or buf.dtype != blocks.dtype:
            buf = self._buffers[name] = blocks.new_empty(shape)
        return _embed_blockdiag(blocks, buf)

    def _dependencies(self, targets: list[int], rotation: bool = False
                      ) -> tuple[list[int], Tensor]:
        """The coupled joints that move any of `targets`, and their coupled-block columns.

        Position only, or position and orientation (`rotation`: the target's own joint too).
        Three columns per joint; cached per target list.
        """
        key = (tuple(targets), rotation)
        if key not in self.layout.deps_cache:
            sign = self.sign if rotation else self.sign_pos
            moves = sign[targets].abs().sum(0) > 0
            joints = [j for j in self.coupled_joints if bool(moves[j])]
            pos = {j: i for i, j in enumerate(self.coupled_joints)}
            cols = torch.tensor([3 * pos[j] + a for j in joints for a in range(3)],
                                device=self.sign.device)
            self.layout.deps_cache[key] = (joints, cols)
        return self.layout.deps_cache[key]

    def _signs(self, targets: list[int], variables: list[int], rotation: bool) -> Tensor:
        """sign[k, j] (`sign_pos` for positions) expanded over the variable axes, (K, 1, 3V)."""
        key = (tuple(targets), tuple(variables), rotation)
        if key not in self.layout.sign_cache:
            sg = (self.sign if rotation else self.sign_pos)[targets][:, variables]
            self.layout.sign_cache[key] = sg[:, None, :, None].expand(
                len(targets), 1, len(variables), 3).reshape(len(targets), 1, -1)
        return self.layout.sign_cache[key]

    def _position_jacobian(self, ev: Evaluation, targets: list[int], variables: list[int],
                           A: Tensor | None = None) -> Tensor:
        """d (A_k p_k) / d δ_j (S, T, K, m, 3V) for target joints k and variable joints j.

        A (S, T, K, m, 3): row maps held fixed (e.g. a projection's); None: the positions
        themselves (m = 3). Block (k, j) = sign·A_k[p_j − p_k]×R_j = sign·(A_k[p_j]×R_j −
        (A_k[p_k]×)R_j): one (K·m × 6)·(6 × 3V) product per frame, so a map costs nothing
        beyond it (no (K, 3, 3V) Jacobian in between).
        """
        S, T = ev.p.shape[:2]
        K, V = len(targets), len(variables)
        Rv = ev.R[:, :, variables]  # (S, T, V, 3, 3)
        Rv_row = Rv.permute(0, 1, 3, 2, 4).reshape(S, T, 3, 3 * V)
        X_row = (skew(ev.p[:, :, variables]) @ Rv).permute(0, 1, 3, 2, 4).reshape(S, T, 3, 3 * V)
        P = skew(ev.p[:, :, targets])  # (S, T, K, 3, 3)
        if A is None:
            lhs = torch.cat((torch.eye(3, dtype=P.dtype, device=P.device).expand_as(P), -P), -1)
        else:
            lhs = torch.cat((A, -(A @ P)), dim=-1)
        m = lhs.shape[-2]
        out = (lhs.reshape(S, T, K * m, 6) @ torch.cat((X_row, Rv_row), dim=-2))
        return out.reshape(S, T, K, m, 3 * V) * self._signs(targets, variables, rotation=False)

    def _rotation_jacobian(self, ev: Evaluation, targets: list[int],
                           variables: list[int]) -> Tensor:
        """d ω_k (world axis) / d δ_j (S, T, K, 3, 3V): sign·R_j."""
        S, T = ev.p.shape[:2]
        Rv_row = ev.R[:, :, variables].permute(0, 1, 3, 2, 4).reshape(S, T, 1, 3, -1)
        return Rv_row * self._signs(targets, variables, rotation=True)

    def linearize(self, ev: Evaluation) -> LinearSystem:
        """JᵀJ (banded) and g = Jᵀr at `ev`; valid until the next call (shared buffers)."""
        P = self.params
        S, T, J = self.S, self.T, self.J
        nb = NUM_BODY
        dt = self.dtype
        dev = ev.quats.device
        # Per-joint 3×3 blocks of the rotation terms: (t, t), (t+1, t), (t+2, t).
        jd = torch.zeros(S, T, J, 3, 3, dtype=dt, device=dev)
        j1 = torch.zeros(S, max(T - 1, 0), J, 3, 3, dtype=dt, device=dev)
        j2 = torch.zeros(S, max(T - 2, 0), J, 3, 3, dtype=dt, device=dev)
        g = torch.zeros(S, T, J, 3, dtype=dt, device=dev)

        def unary(Jm: Tensor, r: Tensor, sl: slice) -> None:
            jd[:, :, sl] += _tt(Jm, Jm)
            g[:, :, sl] += (_tt(Jm, r[..., None]))[..., 0]

        # One batched Jr⁻¹ for every rotation log (Jl⁻¹(φ) = Jr⁻¹(φ)ᵀ), one batch of matrices.
        jr_all = so3_jr_inv(ev.aux["logs"])
        jr: dict[str, Tensor] = {}
        offset = 0
        for name in ("prior", "smooth", "delta", "vel", "hamer_pose"):
            if name in ev.aux:
                shape = ev.aux[name].shape[:-1]
                size = ev.aux[name][..., 0].numel()
                jr[name] = jr_all[offset:offset + size].reshape(shape + (3, 3))
                offset += size
        mats_in = (ev.aux["delta_next"], ev.aux["vel_b"], ev.aux["vel_M"])
        mats = q2m(torch.cat([m.reshape(-1, 4) for m in mats_in]))
        sizes = [m[..., 0].numel() for m in mats_in]
        R_dnext, R_b, R_M = (m.reshape(x.shape[:-1] + (3, 3)) for m, x in
                             zip(torch.split(mats, sizes), mats_in))

        # Priors: r = log(q⁻¹ q0), dr/dδ = −Jl⁻¹(r).
        Jp = -self.w_prior[:, None, None] * jr["prior"].transpose(-1, -2)
        unary(Jp, ev.terms["prior_quat"], slice(None))
        if self.use_hamer_pose:
            w = P.hand_quat_weight * self.mask_hamer.repeat_interleave(15, dim=1)
            Jh = -w[..., None, None] * jr["hamer_pose"].transpose(-1, -2)
            unary(Jh, ev.terms["hamer_pose"], slice(nb, None))
        if T >= 2:
            # Smoothness: ∂/∂δ_t = −Jl⁻¹(r), ∂/∂δ_{t+1} = Jr⁻¹(r).
            w = self.w_smooth[:, None, None]
            Jb = w * jr["smooth"]
            self._pair(jd, j1, g, -Jb.transpose(-1, -2), Jb, ev.terms["smooth"], slice(None))
            # Delta smoothness: ±Jr⁻¹(r)·R(d_{t+1})ᵀ.
            Ja = P.body_quat_delta_smoothness_weight * jr["delta"] @ R_dnext.transpose(-1, -2)
            self._pair(jd, j1, g, Ja, -Ja, ev.terms["delta_smooth"], slice(0, nb))
        if T >= 3:
            # Velocity smoothness: Jr⁻¹R(b)ᵀ, −Jr⁻¹(R(M)ᵀ + R(b)ᵀ), Jr⁻¹.
            r = ev.terms["vel_smooth"]
            Jc = P.body_quat_vel_smoothness_weight * jr["vel"]
            RbT = R_b.transpose(-1, -2)
            Ja = Jc @ RbT
            Jb = -Jc @ (R_M.transpose(-1, -2) + RbT)
            sl = slice(0, nb)
            jd[:, :-2, sl] += _tt(Ja, Ja)
            jd[:, 1:-1, sl] += _tt(Jb, Jb)
            jd[:, 2:, sl] += _tt(Jc, Jc)
            j1[:, :-1, sl] += _tt(Jb, Ja)
            j1[:, 1:, sl] += _tt(Jc, Jb)
            j2[:, :, sl] += _tt(Jc, Ja)
            g[:, :-2, sl] += _tt(Ja, r[..., None])[..., 0]
            g[:, 1:-1, sl] += _tt(Jb, r[..., None])[..., 0]
            g[:, 2:, sl] += _tt(Jc, r[..., None])[..., 0]

        # Dense per-frame blocks from kinematic terms. Each term only moves with the joints
        # above its targets (plus the head chain, through the CPF alignment), so its Jacobian
        # and Gram matrix are built on those columns and scattered into the coupled blocks.
        cj = self.coupled_joints
        n = 3 * len(cj)
        Dk = self._blockdiag_buffer("Dk", jd[:, :, cj])
        B1k = self._blockdiag_buffer("B1k", j1[:, :, cj])
        gk = torch.zeros(S, T, n, dtype=dt, device=dev)
        rows: list[tuple[Tensor, Tensor, Tensor]] = []  # unary (J (S,T,m,k), r (S,T,m), cols)

        def add_gram(M: Tensor, block: Tensor, cols: Tensor) -> None:
            """M[..., cols, cols] += block (M (S, T', n, n), block (S, T', k, k))."""
            flat = (cols[:, None] * n + cols[None, :]).reshape(-1)
            M.view(S, M.shape[1], n * n).index_add_(2, flat, block.reshape(S, M.shape[1], -1))

        torso = list(TORSO_JOINTS)
        vt, ct = self._dependencies(torso)
        Jt = self._position_jacobian(ev, torso, vt).reshape(S, T, -1, len(ct))
        rows.append((P.prior_pos_weight * Jt, ev.terms["prior_pos"].reshape(S, T, -1), ct))
        if T >= 2:
            feet = list(FOOT_JOINTS)
            vf, cf = self._dependencies(feet)
            Jf = self._position_jacobian(ev, feet, vf) * self.skate_axes[:, None]  # (S,T,4,3,k)
            c = P.skate_weight * self.contact_pair  # (S, T-1, 4)
            Ja = (c[..., None, None] * Jf[:, :-1]).reshape(S, T - 1, -1, len(cf))
            Jb = -(c[..., None, None] * Jf[:, 1:]).reshape(S, T - 1, -1, len(cf))
            r = ev.terms["skate"].reshape(S, T - 1, -1)
            k = len(cf)
            G = _gram([Ja, Jb], r)
            add_gram(Dk[:, :-1], G[..., :k, :k], cf)
            add_gram(Dk[:, 1:], G[..., k:-1, k:-1], cf)
            add_gram(B1k, G[..., k:-1, :k], cf)
            gk[:, :-1].index_add_(2, cf, G[..., :k, -1])
            gk[:, 1:].index_add_(2, cf, G[..., k:-1, -1])
        if self.use_hamer_wrist or self.use_aria:
            for side, wrist in enumerate(WRISTS):
                vw, cw = self._dependencies([wrist], rotation=True)
                Jpw = self._position_jacobian(ev, [wrist], vw)[:, :, 0]  # (S, T, 3, k)
                Jrw = self._rotation_jacobian(ev, [wrist], vw)[:, :, 0]
                RwT = ev.R[:, :, wrist].transpose(-1, -2)  # (S, T, 3, 3)
                # Right-tangent perturbation of the wrist frame: ξ = (Rᵀ dp, Rᵀ ω).
                xi = torch.cat((RwT @ Jpw, RwT @ Jrw), dim=-2)  # (S, T, 6, k)
                if self.use_hamer_wrist:
                    scale = xi.new_tensor([P.hamer_abspos_weight] * 3 + [P.hamer_ori_weight] * 3)
                    w = self.mask_hamer[:, side, None] * scale  # (T, 6)
                    Je = -w[..., None] * (se3_jl_inv(ev.aux["wrist_se3"][:, :, side]) @ xi)
                    rows.append((Je, ev.terms["hamer_wrist"][:, :, side], cw))
                if self.use_aria:
                    c = self.aria_conf[:, side, None, None]  # (T, 1, 1)
                    Jpos = c * P.aria_wrist_pos_weight * Jpw
                    Jrot = c * P.aria_wrist_ori_weight * (
                        so3_jr_inv(ev.aux["aria_rot"][:, :, side]) @ xi[..., 3:, :])
                    rows.append((torch.cat((Jpos, Jrot), dim=-2),
                                 ev.terms["aria_wrist"][:, :, side], cw))
        if self.use_reproj:
            pc_all = ev.aux["reproj_pc"]  # (S, T, 2, 16, 3)
            for side, idx in enumerate(REPROJ_JOINTS):
                w = P.hand_reproj_weight * self.mask_reproj[:, side]  # (T,)
                vr, cr = self._dependencies(list(idx))
                pc = pc_all[:, :, side]
                z = pc[..., 2].clamp_min(1e-6)
                zero = torch.zeros_like(z)
                Pi = torch.stack((1 / z, zero, -pc[..., 0] / (z * z),
                                  zero, 1 / z, -pc[..., 1] / (z * z)), dim=-1)
                Pi = Pi.reshape(pc.shape[:-1] + (2, 3)) @ self.R_cam_world[:, None]
                Jrep = self._position_jacobian(  # (S, T, 16, 2, k)
                    ev, list(idx), vr, w[:, None, None, None] * Pi)
                rows.append((Jrep.reshape(S, T, -1, len(cr)),
                             ev.terms["reproj"][:, :, side].reshape(S, T, -1), cr))
        for Jm, r, cols in rows:
            G = _gram([Jm], r.reshape(S, T, -1))
            add_gram(Dk, G[..., :-1, :-1], cols)
            gk.index_add_(2, cols, G[..., :-1, -1])
        g[:, :, cj] += gk.reshape(S, T, len(cj), 3)

        body_cj = [j for j in cj if j < nb]  # the last of the coupled joints
        coupled = BlockBanded(Dk, B1k, _embed_blockdiag(j2[:, :, body_cj]))
        chains = None
        fj = self.free_joints
        if fj:
            def chain(x: Tensor) -> Tensor:
                # Explicit batch size: with T = 2 the second band has no frames.
                return x[:, :, fj].permute(0, 2, 1, 3, 4).reshape(S * len(fj), x.shape[1], 3, 3)
            has_vel = any(j < nb for j in fj)
            chains = BlockBanded(chain(jd), chain(j1), chain(j2) if has_vel else None)
        return LinearSystem(coupled, chains, cj, fj, g, self.layout.coupled_groups)

    @staticmethod
    def _pair(jd: Tensor, j1: Tensor, g: Tensor, Ja: Tensor, Jb: Tensor, r: Tensor,
              sl: slice) -> None:
        """Accumulate a (t, t+1) rotation term's per-joint blocks."""
        jd[:, :-1, sl] += _tt(Ja, Ja)
        jd[:, 1:, sl] += _tt(Jb, Jb)
        j1[:, :, sl] += _tt(Jb, Ja)
        g[:, :-1, sl] += _tt(Ja, r[..., None])[..., 0]
        g[:, 1:, sl] += _tt(Jb, r[..., None])[..., 0]
