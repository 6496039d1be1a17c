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

"""Training data from real mocap: BVH reader, retargeting, per-frame labels, the data file."""

from __future__ import annotations

import argparse
import gzip
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from egoallo_ros.body.model import BodyModel, DEFAULT_MODEL_PATH
from egoallo_ros.cli.data import cpf_from_bvh, register
from egoallo_ros.geometry.numpy_se3 import quat_to_matrix
from egoallo_ros.motion.amass import amass_arrays
from egoallo_ros.motion.bvh import parse_bvh, read_bvh
from egoallo_ros.motion.dataset import ClipProcessor, prepare, split_clips, TrainingSet
from egoallo_ros.motion.retarget import calibrate_rest_axes, Retargeter
from egoallo_ros.motion.rig import load_rig
from egoallo_ros.motion.sequence import joint_speeds, mirror, training_arrays
from egoallo_ros.motion.shape import sample_betas, scale_trajectory
from egoallo_ros.motion.skeleton import (
    forward_kinematics,
    skeleton_from_model,
    SMPLH_MIRROR,
    SMPLH_PARENTS,
)

BANDAI = Path(__file__).resolve().parents[2] / "shared" / "data" / "motion" / "bandai"
WALK = BANDAI / "dataset-1" / "dataset-1_walk_normal_001.bvh.gz"
CLIPS = [WALK, BANDAI / "dataset-2" / "dataset-2_run_active_027.bvh.gz",
         BANDAI / "dataset-1" / "dataset-1_bow_active_001.bvh.gz",
         BANDAI / "dataset-2" / "dataset-2_wave-left-hand_normal_001.bvh.gz"]
BANDAI_RIG = load_rig("bandai").resolve()
needs_data = pytest.mark.skipif(not WALK.exists(), reason="shared Bandai data not present")

# -- a synthetic SMPL-H-layout body model (used when the shipped asset is absent) -------------
_BODY = np.array([
    [0, 0, 0], [0.06, -0.09, -0.01], [-0.06, -0.09, -0.01], [0, 0.11, -0.02],
    [0.10, -0.47, 0.0], [-0.10, -0.47, 0.0], [0, 0.24, 0.0], [0.09, -0.87, -0.04],
    [-0.09, -0.87, -0.04], [0, 0.30, 0.02], [0.12, -0.93, 0.08], [-0.12, -0.93, 0.08],
    [0, 0.51, -0.01], [0.07, 0.42, 0.0], [-0.07, 0.42, 0.0], [0, 0.58, 0.04],
    [0.17, 0.45, -0.01], [-0.17, 0.45, -0.01], [0.43, 0.43, -0.03], [-0.43, 0.43, -0.03],
    [0.68, 0.43, -0.02], [-0.68, 0.43, -0.02]])


def _synthetic_joints() -> np.ndarray:
    fingers = {"index": (0.09, -0.01, 0.025), "middle": (0.095, -0.01, 0.005),
               "pinky": (0.075, -0.015, -0.04), "ring": (0.085, -0.012, -0.02),
               "thumb": (0.03, -0.02, 0.03)}
    out = list(_BODY)
    for side, wrist in ((1.0, 20), (-1.0, 21)):
        for name, base in fingers.items():
            step = [0.025, -0.004, 0.015] if name == "thumb" else [0.028, 0.0, 0.0]
            for k in range(3):
                out.append(_BODY[wrist] + (np.array(base) + k * np.array(step)) * [side, 1, 1])
    return np.array(out) + np.array([0.0, 0.95, 0.0])


