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
Stateless SMPL-H-layout body model in torch: load, shape, pose, skin, and the CPF.

Three immutable stages, each cheap to batch:

    BodyModel  --with_shape(betas)-->  ShapedBody  --with_pose(T_world_root, quats)-->  PosedBody

The root (pelvis) is not one of the 51 rotated joints: `T_world_root` is the pelvis frame in
the world (rotation = global orientation, translation = pelvis position), and joint j of the 51
is SMPL-H joint j + 1. Rest joint frames are axis-aligned with the template, so a local rotation
of identity everywhere gives the rest pose. Conventions follow `egoallo_ros.geometry`: `wxyz`
quaternions, `wxyz_xyz` 7-vectors, `T_a_b` maps points in frame b into frame a. Leading batch
dimensions broadcast between the shape and the pose (betas (S, 1, 16) with poses (S, T, ...)).
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
from pathlib import Path
import zipfile
import zlib

import numpy as np
import torch
from torch import Tensor

from egoallo_ros.body.joints import HEAD, NUM_BODY_JOINTS, NUM_HAND_JOINTS, NUM_JOINTS
from egoallo_ros.geometry import (
    quat_apply,
    quat_multiply,
    quat_to_matrix,
    se3_compose,
    se3_inverse,
)

#: The open default body model shipped with the package (see assets/BODY_MODEL.md).
DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[1] / "assets" / "body_model.npz"

#: SMPL-H eye vertices (right_a, right_b, left_a, left_b) whose midpoints define the CPF.
SMPLH_CPF_VERTEX_IDS: tuple[int, int, int, int] = (6260, 6262, 2800, 2802)

MAX_BETAS = 16
_NUM_ROT = NUM_JOINTS - 1  # 51 rotated joints


# --------------------------------------------------------------------------------------------
# Loading


def _check_shape(path: Path, key: str, array: np.ndarray, expected: tuple) -> None:
    """Raise if `array` does not match `expected` (None = any size in that axis)."""
    ok = array.ndim == len(expected) and all(
        e is None or e == s for e, s in zip(expected, array.shape)
    )
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(
            f"{path}: key {key!r} has shape {tuple(array.shape)}, expected {want}"
        )


