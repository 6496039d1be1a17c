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

"""Fit the body model's hand (wrist + 15 joints + 5 fingertips) to 21 detected keypoints.

Why: the guidance's hand terms want what HaMeR gives the reference (§8.1–8.4): 15 local hand
joint rotations used directly as SMPL-H hand joints, and the wrist pose in the camera frame.
MediaPipe gives keypoints only, so a small batched Levenberg–Marquardt fit of the body model's
own hand skeleton turns them into that observation; fitting our model (not MANO) keeps the
observation in the exact joint frames the guidance's forward kinematics produces.

Keypoints are in MANO order (wrist; index, middle, pinky, ring, thumb joints 1–3; tips of
thumb, index, middle, ring, pinky): 0..15 are the wrist and the SMPL-H hand joints in SMPL-H
order, so joint k of the fit is keypoint k + 1. The body model has no fingertip joints: tips
are the skinned mesh's fingertip vertices at rest, rigidly attached to the distal joints.

Residuals (each divided by its σ): 3-D keypoints about their centroid (shape and articulation,
σ_rel), absolute 3-D keypoints (σ_abs, loose: monocular depth from a detector's hand size is
uncertain), optional 2-D normalized image coordinates (σ_px / f; these place the hand), soft
joint limits in anatomical axes (flexion, abduction, twist) and a zero-mean pose prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from egoallo_ros.body.joints import LEFT_HAND_SLICE, RIGHT_HAND_SLICE
from egoallo_ros.body.model import BodyModel, ShapedBody
from egoallo_ros.geometry import (
    matrix_to_quat,
    quat_to_matrix,
    skew,
    so3_exp,
    so3_log,
    so3_matrix_exp,
)
from egoallo_ros.guidance.lie import so3_jr
from egoallo_ros.io.camera import RECTIFIED_FOCAL

SIDES = ("left", "right")
NUM_KEYPOINTS = 21
#: Parent of each of the 15 hand joints within the hand (-1 = the wrist).
HAND_PARENTS: tuple[int, ...] = (-1, 0, 1, -1, 3, 4, -1, 6, 7, -1, 9, 10, -1, 12, 13)
#: The distal hand joint (0..14) carrying each MANO fingertip: thumb, index, middle, ring, pinky.
TIP_JOINTS: tuple[int, ...] = (14, 2, 5, 11, 8)
#: MANO keypoints of the wrist and the finger bases (fixed by the wrist pose alone).
PALM_KEYPOINTS: tuple[int, ...] = (0, 1, 4, 7, 10, 13)
#: MANO 21-keypoint bones (parent, child), for drawing.
MANO_BONES: tuple[tuple[int, int], ...] = tuple(
    [(0 if p < 0 else p + 1, j + 1) for j, p in enumerate(HAND_PARENTS)]
    + [(j + 1, 16 + t) for t, j in enumerate(TIP_JOINTS)])
_THUMB = (12, 13, 14)


def _limits() -> tuple[Tensor, Tensor, Tensor]:
    """Lower, upper (15, 3) radians in (flexion, abduction, twist); prior σ (15, 3).

    Finger MCPs flex −20°..100° and abduct ±20°; PIP/DIP are near hinges. The thumb's axes
    from the rest geometry are only approximately anatomical, so its box is loose.
    """
    lo, hi, sig = [], [], []
    for j in range(15):
        k = j % 3
        if j in _THUMB:
            lo.append([(-0.9, -0.9, -0.5), (-0.6, -0.6, -0.35), (-0.5, -0.4, -0.25)][k])
            hi.append([(0.9, 0.9, 0.5), (1.3, 0.6, 0.35), (1.6, 0.4, 0.25)][k])
            sig.append((0.8, 0.8, 0.3))
        else:
            lo.append([(-0.35, -0.35, -0.15), (-0.1, -0.1, -0.1), (-0.2, -0.1, -0.1)][k])
            hi.append([(1.75, 0.35, 0.15), (1.9, 0.1, 0.1), (1.5, 0.1, 0.1)][k])
            sig.append((1.0, 0.3, 0.1))
    return (torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64),
            torch.tensor(sig, dtype=torch.float64))


@dataclass(frozen=True)
class HandSkeleton:
    """One side's hand of a shaped body model, in the wrist frame (float64).

    offsets (15, 3): each hand joint's rest offset from its parent (SMPL-H t_parent_joint,
    axis-aligned rest frames); tip_offsets (5, 3): fingertip in its distal joint's frame;
    axes (15, 3, 3): columns = flexion, abduction, twist axes in the joint's local frame;
    lower / upper / prior_sigma (15, 3) in those axes (radians). `stack` makes one with a
    leading batch axis on every tensor, to fit hands of both sides in one batch.
    """

    side: str
    offsets: Tensor
    tip_offsets: Tensor
    axes: Tensor
    lower: Tensor
    upper: Tensor
    prior_sigma: Tensor

    @classmethod
    def from_body(cls, side: str, model: BodyModel | None = None,
                  betas: Tensor | None = None) -> HandSkeleton:
        """Build from the body model (None = the shipped one) and betas (None = mean shape)."""
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        model = BodyModel.load() if model is None else model
        betas = torch.zeros(model.num_betas) if betas is None else betas
        shaped = model.with_shape(betas.reshape(-1).to(model.v_template))
        return cls._from_shaped(side, shaped)

    @classmethod
    def stack(cls, skeletons: list[HandSkeleton]) -> HandSkeleton:
        """One skeleton per batch element (B = len(skeletons)); side is "mixed" if they differ."""
        sides = {sk.side for sk in skeletons}
        return cls(sides.pop() if len(sides) == 1 else "mixed",
                   *(torch.stack([getattr(sk, f) for sk in skeletons])
                     for f in ("offsets", "tip_offsets", "axes", "lower", "upper",
                               "prior_sigma")))

    @classmethod
    def _from_shaped(cls, side: str, shaped: ShapedBody) -> HandSkeleton:
        sl = LEFT_HAND_SLICE if side == "left" else RIGHT_HAND_SLICE
        joints = shaped.joints_zero.double()  # (51, 3)
        verts = shaped.verts_zero.double()
        offsets = shaped.t_parent_joint.double()[sl]  # (15, 3)
        hand = joints[sl]
        owner = shaped.model.weights.argmax(dim=1)  # (V,) dominant joint, 52-indexing
        tips = []
        for j in TIP_JOINTS:
            bone = offsets[j] / offsets[j].norm()
            vid = torch.nonzero(owner == sl.start + j + 1).reshape(-1)
            if len(vid) == 0:
                raise ValueError(f"no mesh vertices skinned to hand joint {j} of the {side} hand")
            rel = verts[vid] - hand[j]
            tips.append(rel[(rel @ bone).argmax()])  # farthest along the last bone
        tip_offsets = torch.stack(tips)
        # Bone direction of each joint: to its first child, or to its fingertip.
        child = {p: j for j, p in enumerate(HAND_PARENTS) if p >= 0}
        tip_of = dict(zip(TIP_JOINTS, range(5)))
        palm = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)  # rest: palms down
        axes = []
        for j in range(15):
            d = offsets[child[j]] if j in child else tip_offsets[tip_of[j]]
            d = d / d.norm()
            n = palm - (palm @ d) * d
            n = n / n.norm()
            axes.append(torch.stack((torch.linalg.cross(d, n, dim=-1), n, d), dim=-1))
        lower, upper, sigma = _limits()
        return cls(side, offsets, tip_offsets, torch.stack(axes), lower, upper, sigma)

    def keypoints(self, T_camera_wrist: Tensor, quats: Tensor) -> Tensor:
        """Run forward kinematics to the 21 MANO-order keypoints, (..., 21, 3).

        T_camera_wrist (..., 7) wxyz_xyz; quats (..., 15, 4) local hand joint rotations.
        """
        R_w = quat_to_matrix(T_camera_wrist[..., :4])
        R_local = quat_to_matrix(quats)
        return _fk(R_w, T_camera_wrist[..., 4:], R_local, self.offsets.to(R_w),
                   self.tip_offsets.to(R_w))

    def to_anatomical(self, omega: Tensor) -> Tensor:
        """Express local axis-angle (..., 15, 3) as (flexion, abduction, twist) components."""
        return (self.axes.to(omega) * omega[..., None]).sum(-2)

    def from_anatomical(self, comps: Tensor) -> Tensor:
        """(flexion, abduction, twist) (..., 15, 3) to local axis-angle vectors."""
        return (self.axes.to(comps) * comps[..., None, :]).sum(-1)


def _fk_frames(R_w: Tensor, t_w: Tensor, R_local: Tensor, offsets: Tensor, tips: Tensor,
               ) -> tuple[Tensor, Tensor]:
    """Keypoints (..., 21, 3) and the hand joints' camera rotations (..., 15, 3, 3).

    From the wrist R (..., 3, 3), t (..., 3) and the local rotations (..., 15, 3, 3).
    """
    # The five fingers are chains of three joints (_FINGER_CHAINS): one batched step per
    # depth, not one per joint (op count, not flops, is what costs here).
    batch = R_w.shape[:-2]
    R_p = R_w[..., None, :, :].expand(batch + (5, 3, 3))
    t_p = t_w[..., None, :].expand(batch + (5, 3))
    pos: list[Tensor] = []
    rot: list[Tensor] = []
    for level in _FINGER_CHAINS.T:  # (5,) joints of one depth, finger order
        t_p = t_p + (R_p @ offsets[..., level, :, None])[..., 0]
        R_p = R_p @ R_local[..., level, :, :]
        pos.append(t_p)
        rot.append(R_p)
    tip = pos[-1] + (rot[-1] @ tips[..., _TIP_OF_FINGER, :, None])[..., 0]  # (..., 5, 3)
    pos_j = torch.stack(pos, dim=-3).flatten(-3, -2)[..., _JOINT_SLOT, :]
    rot_j = torch.stack(rot, dim=-4).flatten(-4, -3)[..., _JOINT_SLOT, :, :]
    return (torch.cat((t_w[..., None, :], pos_j, tip[..., _FINGER_OF_TIP, :]), dim=-2), rot_j)


def _finger_chains() -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The hand as five 3-joint chains, for FK by depth.

    Returns chains (5, 3) of hand joints (root first); each joint's slot d·5 + f among the
    depth-major stacked levels; the TIP_JOINTS entry of each finger; the finger of each tip.
    """
    roots = [j for j, p in enumerate(HAND_PARENTS) if p < 0]
    chains = []
    for r in roots:
        chain = [r]
        while len(chain) < 3:
            chain.append(HAND_PARENTS.index(chain[-1]))
        chains.append(chain)
    C = torch.tensor(chains)
    slot = torch.empty(15, dtype=torch.long)
    for f, chain in enumerate(chains):
        for d, j in enumerate(chain):
            slot[j] = d * 5 + f
    tip_of_finger = torch.tensor([TIP_JOINTS.index(ch[-1]) for ch in chains])
    finger_of_tip = torch.tensor([[ch[-1] for ch in chains].index(j) for j in TIP_JOINTS])
    return C, slot, tip_of_finger, finger_of_tip