def write_synthetic_model(path: Path) -> Path:
    """Joints as vertices, plus 4 eye vertices and a skull-top vertex; linear shape space."""
    J = _synthetic_joints()
    eyes = J[15] + np.array([[-0.03, 0.06, 0.09], [-0.03, 0.06, 0.09],
                             [0.03, 0.06, 0.09], [0.03, 0.06, 0.09]])
    top = J[15] + np.array([[0.0, 0.17, 0.0]])
    sole = J[10] + np.array([[0.0, -0.03, 0.0]])
    V = np.concatenate([J, eyes, top, sole])
    n = V.shape[0]
    shapedirs = np.zeros((n, 3, 16))
    shapedirs[:, :, 0] = 0.06 * V  # overall size
    shapedirs[:, 0, 1] = 0.04 * V[:, 0]  # width
    legs = V[:, 1] < 0.9
    shapedirs[legs, 1, 2] = 0.03 * (V[legs, 1] - 0.9)  # leg length
    kintree = np.stack([np.concatenate([[2 ** 32 - 1], SMPLH_PARENTS[1:]]), np.arange(52)])
    np.savez(path, v_template=V, shapedirs=shapedirs, posedirs=np.zeros((n, 3, 459)),
             J_regressor=np.eye(52, n), weights=np.eye(n, 52), f=np.array([[0, 1, 2]]),
             kintree_table=kintree.astype(np.uint32), cpf_vertex_ids=np.arange(52, 56))
    return path


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> BodyModel:
    if DEFAULT_MODEL_PATH.exists():
        return BodyModel.load()
    return BodyModel.load(write_synthetic_model(tmp_path_factory.mktemp("m") / "model.npz"))


@pytest.fixture(scope="module")
def proc(model: BodyModel) -> ClipProcessor:
    return ClipProcessor(model)