def _as_text(value: np.ndarray) -> str:
    item = np.asarray(value).reshape(-1)[0] if np.asarray(value).size else ""
    return item.decode() if isinstance(item, bytes) else str(item)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Read and validate the SMPL-H npz arrays; all checks name the file and the key."""
    if not path.is_file():
        raise FileNotFoundError(f"body model file not found: {path}")
    try:
        return _check_npz(path)
    except (OSError, EOFError, NotImplementedError, zipfile.BadZipFile, zlib.error) as exc:
        # A damaged zip fails in zipfile, zlib or numpy, with their own types.
        raise ValueError(f"{path}: not a readable npz file ({type(exc).__name__}: "
                         f"{exc})") from None


def _check_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        npz = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise ValueError(f"{path}: not a readable npz file ({exc})") from exc
    with npz:
        required = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "f",
                    "kintree_table")
        missing = [k for k in required if k not in npz.files]
        if missing:
            raise ValueError(f'{path}: missing key(s) {", ".join(map(repr, missing))}')
        for key, want in (("bs_style", "lbs"), ("bs_type", "lrotmin")):
            if key in npz.files and _as_text(npz[key]) != want:
                raise ValueError(
                    f"{path}: key {key!r} is {_as_text(npz[key])!r}, expected {want!r}"
                )
        try:
            arrays = {k: npz[k] for k in required}
            if "cpf_vertex_ids" in npz.files:
                arrays["cpf_vertex_ids"] = npz["cpf_vertex_ids"]
        except ValueError as exc:  # object arrays need pickle, which is refused
            raise ValueError(f"{path}: unreadable array ({exc})") from exc

    _check_shape(path, "v_template", arrays["v_template"], (None, 3))
    num_verts: int = arrays["v_template"].shape[0]
    _check_shape(path, "shapedirs", arrays["shapedirs"], (num_verts, 3, None))
    _check_shape(path, "posedirs", arrays["posedirs"], (num_verts, 3, _NUM_ROT * 9))
    _check_shape(path, "J_regressor", arrays["J_regressor"], (NUM_JOINTS, num_verts))
    _check_shape(path, "weights", arrays["weights"], (num_verts, NUM_JOINTS))
    _check_shape(path, "f", arrays["f"], (None, 3))
    _check_shape(path, "kintree_table", arrays["kintree_table"], (2, NUM_JOINTS))
    if arrays["shapedirs"].shape[-1] < 1:
        raise ValueError(f"{path}: key 'shapedirs' has no shape directions")
    faces = arrays["f"].astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= num_verts):
        raise ValueError(f"{path}: key 'f' indexes vertices outside 0..{num_verts - 1}")
    if "cpf_vertex_ids" in arrays:
        _check_shape(path, "cpf_vertex_ids", arrays["cpf_vertex_ids"], (4,))
    return arrays


def _parents_from_kintree(path: Path, kintree: np.ndarray) -> tuple[int, ...]:
    """
    Parents of joints 1..51 in the 51-joint indexing (-1 = root).

    Row 0 holds each joint's parent; the root's entry is the uint32 sentinel 2**32 - 1 (or -1),
    which the int32 cast turns into -1 and which is dropped anyway.
    """
    parents_52 = kintree[0].astype(np.int64).astype(np.int32).astype(np.int64)
    parents = tuple(int(p) - 1 for p in parents_52[1:])
    for j, p in enumerate(parents):
        if not -1 <= p < j:  # parents must precede children for one-pass FK
            raise ValueError(
                f"{path}: key 'kintree_table' gives joint {j + 1} the parent {p + 1}, "
                "expected a joint with a smaller index"
            )
    return parents


# --------------------------------------------------------------------------------------------
# The three stages


@dataclass(frozen=True)
class BodyModel:
    """
    Shape-independent SMPL-H arrays (float32 unless noted).

    v_template (V, 3); shapedirs (V, 3, B<=16); posedirs (V, 3, 459); J_regressor (52, V);
    weights (V, 52); faces (F, 3) int64; parent_indices: 51 parents of joints 1..51 in the
    51-joint indexing (-1 = pelvis); cpf_vertex_ids (right_a, right_b, left_a, left_b).
    """

    v_template: Tensor
    shapedirs: Tensor
    posedirs: Tensor
    J_regressor: Tensor
    weights: Tensor
    faces: Tensor
    parent_indices: tuple[int, ...]
    cpf_vertex_ids: tuple[int, int, int, int] = SMPLH_CPF_VERTEX_IDS

    @classmethod
    def load(cls, path: str | Path | None = None,
             device: torch.device | str | None = None) -> BodyModel:
        """
        Load an SMPL-H-layout npz (None = the shipped open model).

        Raises ValueError naming the file and the key for a missing, mis-shaped or
        unsupported entry, FileNotFoundError if there is no file.
        """
        path = DEFAULT_MODEL_PATH if path is None else Path(path)
        arrays = _read_npz(path)
        parents = _parents_from_kintree(path, arrays["kintree_table"])
        num_verts = arrays["v_template"].shape[0]
        ids = arrays.get("cpf_vertex_ids", np.array(SMPLH_CPF_VERTEX_IDS))  # (4,): _check_npz
        cpf_ids = (int(ids[0]), int(ids[1]), int(ids[2]), int(ids[3]))
        if not all(0 <= i < num_verts for i in cpf_ids):
            raise ValueError(
                f"{path}: CPF vertex ids {cpf_ids} are outside 0..{num_verts - 1}; "
                "store valid ones under the key 'cpf_vertex_ids'"
            )

        def f32(key: str) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(arrays[key], np.float32)).to(device)

        return cls(
            v_template=f32("v_template"),
            shapedirs=f32("shapedirs")[..., :MAX_BETAS].contiguous(),
            posedirs=f32("posedirs"),
            J_regressor=f32("J_regressor"),
            weights=f32("weights"),
            faces=torch.from_numpy(arrays["f"].astype(np.int32).astype(np.int64)).to(device),
            parent_indices=parents,
            cpf_vertex_ids=cpf_ids,
        )

    @property
    def num_betas(self) -> int:
        """Number of shape directions (at most 16)."""
        return self.shapedirs.shape[-1]

    @property
    def num_verts(self) -> int:
        """Number of mesh vertices V."""
        return self.v_template.shape[0]

    def with_shape(self, betas: Tensor) -> ShapedBody:
        """Shape the rest mesh: betas (..., n<=num_betas) -> ShapedBody (zero-padded to 16)."""
        n = betas.shape[-1]
        if n > self.num_betas:
            raise ValueError(f"got {n} betas, the model has {self.num_betas} shape directions")
        betas = betas.to(self.v_template)
        verts = self.v_template + torch.einsum("vcb,...b->...vc", self.shapedirs[..., :n], betas)
        joints = torch.einsum("jv,...vc->...jc", self.J_regressor, verts)  # (..., 52, 3)
        root = joints[..., 0, :]
        joints_zero = joints[..., 1:, :] - root[..., None, :]
        parents = torch.tensor(self.parent_indices, device=joints.device)
        # Parent positions relative to the pelvis; the pelvis itself sits at the origin.
        parent_pos = torch.where(
            (parents >= 0)[:, None], joints_zero[..., parents.clamp_min(0), :], 0.0
        )
        padded = torch.nn.functional.pad(betas, (0, MAX_BETAS - n))
        return ShapedBody(
            model=self,
            betas=padded,
            verts_zero=verts - root[..., None, :],
            joints_zero=joints_zero,
            t_parent_joint=joints_zero - parent_pos,
            root_offset=root,
        )


@dataclass(frozen=True)
class ShapedBody:
    """
    A shaped body in its rest pose, everything relative to the pelvis.

    betas (..., 16); verts_zero (..., V, 3); joints_zero (..., 51, 3) for joints 1..51;
    t_parent_joint (..., 51, 3) joint offsets from their parents; root_offset (..., 3) the
    pelvis position in the template frame.
    """

    model: BodyModel
    betas: Tensor
    verts_zero: Tensor
    joints_zero: Tensor
    t_parent_joint: Tensor
    root_offset: Tensor

    def with_pose(self, T_world_root: Tensor, local_quats: Tensor) -> PosedBody:
        """Forward kinematics: T_world_root (..., 7), local_quats (..., 51, 4) wxyz."""
        Ts_world_joint = _forward_kinematics(
            self.model.parent_indices, self.t_parent_joint, T_world_root, local_quats
        )
        return PosedBody(
            shaped=self, T_world_root=T_world_root, local_quats=local_quats,
            Ts_world_joint=Ts_world_joint,
        )

    def with_pose_under_cpf(self, T_world_cpf: Tensor, local_quats: Tensor) -> PosedBody:
        """Forward kinematics with the root placed by Eq. 10 under T_world_cpf (..., 7).

        One FK pass with the root at identity, then one rigid transform of every joint: what
        `with_pose(T_world_root_from_cpf(...), ...)` gives, without walking the head chain
        twice (on a streamed window's two frames the second pass cost as much as the first).
        """
        batch = torch.broadcast_shapes(T_world_cpf.shape[:-1], local_quats.shape[:-2],
                                       self.t_parent_joint.shape[:-2])
        identity = self.t_parent_joint.new_zeros(batch + (7,))
        identity[..., 0] = 1.0
        Ts_root_joint = _forward_kinematics(self.model.parent_indices, self.t_parent_joint,
                                            identity, local_quats)
        T_root_cpf = se3_compose(Ts_root_joint[..., HEAD, :], self.T_head_cpf())
        T_world_root = se3_compose(T_world_cpf.expand(batch + (7,)), se3_inverse(T_root_cpf))
        return PosedBody(shaped=self, T_world_root=T_world_root,
                         local_quats=local_quats.expand(batch + local_quats.shape[-2:]),
                         Ts_world_joint=se3_compose(T_world_root[..., None, :], Ts_root_joint))

    def with_pose_decomposed(self, T_world_root: Tensor, body_quats: Tensor,
                             left_hand_quats: Tensor | None = None,
                             right_hand_quats: Tensor | None = None) -> PosedBody:
        """Pose from body_quats (..., 21, 4) and hand quats (..., 15, 4) (None = identity)."""
        return self.with_pose(
            T_world_root, _join_quats(body_quats, left_hand_quats, right_hand_quats)
        )

    def cpf_position(self) -> Tensor:
        """CPF position relative to the pelvis on the rest mesh, (..., 3)."""
        ids = self.model.cpf_vertex_ids
        return self.verts_zero[..., list(ids), :].mean(dim=-2)  # midpoint of the eye midpoints

    def body_joints_in_cpf(self, body_rotmats: Tensor) -> Tensor:
        """
        Pelvis and body joints in the CPF frame, (..., 22, 3), from body_rotmats (..., 21, 3, 3).

        What an MPJPE sees once Eq. 10 hangs the body under a known CPF: the root drops out.
        Matrix FK, so it is differentiable in unprojected network outputs (a training loss).
        """
        parents = self.model.parent_indices[:NUM_BODY_JOINTS]
        offsets = self.t_parent_joint[..., :NUM_BODY_JOINTS, :]
        eye = torch.eye(3, dtype=body_rotmats.dtype, device=body_rotmats.device)
        Rs: list[Tensor] = []
        ts: list[Tensor] = []
        for j, p in enumerate(parents):
            R_parent = eye if p < 0 else Rs[p]
            t_parent = offsets.new_zeros(3) if p < 0 else ts[p]
            ts.append(t_parent + torch.einsum("...ab,...b->...a", R_parent, offsets[..., j, :]))
            Rs.append(R_parent @ body_rotmats[..., j, :, :])
        ts = list(torch.broadcast_tensors(*ts))
        t_root_joint = torch.stack([torch.zeros_like(ts[0]), *ts], dim=-2)  # (..., 22, 3)
        R_head = Rs[HEAD]
        p_cpf = ts[HEAD] + torch.einsum("...ab,...b->...a", R_head, self.T_head_cpf()[..., 4:])
        return torch.einsum("...ba,...jb->...ja", R_head, t_root_joint - p_cpf[..., None, :])

    def T_head_cpf(self) -> Tensor:
        """
        CPF in the head frame, (..., 7): identity rotation, p_cpf - p_head at rest.

        Shape-dependent only (no pose correctives), as in the reference.
        """
        offset = self.cpf_position() - self.joints_zero[..., HEAD, :]
        q = torch.zeros(offset.shape[:-1] + (4,), dtype=offset.dtype, device=offset.device)
        q[..., 0] = 1.0
        return torch.cat((q, offset), dim=-1)


@dataclass(frozen=True)
class PosedBody:
    """A shaped body in a pose; Ts_world_joint (..., 51, 7): world frames of joints 1..51."""

    shaped: ShapedBody
    T_world_root: Tensor
    local_quats: Tensor
    Ts_world_joint: Tensor

    def joints_world(self) -> Tensor:
        """World joint positions (..., 52, 3): pelvis first, then joints 1..51."""
        batch = self.Ts_world_joint.shape[:-2]
        root = self.T_world_root[..., 4:].expand(batch + (3,))
        return torch.cat((root[..., None, :], self.Ts_world_joint[..., 4:]), dim=-2)

    def T_world_cpf(self) -> Tensor:
        """CPF pose in the world (..., 7) = T_world_head · T_head_cpf."""
        return se3_compose(self.Ts_world_joint[..., HEAD, :], self.shaped.T_head_cpf())

    def skin(self, pose_correctives: bool = False) -> Tensor:
        """
        Linear blend skinning: world vertices (..., V, 3).

        Each joint's skinning transform maps its rest position (pelvis-relative, axis-aligned)
        to its posed world frame; vertices blend those transforms by `weights`. Pose
        correctives add posedirs · (R_local - I) to the rest mesh first (visualization only).
        """
        model = self.shaped.model
        verts = self.shaped.verts_zero
        batch = self.Ts_world_joint.shape[:-2]
        if pose_correctives:
            eye = torch.eye(3, dtype=verts.dtype, device=verts.device)
            feat = (quat_to_matrix(self.local_quats) - eye).flatten(-3)  # (..., 459)
            verts = verts + torch.einsum("vcp,...p->...vc", model.posedirs, feat)
        Ts = torch.cat(
            (self.T_world_root.expand(batch + (7,))[..., None, :], self.Ts_world_joint), dim=-2
        )  # (..., 52, 7)
        rest = torch.nn.functional.pad(self.shaped.joints_zero, (0, 0, 1, 0))  # (..., 52, 3)
        R = quat_to_matrix(Ts[..., :4])  # (..., 52, 3, 3)
        t = Ts[..., 4:] - torch.einsum("...jab,...jb->...ja", R, rest)
        A = torch.cat((R, t[..., None]), dim=-1)  # (..., 52, 3, 4)
        M = torch.einsum("vj,...jab->...vab", model.weights, A)  # (..., V, 3, 4)
        return torch.einsum("...vab,...vb->...va", M[..., :3], verts) + M[..., 3]


# --------------------------------------------------------------------------------------------
# Kinematics helpers


def _join_quats(body_quats: Tensor, left: Tensor | None, right: Tensor | None) -> Tensor:
    """(..., 21, 4) body + (..., 15, 4) hands -> (..., 51, 4); missing hands are identity."""
    if body_quats.shape[-2:] != (NUM_BODY_JOINTS, 4):
        raise ValueError(f"body_quats must be (..., 21, 4), got {tuple(body_quats.shape)}")
    hands = []
    for hand in (left, right):
        if hand is None:
            hand = body_quats.new_zeros(body_quats.shape[:-2] + (NUM_HAND_JOINTS, 4))
            hand[..., 0] = 1.0
        hands.append(hand)
    batch = torch.broadcast_shapes(*(q.shape[:-2] for q in (body_quats, *hands)))
    parts = [body_quats.expand(batch + body_quats.shape[-2:])]
    parts += [h.expand(batch + h.shape[-2:]) for h in hands]
    return torch.cat(parts, dim=-2)


@functools.lru_cache(maxsize=8)
def level_plan(parents: tuple[int, ...], num: int | None = None
               ) -> tuple[list[tuple[list[int], list[int]]], list[int]]:
    """The level-order FK plan of joints 0..num-1 (cached: the lists are shared, not copies).

    Per tree level, parents before children: its joints and their parents' slots in the
    previous level (none for the root's children); and `unorder`, where joint j sits in level
    order. Why: one batched step per tree level (10 for SMPL-H) instead of one per joint
    (51); on the few frames a streamed window poses, per-op overhead is the whole cost.
    """
    num = len(parents) if num is None else num
    depth: list[int] = []
    for j in range(num):
        depth.append(0 if parents[j] < 0 else depth[parents[j]] + 1)
    levels = [[j for j in range(num) if depth[j] == d] for d in range(max(depth) + 1)]
    plan = [(level, [] if d == 0 else [levels[d - 1].index(parents[j]) for j in level])
            for d, level in enumerate(levels)]
    order = [j for level in levels for j in level]
    unorder = [0] * len(order)
    for k, j in enumerate(order):
        unorder[j] = k
    return plan, unorder


def _forward_kinematics(parents: tuple[int, ...], t_parent_joint: Tensor, T_world_root: Tensor,
                        local_quats: Tensor) -> Tensor:
    """
    World frames (..., 51, 7) of joints 1..51, one batched step per tree level.

    T_world_joint[j] = T_world_parent · (q_j, t_parent_joint[j]).
    """
    if local_quats.shape[-2:] != (len(parents), 4):
        raise ValueError(
            f"local_quats must be (..., {len(parents)}, 4), got {tuple(local_quats.shape)}"
        )
    batch = torch.broadcast_shapes(
        T_world_root.shape[:-1], local_quats.shape[:-2], t_parent_joint.shape[:-2]
    )
    T_root = T_world_root.expand(batch + (7,))
    quats = local_quats.expand(batch + local_quats.shape[-2:])
    offsets = t_parent_joint.expand(batch + t_parent_joint.shape[-2:])
    plan, unorder = level_plan(parents)
    q_prev, t_prev = T_root[..., None, :4], T_root[..., None, 4:]
    qs: list[Tensor] = []
    ts: list[Tensor] = []
    for joints, parent_slots in plan:
        q_parent = q_prev[..., parent_slots, :] if parent_slots else q_prev
        t_parent = t_prev[..., parent_slots, :] if parent_slots else t_prev
        q_prev = quat_multiply(q_parent, quats[..., joints, :])
        t_prev = t_parent + quat_apply(q_parent, offsets[..., joints, :])
        qs.append(q_prev)
        ts.append(t_prev)
    return torch.cat((torch.cat(qs, dim=-2), torch.cat(ts, dim=-2)), dim=-1)[..., unorder, :]


def _chain_to_root(parents: tuple[int, ...], joint: int) -> list[int]:
    """Joints from the root's child down to `joint` (51-joint indexing)."""
    chain = []
    while joint >= 0:
        chain.append(joint)
        joint = parents[joint]
    return chain[::-1]


def T_world_root_from_cpf(shaped: ShapedBody, quats: Tensor, T_world_cpf: Tensor) -> Tensor:
    """
    Root pose that puts the body's CPF exactly at `T_world_cpf` (paper Eq. 10).

    T_world_root = T_world_cpf · T_head_cpf⁻¹ · T_root_head(θ)⁻¹, with T_root_head from FK
    under an identity root. quats: local_quats (..., 51, 4) or body_quats (..., 21, 4) (only
    the head's ancestors matter, all body joints). Returns (..., 7).
    """
    parents = shaped.model.parent_indices
    if quats.shape[-2] not in (NUM_BODY_JOINTS, len(parents)) or quats.shape[-1] != 4:
        raise ValueError(f"quats must be (..., 21, 4) or (..., 51, 4), got {tuple(quats.shape)}")
    batch = torch.broadcast_shapes(
        quats.shape[:-2], shaped.t_parent_joint.shape[:-2], T_world_cpf.shape[:-1]
    )
    q = shaped.t_parent_joint.new_zeros(batch + (4,))
    q[..., 0] = 1.0
    t = shaped.t_parent_joint.new_zeros(batch + (3,))
    for j in _chain_to_root(parents, HEAD):  # T_root_head by FK along the head chain
        t = t + quat_apply(q, shaped.t_parent_joint[..., j, :])
        q = quat_multiply(q, quats[..., j, :])
    T_root_head = torch.cat((q, t), dim=-1)
    T_world_head = se3_compose(T_world_cpf, se3_inverse(shaped.T_head_cpf()))
    return se3_compose(T_world_head, se3_inverse(T_root_head))