_FINGER_CHAINS, _JOINT_SLOT, _TIP_OF_FINGER, _FINGER_OF_TIP = _finger_chains()


def _fk(R_w: Tensor, t_w: Tensor, R_local: Tensor, offsets: Tensor, tips: Tensor) -> Tensor:
    """Keypoints (..., 21, 3) from wrist R (..., 3, 3), t (..., 3), local R (..., 15, 3, 3)."""
    return _fk_frames(R_w, t_w, R_local, offsets, tips)[0]


def _moved_by() -> Tensor:
    """(15, 21) float: 1 where hand joint j's rotation moves keypoint k (its subtree and tip)."""
    below = [{j} for j in range(15)]
    for j in reversed(range(15)):
        if HAND_PARENTS[j] >= 0:
            below[HAND_PARENTS[j]] |= below[j]
    D = torch.zeros(15, NUM_KEYPOINTS, dtype=torch.float64)
    for j in range(15):
        for i in below[j] - {j}:
            D[j, i + 1] = 1.0
        for t, i in enumerate(TIP_JOINTS):
            if i in below[j]:
                D[j, 16 + t] = 1.0
    return D


_MOVED_BY = _moved_by()


def kabsch(src: Tensor, dst: Tensor, weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """R (..., 3, 3), t (..., 3) minimizing Σ w‖R·src + t − dst‖² for points (..., N, 3)."""
    w = torch.ones(src.shape[:-1], dtype=src.dtype) if weights is None else weights
    w = (w / w.sum(-1, keepdim=True).clamp_min(1e-12))[..., None]
    mu_s, mu_d = (w * src).sum(-2), (w * dst).sum(-2)
    H = torch.einsum("...ni,...nj->...ij", w * (src - mu_s[..., None, :]),
                     dst - mu_d[..., None, :])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack((torch.ones_like(d), torch.ones_like(d), d), dim=-1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    return R, mu_d - torch.einsum("...ij,...j->...i", R, mu_s)


@dataclass(frozen=True)
class FitConfig:
    """Residual scales (σ) and solver settings; defaults suit MediaPipe on the 450-px pinhole."""

    sigma_rel_m: float = 0.005
    sigma_abs_m: float = 0.03
    sigma_px: float = 3.0
    focal_px: float = RECTIFIED_FOCAL
    sigma_limit_rad: float = 0.03
    prior_scale: float = 1.0
    iterations_3d: int = 15
    iterations: int = 15
    #: Rescale the detected 3-D keypoints about the camera centre so that their bone lengths
    #: sum to the model hand's (projections unchanged). A detector's metric hand has its own
    #: size (MediaPipe's: 0.87–1.02× the body model's on the sample frames, varying per
    #: frame), and monocular depth scales with it; the body's hand is what the guidance uses.
    match_model_scale: bool = True
    lambda_init: float = 1e-2
    tolerance: float = 1e-8
    use_2d: bool = True


@dataclass(frozen=True)
class HandFit:
    """Fitted hands, B of them.

    T_camera_wrist (B, 7) wxyz_xyz; hand_quats (B, 15, 4) local
    SMPL-H hand joint rotations; keypoints (B, 21, 3) of the fitted model (MANO order);
    rms_3d_m (B,) centroid-relative 3-D keypoint error (against the rescaled keypoints);
    reproj_px (B,) mean 2-D error (NaN without 2-D input); cost (B,); iterations: LM
    iterations run over both stages; scale (B,): the factor applied to the keypoints (1 when
    `match_model_scale` is off).
    """

    T_camera_wrist: Tensor
    hand_quats: Tensor
    keypoints: Tensor
    rms_3d_m: Tensor
    reproj_px: Tensor
    cost: Tensor
    iterations: int
    scale: Tensor


def _bone_length_sum(keypoints: Tensor) -> Tensor:
    """Σ of the 20 MANO bone lengths (...,) of keypoints (..., 21, 3): articulation-invariant."""
    parent, child = zip(*MANO_BONES)
    return (keypoints[..., list(child), :] - keypoints[..., list(parent), :]).norm(dim=-1).sum(-1)


class HandFitter:
    """Batched LM fit of one side's hand skeleton; reusable across frames."""

    def __init__(self, skeleton: HandSkeleton, config: FitConfig | None = None) -> None:
        self.skeleton = skeleton
        self.config = config or FitConfig()

    def _residual(self, x: Tensor, R0: Tensor, kp3: Tensor, kp2: Tensor, w: Tensor,
                  has2d: Tensor) -> Tensor:
        """Residuals (B, M) for B hands; x (B, 51) = [δ wrist, t, 15 × ω local]."""
        c, s = self.config, self.skeleton
        R_w = R0 @ so3_matrix_exp(x[:, :3])
        omega = x[:, 6:].reshape(-1, 15, 3)
        pred = _fk(R_w, x[:, 3:6], so3_matrix_exp(omega), s.offsets, s.tip_offsets)
        wn = (w / w.sum(-1, keepdim=True).clamp_min(1e-9))[..., None]
        cen_p = (wn * pred).sum(1, keepdim=True)
        cen_o = (wn * kp3).sum(1, keepdim=True)
        sw = w.sqrt()[..., None]
        r_rel = sw * ((pred - cen_p) - (kp3 - cen_o)) / c.sigma_rel_m
        r_abs = sw * (pred - kp3) / c.sigma_abs_m
        z = pred[..., 2:3].clamp_min(1e-3)
        r_2d = has2d * sw * (pred[..., :2] / z - kp2) * (c.focal_px / c.sigma_px)
        comps = s.to_anatomical(omega)
        r_lim = torch.cat((torch.relu(comps - s.upper), torch.relu(s.lower - comps)),
                          dim=1) / c.sigma_limit_rad
        r_prior = c.prior_scale * comps / s.prior_sigma
        B = x.shape[0]
        return torch.cat([r.reshape(B, -1) for r in (r_rel, r_abs, r_2d, r_lim, r_prior)], dim=1)

    def _jacobian(self, x: Tensor, R0: Tensor, kp3: Tensor, kp2: Tensor, w: Tensor,
                  has2d: Tensor) -> Tensor:
        """Analytic Jacobian (B, M, 51) of `_residual`, in its row order.

        A rotation variable φ (the wrist's δ, a joint's ω) enters as exp(φ), so a change dφ
        turns the joint's frame G by the camera-frame axis G·Jr(φ)·dφ about the joint; every
        keypoint k below it moves by −[p_k − p_joint]×·G·Jr(φ)·dφ. The translation moves all.
        """
        c, s = self.config, self.skeleton
        B = x.shape[0]
        R_w = R0 @ so3_matrix_exp(x[:, :3])
        omega = x[:, 6:].reshape(B, 15, 3)
        pred, G = _fk_frames(R_w, x[:, 3:6], so3_matrix_exp(omega), s.offsets, s.tip_offsets)
        eye = torch.eye(3, dtype=x.dtype)
        d_wrist = -skew(pred - x[:, None, 3:6]) @ (R_w @ so3_jr(x[:, :3]))[:, None]
        pivots = pred[:, 1:16]  # joint j sits at keypoint j + 1
        d_joint = -skew(pred[:, None] - pivots[:, :, None]) @ (G @ so3_jr(omega))[:, :, None]
        d_joint = d_joint * _MOVED_BY[None, :, :, None, None]  # (B, 15, 21, 3, 3)
        JP = torch.cat((d_wrist, eye.expand(B, NUM_KEYPOINTS, 3, 3),
                        d_joint.permute(0, 2, 3, 1, 4).reshape(B, NUM_KEYPOINTS, 3, 45)),
                       dim=-1)  # (B, 21, 3, 51)
        wn = (w / w.sum(-1, keepdim=True).clamp_min(1e-9))[..., None, None]
        sw = w.sqrt()[..., None, None]
        J_rel = sw * (JP - (wn * JP).sum(1, keepdim=True)) / c.sigma_rel_m
        J_abs = sw * JP / c.sigma_abs_m
        z_raw = pred[..., 2:3]
        z = z_raw.clamp_min(1e-3)
        dz = JP[..., 2:3, :] * (z_raw >= 1e-3)[..., None]
        J_2d = (has2d[..., None] * sw * (c.focal_px / c.sigma_px)
                * (JP[..., :2, :] - (pred[..., :2] / z)[..., None] * dz) / z[..., None])
        comps = s.to_anatomical(omega)
        A_T = s.axes.transpose(-1, -2).to(x)  # d comps_j / d ω_j (15, 3, 3)
        above = (comps > s.upper).to(x)[..., None] * A_T
        below = -(s.lower > comps).to(x)[..., None] * A_T
        prior = c.prior_scale * A_T / s.prior_sigma[..., None]

        def joint_rows(blocks: Tensor) -> Tensor:
            """(B, 15, 3, 3) per-joint blocks → rows (B, 45, 51) on the ω columns."""
            out = x.new_zeros(B, 15, 3, 15, 3)
            out.diagonal(dim1=1, dim2=3).copy_(blocks.permute(0, 2, 3, 1))
            return torch.cat((x.new_zeros(B, 45, 6), out.reshape(B, 45, 45)), dim=-1)

        return torch.cat((J_rel.reshape(B, -1, 51), J_abs.reshape(B, -1, 51),
                          J_2d.reshape(B, -1, 51),
                          joint_rows(above / c.sigma_limit_rad),
                          joint_rows(below / c.sigma_limit_rad),
                          joint_rows(prior.expand(B, 15, 3, 3))), dim=1)

    def fit(self, keypoints_3d: Tensor, keypoints_2d: Tensor | None = None,
            weights: Tensor | None = None, init_quats: Tensor | None = None) -> HandFit:
        """Fit B hands.

        keypoints_3d (B, 21, 3) camera metres (MANO order); keypoints_2d (B, 21, 2)
        normalized image coordinates (x/z, y/z) or None (then 3-D only); weights (B, 21) per
        keypoint (None = 1); init_quats (B, 15, 4) a starting pose (None = rest).
        """
        c = self.config
        kp3 = torch.as_tensor(keypoints_3d, dtype=torch.float64)
        if kp3.ndim != 3 or kp3.shape[1:] != (NUM_KEYPOINTS, 3):
            raise ValueError(f"keypoints_3d must be (B, 21, 3), got {tuple(kp3.shape)}")
        B = kp3.shape[0]
        w = (torch.ones(B, NUM_KEYPOINTS, dtype=torch.float64) if weights is None
             else torch.as_tensor(weights, dtype=torch.float64))
        use2d = c.use_2d and keypoints_2d is not None
        kp2 = (torch.as_tensor(keypoints_2d, dtype=torch.float64) if use2d
               else torch.zeros(B, NUM_KEYPOINTS, 2, dtype=torch.float64))
        has2d = torch.full((B, 1, 1), 1.0 if use2d else 0.0, dtype=torch.float64)
        s = self.skeleton
        # Wrist pose from the palm points (they depend on the wrist pose only).
        eye = torch.eye(3, dtype=torch.float64)
        rest = _fk(eye.expand(B, 3, 3), torch.zeros(B, 3, dtype=torch.float64),
                   eye.expand(B, 15, 3, 3), s.offsets, s.tip_offsets)  # (B, 21, 3)
        scale = torch.ones(B, dtype=torch.float64)
        if c.match_model_scale:
            scale = _bone_length_sum(rest) / _bone_length_sum(kp3).clamp_min(1e-6)
            scale = scale.clamp(0.5, 2.0)
            kp3 = kp3 * scale[:, None, None]
        palm = list(PALM_KEYPOINTS)
        R0, t0 = kabsch(rest[:, palm], kp3[:, palm], w[:, palm])
        x = torch.zeros(B, 51, dtype=torch.float64)
        x[:, 3:6] = t0
        if init_quats is not None:
            x[:, 6:] = so3_log(torch.as_tensor(init_quats, dtype=torch.float64)).reshape(B, 45)

        # Stage 1 in 3-D only (well conditioned), then with the 2-D term: starting the 2-D
        # fit from the rest pose can lock fingers into a flipped local minimum.
        x, it = self._solve(x, (R0, kp3, kp2, w, torch.zeros_like(has2d)), c.iterations_3d)
        if use2d:
            x, it2 = self._solve(x, (R0, kp3, kp2, w, has2d), c.iterations)
            it += it2
        cost = (self._residual(x, R0, kp3, kp2, w, has2d) ** 2).sum(-1)
        R_w = R0 @ so3_matrix_exp(x[:, :3])
        omega = x[:, 6:].reshape(B, 15, 3)
        quats = so3_exp(omega)
        T = torch.cat((matrix_to_quat(R_w), x[:, 3:6]), dim=-1)
        pred = _fk(R_w, x[:, 3:6], so3_matrix_exp(omega), s.offsets, s.tip_offsets)
        wsum = w.sum(-1, keepdim=True).clamp_min(1e-9)
        dp = ((pred - (w[..., None] * pred).sum(1, keepdim=True) / wsum[..., None])
              - (kp3 - (w[..., None] * kp3).sum(1, keepdim=True) / wsum[..., None]))
        rms = ((w * (dp * dp).sum(-1)).sum(-1) / wsum[:, 0]).sqrt()
        if use2d:
            e2 = (pred[..., :2] / pred[..., 2:3].clamp_min(1e-3) - kp2).norm(dim=-1)
            reproj = c.focal_px * (w * e2).sum(-1) / wsum[:, 0]
        else:
            reproj = torch.full((B,), float("nan"), dtype=torch.float64)
        return HandFit(T, quats, pred, rms, reproj, cost, it, scale)

    def _solve(self, x: Tensor, args: tuple[Tensor, ...], iterations: int) -> tuple[Tensor, int]:
        """Levenberg–Marquardt (Marquardt diagonal scaling) per hand; returns (x, iterations)."""
        c = self.config
        B = x.shape[0]
        r = self._residual(x, *args)
        cost = (r * r).sum(-1)
        lam = torch.full((B,), c.lambda_init, dtype=torch.float64)
        eye = torch.eye(x.shape[1], dtype=torch.float64)
        it = 0
        for it in range(1, iterations + 1):
            J = self._jacobian(x, *args)  # (B, M, 51)
            JtJ = J.transpose(1, 2) @ J
            g = (J.transpose(1, 2) @ r[..., None])[..., 0]
            diag = torch.diagonal(JtJ, dim1=1, dim2=2).clamp_min(1e-9)
            A = JtJ + lam[:, None, None] * (torch.diag_embed(diag) + 1e-6 * eye)
            x_new = x - torch.linalg.solve(A, g[..., None])[..., 0]
            r_new = self._residual(x_new, *args)
            cost_new = (r_new * r_new).sum(-1)
            better = cost_new < cost
            rel = (cost - cost_new) / cost.clamp_min(1e-12)
            x = torch.where(better[:, None], x_new, x)
            r = torch.where(better[:, None], r_new, r)
            cost = torch.where(better, cost_new, cost)
            lam = torch.where(better, (lam / 3.0).clamp_min(1e-7), (lam * 4.0).clamp_max(1e7))
            if bool(((better & (rel < c.tolerance)) | (~better & (lam >= 1e7))).all()):
                break
        return x, it