# -- BVH reader -------------------------------------------------------------------------------
_TINY = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
  JOINT a
  {
    OFFSET 0 10 0
    CHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0166667
1 2 3 90 0 0 0 10 0 0 0 0
0 0 0 0 0 90 0 20 0 90 0 0
"""


def _rx(d: float) -> np.ndarray:
    c, s = np.cos(np.radians(d)), np.sin(np.radians(d))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(d: float) -> np.ndarray:
    c, s = np.cos(np.radians(d)), np.sin(np.radians(d))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_bvh_channel_orders_and_positions() -> None:
    clip = parse_bvh(_TINY, "tiny.bvh")
    assert clip.skeleton.names == ("root", "a") and clip.num_frames == 2
    assert abs(clip.fps - 60.0) < 0.01
    R, p = clip.fk()
    np.testing.assert_allclose(R[0, 0], _rx(90), atol=1e-9)
    # joint a's position channels (0, 10, 0) replace its OFFSET, in the parent frame
    np.testing.assert_allclose(p[0, 1], [1, 2, 3] + _rx(90) @ [0, 10, 0], atol=1e-9)
    np.testing.assert_allclose(R[1, 0], _rz(90), atol=1e-9)
    np.testing.assert_allclose(p[1, 1], _rz(90) @ [0, 20, 0], atol=1e-9)
    Rw, pw = clip.world(0.01, "y")  # Y-up cm -> Z-up m: file +Y becomes +Z
    np.testing.assert_allclose(pw[1, 1], [-0.2, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("text,needle", [
    (_TINY.replace("1 2 3 90 0 0 0 10 0 0 0 0\n", ""), "line 19: truncated"),
    (_TINY.replace("0 0 0 0 0 90", "0 0 0 0 x 90"), "line 20: non-numeric"),
    (_TINY.replace("0 0 0 0 0 90 0 20 0 90 0 0", "0 0 0 0 0 90 0 20"), "line 20: expected 12"),
    (_TINY.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), "line 8: expected a number"),
    (_TINY.replace("Yrotation Zrotation Xrotation", "Yrotation Zrotation Wrotation"),
     "line 9: unknown channel"),
    (_TINY.split("MOTION")[0], "no MOTION section"),
    (_TINY.replace("  }\n}\nMOTION", "MOTION"), "unexpected end of file"),
])
def test_bvh_malformed(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "bad.bvh.gz"
    with gzip.open(path, "wt") as f:
        f.write(text)
    with pytest.raises(ValueError, match=needle) as err:
        read_bvh(path)
    assert str(path) in str(err.value)


@needs_data
def test_bvh_real_clip_gz_and_plain(tmp_path: Path) -> None:
    clip = read_bvh(WALK)
    assert clip.skeleton.num_joints == 22 and abs(clip.fps - 30.0) < 0.01
    plain = tmp_path / "walk.bvh"
    plain.write_bytes(gzip.decompress(WALK.read_bytes()))
    np.testing.assert_array_equal(read_bvh(plain).motion, clip.motion)
    trunc = tmp_path / "trunc.bvh"
    trunc.write_text("\n".join(plain.read_text().splitlines()[:200]))
    with pytest.raises(ValueError, match=r"trunc\.bvh, line \d+: truncated"):
        read_bvh(trunc)


# -- retargeting ------------------------------------------------------------------------------
@needs_data
def test_retarget_error_bound(proc: ClipProcessor) -> None:
    for path in CLIPS:
        clip = read_bvh(path)
        target, resid = proc.fitted(clip, BANDAI_RIG)
        rt = Retargeter(target, BANDAI_RIG)
        ret = rt.retarget(clip)
        e_norm, e_raw = rt.normalized_error(clip, ret)
        assert e_norm < 0.03, (path.name, e_norm)  # directions and spine distribution
        assert e_raw < 0.10, (path.name, e_raw)  # including the β fit's length errors
        assert resid < 0.05


@needs_data
def test_rest_axes_table_matches_the_data(proc: ClipProcessor) -> None:
    target, _ = proc.fitted(read_bvh(WALK), BANDAI_RIG)
    files = sorted(BANDAI.glob("dataset-*/*.bvh.gz"))[::300]
    voted = calibrate_rest_axes(Retargeter(target, BANDAI_RIG), [read_bvh(f) for f in files])
    arms = ("Shoulder", "UpperArm", "LowerArm", "Hand")
    torso_legs = [n for n in voted if not n.startswith(arms)]
    assert {n: voted[n] for n in torso_legs} == {n: BANDAI_RIG.rest_axes[n] for n in torso_legs}


# -- per-frame labels -------------------------------------------------------------------------
@needs_data
def test_walk_contacts_alternate(proc: ClipProcessor) -> None:
    seq, target, _ = proc.posed(read_bvh(WALK))
    c = training_arrays(seq, target)["contacts"]
    left, right = c[:, 6] | c[:, 9], c[:, 7] | c[:, 10]  # ankle or toe
    assert left.mean() > 0.15 and right.mean() > 0.15
    # Phases: which foot alone is down; they must alternate L, R, L, ... at least 3 times.
    only = np.where(left & ~right, 1, np.where(right & ~left, 2, 0))
    phases = [int(x) for x in only if x]
    changes = [a for a, b in zip(phases, phases[1:] + [0]) if a != b]
    assert len(changes) >= 3 and all(a != b for a, b in zip(changes, changes[1:]))
    assert not c[:, [0, 1, 2, 5, 8, 11, 12, 13, 14, 15, 16, 17, 18]].any()


@needs_data
def test_floor_at_zero(proc: ClipProcessor) -> None:
    seq, target, _ = proc.posed(read_bvh(WALK))
    arr = training_arrays(seq, target)
    toes = arr["joints_world"][:, [10, 11], 2]
    planted = arr["contacts"][:, [9, 10]]
    assert abs(np.median(toes[planted]) - 0.01) < 0.01  # planted toes ~1 cm up (reference)
    assert abs(float(arr["floor_z"])) < 1e-6  # already normalized by `posed`


@needs_data
def test_mirror_twice_is_identity_and_swaps_sides(proc: ClipProcessor) -> None:
    seq, target, _ = proc.posed(read_bvh(CLIPS[3]))
    twice = mirror(mirror(seq))
    np.testing.assert_allclose(twice.local_rots, seq.local_rots, atol=1e-12)
    np.testing.assert_allclose(twice.R_world_root, seq.R_world_root, atol=1e-12)
    np.testing.assert_allclose(twice.p_world_root, seq.p_world_root, atol=1e-12)
    m = mirror(seq)
    _, p = forward_kinematics(seq.R_world_root, seq.p_world_root, seq.local_rots,
                              target.t_parent_joint)
    _, pm = forward_kinematics(m.R_world_root, m.p_world_root, m.local_rots,
                               target.t_parent_joint)
    # The mirror of joint j is the reflection of joint mirror(j), up to skeleton asymmetry.
    refl = p[:, SMPLH_MIRROR] * np.array([-1.0, 1.0, 1.0])
    assert np.abs(pm - refl).max() < 0.02
    # Hands: the left hand's curl is the right hand's, mirrored (not left untouched).
    np.testing.assert_allclose(m.local_rots[:, 21:36],
                               np.diag([-1, 1, 1]) @ seq.local_rots[:, 36:51]
                               @ np.diag([-1, 1, 1]), atol=1e-12)


@needs_data
def test_cpf_in_front_of_and_above_head(proc: ClipProcessor) -> None:
    seq, target, _ = proc.posed(read_bvh(WALK))
    off = target.T_head_cpf[4:]  # head frame: +Y up, +Z forward, +X left
    assert abs(off[0]) < 0.01 and 0.02 < off[1] < 0.15 and 0.04 < off[2] < 0.15
    arr = training_arrays(seq, target)
    head = arr["joints_world"][:, 15]
    cpf = arr["T_world_cpf"][:, 4:]
    fwd = np.stack([quat_to_matrix(q)[:, 2] for q in arr["T_world_cpf"][:, :4]])
    d = cpf - head
    assert np.all(d[:, 2] > 0.0)  # above
    assert np.all(np.sum(d * fwd, axis=1) > 0.03)  # in front
    assert np.all(np.linalg.norm(d, axis=1) < 0.2)
    # Relative motion convention (§3.3): stored frame i holds (i-1 -> i) from raw frames.
    rel = arr["T_cpf_tm1_cpf_t"]
    R0, R1 = quat_to_matrix(arr["T_world_cpf"][0, :4]), quat_to_matrix(arr["T_world_cpf"][1, :4])
    np.testing.assert_allclose(quat_to_matrix(rel[1, :4]), R0.T @ R1, atol=1e-5)
    np.testing.assert_allclose(rel[1, 4:], R0.T @ (cpf[1] - cpf[0]), atol=1e-5)


@needs_data
def test_shape_augmentation_keeps_feet_planted(model: BodyModel, proc: ClipProcessor) -> None:
    seq, fitted, _ = proc.posed(read_bvh(WALK))
    rng = np.random.default_rng(3)
    betas = sample_betas(model, rng)
    new = skeleton_from_model(model, betas)
    assert 1.49 < new.height < 1.96
    for target, moved in ((fitted, seq), (new, scale_trajectory(seq, fitted, new))):
        arr = training_arrays(moved, target)
        p = arr["joints_world"]
        v = joint_speeds(p)
        c = arr["contacts"]
        # toes while in contact: stationary (below the 5 mm/frame label threshold anyway)
        assert c[:, 9].sum() > 10
        assert v[:, 10][c[:, 9]].mean() < 0.004
        # and the planted toe of the new shape barely slides over whole contact phases
        assert np.percentile(v[:, 10], 30) < 0.005


# -- the training-set file --------------------------------------------------------------------
@needs_data
def test_training_set_round_trip(tmp_path: Path, model: BodyModel,
                                 proc: ClipProcessor) -> None:
    out = tmp_path / "train.h5"
    paths = [str(p) for p in CLIPS[:3]]
    st = prepare(paths, out, model, seed=7, n_shapes=1, val_fraction=0.34, progress=False)
    assert st["train"]["clips"] + st["val"]["clips"] == 3 and st["val"]["clips"] == 1
    assert split_clips(paths, 7, 0.34) == split_clips(list(reversed(paths)), 7, 0.34)
    ts = TrainingSet(out, "all")
    i = sorted(paths).index(paths[0])  # clip i's shapes come from the generator (seed, i)
    recs = ClipProcessor(model).records(paths[0], 1, np.random.default_rng([7, i]))
    seq = ts.names.index(recs[1].name)  # the mirrored copy, variant 1 (sampled shape)
    w = ts.window(seq, 1, 0, recs[1].length)
    assert w["mask"].all()
    np.testing.assert_allclose(w["betas"], recs[1].betas[1], atol=1e-6)
    np.testing.assert_allclose(w["body_quats"], recs[1].shared["body_quats"], atol=1e-6)
    for k in ("T_world_root", "T_world_cpf", "T_cpf_tm1_cpf_t", "contacts"):
        np.testing.assert_allclose(w[k], recs[1].variants[1][k], atol=1e-6)
    rng = np.random.default_rng(0)
    b = ts.sample_batch(rng, 4, 128)
    assert b["body_quats"].shape == (4, 128, 21, 4) and b["hand_quats"].shape == (4, 128, 30, 4)
    assert b["T_world_cpf"].dtype == np.float32 and b["mask"].dtype == bool
    short = int(np.argmin(ts._length))
    w = ts.window(short, 0, 0, 500)
    n = int(ts._length[short])
    assert w["mask"][:n].all() and not w["mask"][n:].any()
    last = np.repeat(w["T_world_root"][n - 1:n], 500 - n, axis=0)
    np.testing.assert_array_equal(w["T_world_root"][n:], last)
    assert len(TrainingSet(out, "train")) >= 1
    mem = TrainingSet(out, "all", in_memory=True)
    fast = mem.sample_batch(np.random.default_rng(5), 6, 200)
    seqs, variants, starts = mem.draw(np.random.default_rng(5), 6, 200)
    for i, (q, v, s0) in enumerate(zip(seqs, variants, starts)):
        w = ts.window(int(q), int(v), int(s0), 200)
        for k, x in w.items():
            np.testing.assert_array_equal(fast[k][i], x, err_msg=k)


@needs_data
def test_prepare_workers_write_the_same_file(tmp_path: Path, model: BodyModel) -> None:
    """Four real clips (two skeletons) and a broken file: 2 processes write what 1 writes."""
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n")
    paths = [str(p) for p in CLIPS] + [str(bad)]
    stats, files = [], []
    for workers in (1, 2):
        out = tmp_path / f"workers{workers}.h5"
        stats.append(prepare(paths, out, model, seed=3, n_shapes=1, val_fraction=0.25,
                             progress=False, workers=workers))
        files.append(out)
    assert stats[0] == stats[1]
    assert len(stats[0]["failed_clips"]) == 1 and str(bad) in stats[0]["failed_clips"][0]
    assert stats[0]["sources"]["bandai"]["clips"] == 4
    with h5py.File(files[0]) as a, h5py.File(files[1]) as b:
        assert dict(a.attrs) == dict(b.attrs)
        names: list[str] = []
        a.visit(lambda n: names.append(n) if isinstance(a[n], h5py.Dataset) else None)
        assert len(names) == 16
        for n in names:
            np.testing.assert_array_equal(a[n][...], b[n][...], err_msg=n)


def test_amass_synthetic(tmp_path: Path, model: BodyModel) -> None:
    rng = np.random.default_rng(0)
    T = 150
    poses = 0.1 * rng.standard_normal((T, 156))
    poses[:, :3] = [np.pi / 2, 0.0, 0.0]  # SMPL +Y up -> world +Z up
    trans = np.stack([np.linspace(0, 1.5, T), np.zeros(T), np.full(T, 0.9)], axis=1)
    path = tmp_path / "seq_poses.npz"
    np.savez(path, poses=poses, trans=trans, betas=np.zeros(16), mocap_framerate=60.0,
             gender="neutral")
    target, (arr, arr_m) = amass_arrays(path, model)
    n = len(range(int(0.1 * T), int(0.9 * T)))
    assert arr["body_quats"].shape == (n // 2 - 1, 21, 4)  # 60 -> 30 fps, raw frame 0 dropped
    R = quat_to_matrix(arr["body_quats"][3, 4])
    assert np.allclose(R, quat_to_matrix(arr["body_quats"][3, 4]))
    # pelvis = trans + the template pelvis, minus the floor
    idx = np.linspace(0, n - 1, n // 2).astype(int)[1:]
    want = trans[int(0.1 * T):][idx] + target.root_offset
    want[:, 2] -= float(arr["floor_z"])
    np.testing.assert_allclose(arr["T_world_root"][:, 4:], want, atol=1e-5)
    assert arr_m["hand_quats"].shape == arr["hand_quats"].shape
    bad = tmp_path / "bad.npz"
    np.savez(bad, poses=poses[:, :72], trans=trans, betas=np.zeros(10), mocap_framerate=60.0)
    with pytest.raises(ValueError, match="bad.npz.*'poses'"):
        amass_arrays(bad, model)


@needs_data
def test_cpf_from_bvh_and_cli(tmp_path: Path, model: BodyModel) -> None:
    out, info = cpf_from_bvh(str(WALK), model)
    assert info["rig"] == "bandai" and 0 < info["retarget_error_m"] < 0.03
    T = read_bvh(WALK).num_frames
    assert out["Ts_world_cpf"].shape == (T, 7) and out["joints_world"].shape == (T, 52, 3)
    assert out["betas"].shape == (16,) and out["timestamps_ns"][0] == 0
    assert abs(out["timestamps_ns"][1] - 33_333_300) < 1000
    # subtracting floor_z gives the training convention
    toe = out["joints_world"][:, 10]
    planted = joint_speeds(toe[:, None])[:, 0] < 0.005
    assert abs(np.median(toe[planted, 2] - out["floor_z"]) - 0.01) < 0.01
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["prepare-data", "--bvh", "a", "b", "--out", "x.h5",
                              "--augment-shapes", "2", "--limit", "5"])
    assert args.bvh == ["a", "b"] and args.augment_shapes == 2 and callable(args.func)
    assert args.workers == len(os.sched_getaffinity(0))  # default: the usable CPUs
    assert parser.parse_args(["prepare-data", "--bvh", "a", "--out", "x.h5", "--workers",
                              "3"]).workers == 3
    with pytest.raises(SystemExit):
        parser.parse_args(["prepare-data", "--bvh", "a", "--out", "x.h5", "--workers", "0"])
    assert callable(parser.parse_args(["cpf-from-bvh", "f.bvh", "--out", "t.npz"]).func)
    assert callable(parser.parse_args(["render-data", "f.bvh", "--out", "a.png"]).func)


@needs_data
def test_numpy_fk_matches_body_model(model: BodyModel, proc: ClipProcessor) -> None:
    import torch

    from egoallo_ros.geometry import se3_compose
    from egoallo_ros.geometry.numpy_se3 import matrix_to_quat, se3_from_rt

    seq, target, _ = proc.posed(read_bvh(CLIPS[2]))
    arr = training_arrays(seq, target, floor_z=0.0, drop_first=False)
    shaped = model.with_shape(torch.tensor(target.betas, dtype=torch.float32))
    T = torch.tensor(se3_from_rt(seq.R_world_root, seq.p_world_root), dtype=torch.float32)
    posed = shaped.with_pose(T, torch.tensor(matrix_to_quat(seq.local_rots), dtype=torch.float32))
    np.testing.assert_allclose(posed.joints_world().numpy(), arr["joints_world"], atol=1e-5)
    cpf = se3_compose(posed.Ts_world_joint[:, 14], shaped.T_head_cpf().expand(len(T), 7))
    np.testing.assert_allclose(cpf[:, 4:].numpy(), arr["T_world_cpf"][:, 4:], atol=1e-5)
