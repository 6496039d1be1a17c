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

"""Body model: the shipped open asset, the SMPL-H loader on synthetic files, Eq. 10."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from egoallo_ros.body.joints import HEAD, JOINT_NAMES, MIRROR_PERMUTATION, SMPLH_PARENT_INDICES
from egoallo_ros.body.model import BodyModel, T_world_root_from_cpf
from egoallo_ros.geometry import quat_normalize, quat_to_matrix, se3_apply, se3_inverse

_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "f", "kintree_table")


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel.load()


def _random_quats(gen: torch.Generator, *shape: int, scale: float = 0.6) -> torch.Tensor:
    q = torch.randn(*shape, 4, generator=gen) * scale
    q[..., 0] += 1.0
    return quat_normalize(q)


def _synthetic_arrays(num_verts: int = 60, seed: int = 0) -> dict[str, np.ndarray]:
    """A tiny SMPL-H-layout model: random mesh, one vertex per joint driving the regressor."""
    rng = np.random.default_rng(seed)
    kintree = np.zeros((2, 52), dtype=np.uint32)
    kintree[0, 0] = np.iinfo(np.uint32).max
    kintree[0, 1:] = np.array(SMPLH_PARENT_INDICES) + 1
    kintree[1] = np.arange(52)
    reg = np.zeros((52, num_verts))
    reg[np.arange(52), np.arange(52)] = 1.0
    weights = rng.random((num_verts, 52))
    return {
        "v_template": rng.normal(size=(num_verts, 3)),
        "shapedirs": rng.normal(size=(num_verts, 3, 16)) * 0.01,
        "posedirs": rng.normal(size=(num_verts, 3, 459)) * 1e-3,
        "J_regressor": reg,
        "weights": weights / weights.sum(axis=1, keepdims=True),
        "f": rng.integers(0, num_verts, size=(20, 3)).astype(np.int64),
        "kintree_table": kintree,
        "bs_style": np.array(b"lbs"),
        "bs_type": np.array(b"lrotmin"),
        "cpf_vertex_ids": np.array([52, 53, 54, 55]),
    }


def _stature(model: BodyModel, betas: torch.Tensor) -> torch.Tensor:
    v = model.with_shape(betas).verts_zero
    return v[..., 1].amax(-1) - v[..., 1].amin(-1)


# --- shipped asset ---------------------------------------------------------------------------


def test_asset_layout(model: BodyModel) -> None:
    path = Path(__file__).resolve().parents[1] / "egoallo_ros" / "assets" / "body_model.npz"
    assert path.stat().st_size <= 10 * 1024 * 1024
    assert model.num_betas == 16
    assert model.parent_indices == SMPLH_PARENT_INDICES
    assert torch.allclose(model.weights.sum(1), torch.ones(model.num_verts), atol=1e-5)
    assert torch.allclose(model.J_regressor.sum(1), torch.ones(52), atol=1e-4)
    assert (model.J_regressor >= 0).all()


def test_rest_height_and_monotone_height_direction(model: BodyModel) -> None:
    rest = float(_stature(model, torch.zeros(16)))
    assert 1.5 < rest < 2.0
    betas = torch.zeros(13, 16)
    betas[:, 0] = torch.linspace(-3.0, 3.0, 13)
    heights = _stature(model, betas)
    assert (heights.diff() > 0).all()
    assert heights[0] < 1.50 and heights[-1] > 1.95  # the adult range is reachable


def test_rest_pose_is_t_pose_facing_z(model: BodyModel) -> None:
    j = torch.cat((torch.zeros(1, 3), model.with_shape(torch.zeros(16)).joints_zero))
    ix = {n: i for i, n in enumerate(JOINT_NAMES)}
    assert j[ix["head"], 1] > j[ix["neck"], 1] > j[ix["pelvis"], 1] > j[ix["left_knee"], 1]
    assert j[ix["left_hip"], 0] > 0 > j[ix["right_hip"], 0]  # +X is the body's left
    assert j[ix["left_foot"], 2] > j[ix["left_ankle"], 2] + 0.05  # toes point +Z
    arm = j[ix["left_wrist"]] - j[ix["left_shoulder"]]
    assert arm[0] > 0.4 and arm[1:].abs().max() < 0.02  # arm straight out along +X
    cpf = model.with_shape(torch.zeros(16)).T_head_cpf()
    assert cpf[6] > 0.03 and cpf[5] > 0.0  # eyes forward of and above the head joint


def test_cpf_matches_input_after_eq10(model: BodyModel) -> None:
    gen = torch.Generator().manual_seed(0)
    S, T = 3, 5
    shaped = model.with_shape(torch.randn(S, 1, 16, generator=gen))
    local = _random_quats(gen, S, T, 51)
    T_world_cpf = torch.cat(
        (_random_quats(gen, S, T, scale=2.0), torch.randn(S, T, 3, generator=gen)), dim=-1)
    once = shaped.with_pose_under_cpf(T_world_cpf, local)  # one FK pass, the same body
    reference = shaped.with_pose(T_world_root_from_cpf(shaped, local, T_world_cpf), local)
    assert (once.joints_world() - reference.joints_world()).abs().max() < 1e-5
    assert (once.T_world_cpf()[..., 4:] - T_world_cpf[..., 4:]).abs().max() < 1e-5
    for quats in (local, local[..., :21, :]):
        T_world_root = T_world_root_from_cpf(shaped, quats, T_world_cpf)
        assert T_world_root.shape == (S, T, 7)
        posed = shaped.with_pose(T_world_root, local)
        got = posed.T_world_cpf()
        assert (got[..., 4:] - T_world_cpf[..., 4:]).norm(dim=-1).max() < 1e-5
        # Same rotation: the CPF axes agree.
        axes = torch.eye(3).expand(S, T, 3, 3)
        d = se3_apply(got[..., None, :], axes) - se3_apply(T_world_cpf[..., None, :], axes)
        assert d.abs().max() < 1e-5


def test_body_joints_in_cpf_match_the_body_hung_under_its_cpf(model: BodyModel) -> None:
    # The training loss's matrix FK against the quaternion FK posed by Eq. 10 under any CPF.
    gen = torch.Generator().manual_seed(2)
    S, T = 2, 4
    shaped = model.with_shape(torch.randn(S, 1, 16, generator=gen))
    local = _random_quats(gen, S, T, 51, scale=1.0)
    T_world_cpf = torch.cat(
        (_random_quats(gen, S, T, scale=2.0), torch.randn(S, T, 3, generator=gen)), dim=-1)
    posed = shaped.with_pose(T_world_root_from_cpf(shaped, local, T_world_cpf), local)
    expected = se3_apply(se3_inverse(T_world_cpf)[..., None, :], posed.joints_world()[..., :22, :])
    got = shaped.body_joints_in_cpf(quat_to_matrix(local[..., :21, :]))
    assert got.shape == (S, T, 22, 3)
    assert (got - expected).abs().max() < 1e-5


def test_bone_lengths_pose_invariant(model: BodyModel) -> None:
    gen = torch.Generator().manual_seed(1)
    shaped = model.with_shape(torch.randn(2, 1, 16, generator=gen))
    T_root = torch.cat((_random_quats(gen, 2, 4), torch.randn(2, 4, 3, generator=gen)), -1)
    posed = shaped.with_pose(T_root, _random_quats(gen, 2, 4, 51, scale=1.0))
    joints = posed.joints_world()
    assert joints.shape == (2, 4, 52, 3)
    parents = torch.tensor(SMPLH_PARENT_INDICES) + 1
    lengths = (joints[..., 1:, :] - joints[..., parents, :]).norm(dim=-1)
    rest = shaped.t_parent_joint.norm(dim=-1)
    assert torch.allclose(lengths, rest.expand_as(lengths), atol=1e-5)


def test_skin_identity_pose_is_rest_mesh(model: BodyModel) -> None:
    shaped = model.with_shape(torch.zeros(16))
    T_root = torch.tensor([1.0, 0, 0, 0, 0.3, -0.2, 1.0])
    quats = torch.zeros(51, 4)
    quats[:, 0] = 1.0
    verts = shaped.with_pose(T_root, quats).skin()
    assert torch.allclose(verts, shaped.verts_zero + T_root[4:], atol=1e-5)
    # Rigid check: a vertex fully bound to the head moves with the head frame.
    posed = shaped.with_pose_decomposed(T_root, _random_quats(torch.Generator(), 21))
    head_only = int(torch.nonzero(model.weights[:, HEAD + 1] > 0.999)[0])
    local = shaped.verts_zero[head_only] - shaped.joints_zero[HEAD]
    expect = se3_apply(posed.Ts_world_joint[HEAD], local)
    assert torch.allclose(posed.skin()[head_only], expect, atol=1e-5)
    cpf_local = se3_apply(se3_inverse(posed.T_world_cpf()), expect)
    assert torch.isfinite(cpf_local).all()


def test_mirror_permutation() -> None:
    perm = MIRROR_PERMUTATION
    assert sorted(perm) == list(range(51))
    assert all(perm[perm[j]] == j for j in range(51))
    names = JOINT_NAMES[1:]
    assert names[perm[names.index("left_wrist")]] == "right_wrist"
    assert names[perm[names.index("right_thumb3")]] == "left_thumb3"
    assert perm[HEAD] == HEAD


# --- synthetic SMPL-H file -------------------------------------------------------------------


def test_synthetic_smplh_npz(tmp_path: Path) -> None:
    arrays = _synthetic_arrays()
    path = tmp_path / "model.npz"
    np.savez(path, **arrays)
    model = BodyModel.load(path)
    assert model.parent_indices == SMPLH_PARENT_INDICES
    assert model.cpf_vertex_ids == (52, 53, 54, 55)
    assert model.faces.dtype == torch.int64 and model.v_template.dtype == torch.float32
    betas = torch.randn(4, 10)  # fewer columns than the model has
    shaped = model.with_shape(betas)
    assert shaped.betas.shape == (4, 16)
    assert shaped.root_offset.shape == (4, 3)
    expect_joints = (model.v_template[1:52] + torch.einsum(
        "vcb,nb->nvc", model.shapedirs[1:52, :, :10], betas))
    assert torch.allclose(shaped.joints_zero + shaped.root_offset[:, None], expect_joints,
                          atol=1e-5)
    gen = torch.Generator().manual_seed(2)
    T_world_cpf = torch.cat((_random_quats(gen, 4), torch.randn(4, 3, generator=gen)), -1)
    body = _random_quats(gen, 4, 21)
    T_world_root = T_world_root_from_cpf(shaped, body, T_world_cpf)
    posed = shaped.with_pose_decomposed(T_world_root, body)
    assert torch.allclose(posed.T_world_cpf()[:, 4:], T_world_cpf[:, 4:], atol=1e-5)
    assert posed.skin(pose_correctives=True).shape == (4, 60, 3)
    # Without a cpf_vertex_ids key the SMPL-H defaults are used, and must exist in the mesh.
    del arrays["cpf_vertex_ids"]
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="cpf_vertex_ids"):
        BodyModel.load(path)


@pytest.mark.parametrize("key", _KEYS)
def test_missing_key_is_named(tmp_path: Path, key: str) -> None:
    arrays = _synthetic_arrays()
    del arrays[key]
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=rf"bad\.npz.*'{key}'"):
        BodyModel.load(path)


@pytest.mark.parametrize("key, shape", [
    ("v_template", (60, 2)), ("shapedirs", (59, 3, 16)), ("posedirs", (60, 3, 100)),
    ("J_regressor", (24, 60)), ("weights", (60, 24)), ("f", (20, 4)),
    ("kintree_table", (2, 24)), ("cpf_vertex_ids", (3,)),
])
def test_misshaped_key_is_named(tmp_path: Path, key: str, shape: tuple) -> None:
    arrays = _synthetic_arrays()
    arrays[key] = np.zeros(shape, dtype=arrays[key].dtype)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=rf"'{key}' has shape"):
        BodyModel.load(path)


@pytest.mark.parametrize("key, value", [("bs_type", b"lrotmax"), ("bs_style", "dqs")])
def test_bad_blend_style_is_named(tmp_path: Path, key: str, value) -> None:
    arrays = _synthetic_arrays()
    arrays[key] = np.array(value)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=rf"'{key}'"):
        BodyModel.load(path)


def test_bad_kintree_and_missing_file(tmp_path: Path) -> None:
    arrays = _synthetic_arrays()
    arrays["kintree_table"][0, 5] = 40  # a parent after its child
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="kintree_table"):
        BodyModel.load(path)
    with pytest.raises(FileNotFoundError):
        BodyModel.load(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        BodyModel.load(tmp_path / "junk.npz")
