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
Retarget a BVH skeleton (any rig described by a rig map, `motion.rig`) onto the body model.

Method (rest-pose alignment, then per-frame rotation transfer):

1. Source world joint rotations/positions by FK, in a Y-up source frame (metres).
2. A source "T-pose" rest orientation per source joint, `R_rest[j]`, expressed in SMPL's
   rest frame (+Y up, +Z forward, +X left). The Bandai rig's zero-rotation pose is not a
   T-pose (every bone lies along its parent's local X), so the rest pose is derived from the
   motion: per frame, the body is turned to face +Z, each bone is swung onto the body
   model's rest direction for that bone, and the resulting frame is snapped to the nearest
   axis-aligned frame; a vote over frames picks that frame `P[j]` (rigs of this kind have
   axis-aligned joint frames in their bind pose), or the rig map fixes it. Rigs whose
   zero-rotation pose is a rest pose (CMU, Mixamo, exports of the body model) take `P[j]` from
   that pose, turned to face +Z. Then `R_rest[j] = swing(P[j] v_j -> d_j) P[j]`, with v_j the
   source bone (local) and d_j the target's rest bone direction, so that source and target
   bones coincide exactly in the rest pose, while the twist about each bone comes from the
   rig's own axes.
3. Per frame, target joint world rotation = `R_src[j](t) R_rest[j]^T` (the source's rotation
   away from its rest pose, applied to the target's identity rest frame). Consequently every
   mapped target bone points exactly along its source bone, and twist follows the source.
   An unmapped spine joint or neck takes the geodesic interpolation of its mapped neighbours
   along the spine (Bandai: spine2 halfway between Spine and Chest); any other unmapped body
   joint follows its parent. Hands get a fixed relaxed pose.
4. Root: pelvis orientation from Hips; pelvis position placed so that the target's hip-joint
   midpoint lands on the source's (legs start where the source legs start).
5. Y-up -> Z-up (rotation about +X by 90 degrees) for the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass
import itertools

import numpy as np

from egoallo_ros.geometry.numpy_se3 import rot_y, slerp_matrix, so3_matrix_exp, swing
from egoallo_ros.motion.bvh import BvhClip, Y_UP_TO_Z_UP
from egoallo_ros.motion.skeleton import forward_kinematics, SMPLH_PARENTS, TargetSkeleton


@dataclass(frozen=True)
class SourceRig:
    """How a source skeleton maps onto the body model (names of source joints)."""

    #: target joint (52-index) -> source joint whose orientation drives it
    orient: dict[int, str]
    #: source joint -> (source child joint(s) defining its bone, target (from, to) joints).
    #: A bone "a-b" in the source is the vector from joint `a`'s point to `b`'s; a source
    #: joint whose bone is given as two source joints (u, w) uses w - u (e.g. the hip line).
    bones: dict[str, tuple[tuple[str, str], tuple[int, int]]]
    #: leaf source joints (no bone) -> the source joint whose rest swing they inherit (the
    #: bone they continue: hand, toes), or None to keep the axis-aligned frame as is (head:
    #: its frame must stay level, whichever way the target's neck bone leans)
    leaves: dict[str, str | None]
    #: (target joint, source joint) pairs at the same anatomical place, for the error metric
    points: tuple[tuple[int, str], ...]
    hip_l: str
    hip_r: str
    spine_pair: tuple[int, int, int]  # target (spine1, spine2, spine3)
    #: source joint -> its axis-aligned rest frame P as "where local X, Y, Z point" in SMPL's
    #: frame, e.g. "+Y-X+Z"; None: vote per clip (see `calibrate_rest_axes`)
    rest_axes: dict[str, str] | None = None
    #: source foot bone -> its pitch below horizontal (degrees) when the foot stands flat; the
    #: foot is aligned flat-to-flat instead of bone-to-bone (joint placements differ: the
    #: Bandai toe joint sits much lower relative to the ankle than the body model's)
    flat_pitch: dict[str, float] | None = None
    name: str = "custom"
    scale: float = 0.01  # file units -> metres
    up: str = "y"  # the file's up axis
    #: where the rest frames of joints without a `rest_axes` entry come from: "zero" (the
    #: file's zero-rotation pose) or "vote" (see `Retargeter.axis_votes`)
    rest_pose: str = "zero"
    fit: str = "limbs"  # β fit: "limbs" (long limb bones) or "all" (every mapped bone)


def axes_to_matrix(spec: str) -> np.ndarray:
    """Parse "+Y-X+Z" (where local X, Y, Z point) into a rotation matrix (3, 3)."""
    if len(spec) != 6:
        raise ValueError(f"bad axes spec {spec!r}")
    M = np.zeros((3, 3))
    for c in range(3):
        sign, axis = spec[2 * c], spec[2 * c + 1].upper()
        M["XYZ".index(axis), c] = 1.0 if sign == "+" else -1.0
    if abs(np.linalg.det(M) - 1.0) > 1e-9:
        raise ValueError(f"axes spec {spec!r} is not a proper rotation")
    return M


def matrix_to_axes(M: np.ndarray) -> str:
    """Inverse of `axes_to_matrix` for a signed permutation matrix (3, 3)."""
    out = ""
    for c in range(3):
        r = int(np.argmax(np.abs(M[:, c])))
        out += ("+" if M[r, c] > 0 else "-") + "XYZ"[r]
    return out


#: The spine from pelvis to head (52-index): unmapped joints on it are interpolated.
_SPINE = (0, 3, 6, 9, 12, 15)

_PERMS = np.array([
    m for m in (
        np.eye(3)[list(p)].T * np.array(s)
        for p in itertools.permutations(range(3))
        for s in itertools.product((1.0, -1.0), repeat=3))
    if np.linalg.det(m) > 0])  # (24, 3, 3) proper signed permutations


@dataclass
class Retargeted:
    """One clip on the body model, Z-up world, metres, at the source frame rate."""

    R_world_root: np.ndarray  # (T, 3, 3) pelvis joint frame
    p_world_root: np.ndarray  # (T, 3)
    local_rots: np.ndarray  # (T, 51, 3, 3): 21 body then 15 left, 15 right hand joints
    fps: float
    source_joints: np.ndarray  # (T, J_src, 3) source joint positions, Z-up metres
    rest_axes: np.ndarray  # (J_src, 3, 3) the voted axis-aligned rest frames P
    vote_agreement: float  # worst per-joint fraction of frames agreeing with the vote


def relaxed_hand_rots() -> np.ndarray:
    """
    A neutral, slightly curled hand (30, 3, 3): 15 left then 15 right local rotations.

    In SMPL's rest frame the left fingers point +X with the palm down (-Y); curling toward
    the palm is a rotation about +Z by a negative angle. The right hand is its mirror image
    (axis-angle (x, y, z) -> (x, -y, -z)), so the same curl holds on both sides.
    """
    curl = {"index": (0.25, 0.30, 0.20), "middle": (0.30, 0.35, 0.20),
            "pinky": (0.40, 0.40, 0.25), "ring": (0.35, 0.40, 0.25),
            "thumb": (0.10, 0.15, 0.15)}
    left = []
    for finger in ("index", "middle", "pinky", "ring", "thumb"):
        for a in curl[finger]:
            left.append([0.0, 0.0, -a] if finger != "thumb" else [0.0, -a, -0.5 * a])
    left_aa = np.array(left)
    right_aa = left_aa * np.array([1.0, -1.0, -1.0])
    return so3_matrix_exp(np.concatenate([left_aa, right_aa]))


class Retargeter:
    """Retargets clips of one source rig onto one shaped target skeleton."""

    def __init__(self, target: TargetSkeleton, rig: SourceRig) -> None:
        """The rig's `scale` converts file units to metres; `up` is its up axis ('y' or 'z')."""
        self.target = target
        self.rig = rig
        self.scale = rig.scale
        self.up = rig.up.lower()
        J = target.joints_rest
        self._d = {name: _unit(J[tb] - J[ta]) for name, (_, (ta, tb)) in rig.bones.items()}
        for name, pitch in (rig.flat_pitch or {}).items():
            # Flat source foot -> flat (rest) target foot: keep the target bone's heading
            # (toe-out), take the source's pitch.
            h = self._d[name] * np.array([1.0, 0.0, 1.0])
            a = np.radians(pitch)
            self._d[name] = np.cos(a) * _unit(h) - np.sin(a) * np.array([0.0, 1.0, 0.0])
        self._hip_mid = 0.5 * (J[1] + J[2])  # relative to the pelvis, rest frame

    # -- source side -------------------------------------------------------------------------
    def source_world(self, clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
        """Source world rotations (T, J, 3, 3) and positions (T, J, 3), Y-up, metres."""
        R, p = clip.world(self.scale, self.up)  # Z-up
        C_T = Y_UP_TO_Z_UP.T
        return np.einsum("ab,tjbc->tjac", C_T, R), np.einsum("ab,tjb->tja", C_T, p)

    def _bone_local(self, clip: BvhClip) -> dict[str, np.ndarray]:
        """Each source bone as a vector in its joint's local frame (from median local offsets)."""
        sk = clip.skeleton
        _, trans = clip.local_transforms()
        off = np.median(trans, axis=0)  # (J, 3); position channels override OFFSET
        out = {}
        for name, ((a, b), _) in self.rig.bones.items():
            j = sk.index(name)
            ia, ib = sk.index(a), sk.index(b)
            # Express point b (and a) relative to joint j, in j's frame.
            out[name] = _unit(_point_in_frame(sk.parents, off, j, ib)
                              - _point_in_frame(sk.parents, off, j, ia))
        return out

    def axis_votes(self, clip: BvhClip, R: np.ndarray, p: np.ndarray,
                   stride: int = 3) -> dict[str, np.ndarray]:
        """Per source joint, votes (24,) over the axis-aligned frames (see module doc)."""
        sk = clip.skeleton
        v = self._bone_local(clip)
        Rs, ps = R[::stride], p[::stride]
        left = ps[:, sk.index(self.rig.hip_l)] - ps[:, sk.index(self.rig.hip_r)]
        fwd = np.cross(left, np.array([0.0, 1.0, 0.0]))
        yaw = np.arctan2(fwd[:, 0], fwd[:, 2])
        Rn = np.einsum("tab,tjbc->tjac", rot_y(-yaw), Rs)  # body faces +Z
        swings: dict[str, np.ndarray] = {}
        out = {}
        for name in list(self.rig.bones) + list(self.rig.leaves):
            j = sk.index(name)
            parent = self.rig.leaves.get(name)
            if name in self.rig.bones:
                S = swing(np.einsum("tab,b->ta", Rn[:, j], v[name]), self._d[name])
                swings[name] = S
            elif parent is None:
                S = np.eye(3)
            else:
                S = swings[parent]
            score = np.einsum("kab,tab->tk", _PERMS, S @ Rn[:, j])
            out[name] = np.bincount(score.argmax(axis=1), minlength=len(_PERMS))
        return out

    def rest_frames(self, clip: BvhClip, R: np.ndarray,
                    p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """
        Source rest orientations R_rest (J, 3, 3), axis frames P (J, 3, 3), agreement.

        P comes from the rig's fixed table for the joints it lists, else from the file's zero
        pose (`rest_pose: zero`) or this clip's vote. Agreement: the worst per-joint fraction
        of this clip's frames that vote for P (1.0 when nothing was voted).
        """
        sk = clip.skeleton
        v = self._bone_local(clip)
        table = self.rig.rest_axes or {}
        order = list(self.rig.bones) + list(self.rig.leaves)
        voting = self.rig.rest_pose == "vote"
        votes = self.axis_votes(clip, R, p) if voting else {}
        zero = None if voting or all(n in table for n in order) else self.zero_pose_frames(clip)
        J = sk.num_joints
        P = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
        R_rest = P.copy()
        agreement = 1.0
        for name in order:
            j = sk.index(name)
            if name in table:
                P[j] = axes_to_matrix(table[name])
            elif zero is not None:
                P[j] = zero[j]
            else:
                P[j] = _PERMS[votes[name].argmax()]
            if voting:
                k = int(np.argmax(np.einsum("kab,ab->k", _PERMS, P[j])))
                agreement = min(agreement, votes[name][k] / votes[name].sum())
        for name in order:
            j = sk.index(name)
            src = name if name in self.rig.bones else self.rig.leaves[name]
            if src is None:
                R_rest[j] = P[j]
                continue
            js = sk.index(src)
            R_rest[j] = swing(P[js] @ v[src], self._d[src]) @ P[j]
        return R_rest, P, float(agreement)

    def zero_pose_frames(self, clip: BvhClip) -> np.ndarray:
        """
        Joint frames (J, 3, 3) of the file's zero-rotation pose, Y-up, turned to face +Z.

        With every rotation channel at zero each joint frame is the file's world frame; the
        hips line of that pose gives the facing direction.
        """
        sk = clip.skeleton
        _, trans = clip.local_transforms()
        off = np.median(trans, axis=0)
        C = Y_UP_TO_Z_UP.T @ (Y_UP_TO_Z_UP if self.up == "y" else np.eye(3))
        il, ir = sk.index(self.rig.hip_l), sk.index(self.rig.hip_r)
        root = int(np.nonzero(sk.parents < 0)[0][0])
        left = C @ (_point_in_frame(sk.parents, off, root, il)
                    - _point_in_frame(sk.parents, off, root, ir))
        fwd = np.cross(left, np.array([0.0, 1.0, 0.0]))
        R0 = rot_y(-np.arctan2(fwd[0], fwd[2])) @ C
        return np.broadcast_to(R0, (sk.num_joints, 3, 3)).copy()

    # -- retarget ----------------------------------------------------------------------------
    def target_world_rots(self, clip: BvhClip, R: np.ndarray, R_rest: np.ndarray) -> np.ndarray:
        """World rotations (T, 22, 3, 3) of the 22 target body joints, Y-up source frame."""
        sk = clip.skeleton
        T = R.shape[0]
        out = np.empty((T, 22, 3, 3))
        for k, name in self.rig.orient.items():
            j = sk.index(name)
            out[:, k] = R[:, j] @ R_rest[j].T
        for k in range(1, 22):
            if k in self.rig.orient:
                continue
            if k in _SPINE:
                i = _SPINE.index(k)
                lo = max(a for a in range(i) if _SPINE[a] in self.rig.orient)
                hi = min(b for b in range(i + 1, len(_SPINE)) if _SPINE[b] in self.rig.orient)
                out[:, k] = slerp_matrix(out[:, _SPINE[lo]], out[:, _SPINE[hi]],
                                         (i - lo) / (hi - lo))
            else:
                out[:, k] = out[:, SMPLH_PARENTS[k]]
        return out

    def retarget(self, clip: BvhClip) -> Retargeted:
        """Retarget a whole clip (vectorized over frames)."""
        R, p = self.source_world(clip)
        R_rest, P, agree = self.rest_frames(clip, R, p)
        Rw = self.target_world_rots(clip, R, R_rest)
        T = R.shape[0]
        local = np.empty((T, 51, 3, 3))
        for j in range(1, 22):
            local[:, j - 1] = np.swapaxes(Rw[:, SMPLH_PARENTS[j]], -1, -2) @ Rw[:, j]
        local[:, 21:] = relaxed_hand_rots()
        sk = clip.skeleton
        hip_mid_src = 0.5 * (p[:, sk.index(self.rig.hip_l)] + p[:, sk.index(self.rig.hip_r)])
        p_root = hip_mid_src - np.einsum("tab,b->ta", Rw[:, 0], self._hip_mid)
        C = Y_UP_TO_Z_UP
        return Retargeted(
            R_world_root=np.einsum("ab,tbc->tac", C, Rw[:, 0]),
            p_world_root=p_root @ C.T,
            local_rots=local,
            fps=clip.fps,
            source_joints=p @ C.T,
            rest_axes=P,
            vote_agreement=agree,
        )

    # -- evaluation --------------------------------------------------------------------------
    def normalized_error(self, clip: BvhClip, ret: Retargeted) -> tuple[float, float]:
        """
        Mean joint distance (m) to the source: (after bone-length normalization, raw).

        Normalization rebuilds the target pose with every target bone scaled to the length
        of its source counterpart (spine segments by the ratio of the hip-to-chest lengths),
        starting at the source hip midpoint, so that only the retargeting (directions and
        the spine distribution) is measured, not the shape fit. Raw: the shaped target's FK.
        """
        sk = clip.skeleton
        src = ret.source_joints  # (T, J, 3) Z-up
        Rw, pw = forward_kinematics(ret.R_world_root, ret.p_world_root, ret.local_rots,
                                    self.target.t_parent_joint)
        J = self.target.joints_rest
        s_of = {t: sk.index(n) for t, n in self.rig.points}
        hip_mid = 0.5 * (src[:, sk.index(self.rig.hip_l)] + src[:, sk.index(self.rig.hip_r)])
        norm = {}
        hw = np.linalg.norm(src[0, s_of[1]] - src[0, s_of[2]]) / np.linalg.norm(J[1] - J[2])
        for h in (1, 2):
            norm[h] = hip_mid + hw * np.einsum("tab,b->ta", Rw[:, 0], J[h] - self._hip_mid)
        s1, s2, s3 = self.rig.spine_pair
        chest = sk.index(self.rig.orient[s3])
        src_len = np.linalg.norm(src[0, chest] - 0.5 * (src[0, s_of[1]] + src[0, s_of[2]]))
        ss = src_len / np.linalg.norm(J[s3] - self._hip_mid)
        x = hip_mid + ss * np.einsum("tab,b->ta", Rw[:, 0], J[s1] - self._hip_mid)
        x = x + ss * np.einsum("tab,b->ta", Rw[:, s1], J[s2] - J[s1])
        norm[s3] = x + ss * np.einsum("tab,b->ta", Rw[:, s2], J[s3] - J[s2])
        for j in range(1, 22):
            par = SMPLH_PARENTS[j]
            if j in norm or j not in s_of or par not in norm or par not in s_of:
                continue
            length = np.linalg.norm(src[0, s_of[j]] - src[0, s_of[par]])
            norm[j] = norm[par] + length * np.einsum(
                "tab,b->ta", Rw[:, par], _unit(J[j] - J[par]))
        keys = [k for k in s_of if k in norm]
        e_norm = np.mean([np.linalg.norm(norm[k] - src[:, s_of[k]], axis=-1) for k in keys])
        e_raw = np.mean([np.linalg.norm(pw[:, k] - src[:, s_of[k]], axis=-1) for k in keys])
        return float(e_norm), float(e_raw)


def calibrate_rest_axes(retargeter: Retargeter, clips: list[BvhClip]) -> dict[str, str]:
    """Pool the axis votes of several clips of one rig: the table for `SourceRig.rest_axes`."""
    total: dict[str, np.ndarray] = {}
    for clip in clips:
        R, p = retargeter.source_world(clip)
        for name, v in retargeter.axis_votes(clip, R, p).items():
            total[name] = total.get(name, 0) + v
    return {name: matrix_to_axes(_PERMS[v.argmax()]) for name, v in total.items()}


def _point_in_frame(parents: np.ndarray, off: np.ndarray, j: int, k: int) -> np.ndarray:
    """Position of joint k in joint j's zero-rotation frame; k must be j or a descendant."""
    chain = []
    while k != j:
        if k < 0:
            raise ValueError("bone endpoint is not a descendant of its joint")
        chain.append(k)
        k = int(parents[k])
    return np.sum([off[c] for c in chain], axis=0) if chain else np.zeros(3)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)
