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
Rig maps, BVH in other namings, and export: on real Bandai motion and the real body model.

The CMU- and Mixamo-named files are written by the package's own BVH writer from the Bandai
walk retargeted onto the body model, in each rig's hierarchy (its extra joints, End Sites,
units and channel orders), so reading them back must recover that motion.
"""

from __future__ import annotations

import gzip
from pathlib import Path
from typing import Iterator, NamedTuple

import h5py
import numpy as np
import pytest
import torch

from egoallo_ros.body.joints import JOINT_NAMES
from egoallo_ros.body.model import BodyModel
from egoallo_ros.cli.data import cpf_from_bvh
from egoallo_ros.cli.main import main
from egoallo_ros.geometry.numpy_se3 import quat_to_matrix, slerp_matrix, so3_matrix_log
from egoallo_ros.motion.bvh import (
    BvhSkeleton,
    matrix_to_euler,
    read_bvh,
    write_bvh,
    Y_UP_TO_Z_UP,
)
from egoallo_ros.motion.dataset import ClipProcessor, prepare
from egoallo_ros.motion.retarget import Retargeter
from egoallo_ros.motion.rig import detect_rig, load_rig, parse_rig, rigs_from_args, UNITS
from egoallo_ros.motion.sequence import downsample_indices, joint_speeds, PosedSequence
from egoallo_ros.motion.skeleton import forward_kinematics, TargetSkeleton

REPO = Path(__file__).resolve().parents[1]
BANDAI = REPO.parent / "shared" / "data" / "motion" / "bandai"
WALK = BANDAI / "dataset-1" / "dataset-1_walk_normal_001.bvh.gz"
REFERENCE = REPO / "test" / "data" / "bandai_prepare_reference.npz"
needs_data = pytest.mark.skipif(not WALK.exists(), reason="shared Bandai data not present")
CONTRACT_KEYS = {"Ts_world_cpf", "floor_z", "timestamps_ns", "joints_world", "betas"}


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """One torch thread: the β fits are many tiny model evaluations (threads only contend)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def model() -> BodyModel:
    return BodyModel.load()


class Walk(NamedTuple):
    seq: PosedSequence
    target: TargetSkeleton


@pytest.fixture(scope="module")
def walk(model: BodyModel) -> Walk:
    """The first 150 frames of the real Bandai walk on its fitted body (floor at z = 0)."""
    seq, target, _ = ClipProcessor(model, [load_rig("bandai")]).posed(read_bvh(WALK))
    n = 150
    return Walk(PosedSequence(seq.R_world_root[:n], seq.p_world_root[:n], seq.local_rots[:n],
                              seq.fps), target)


# -- BVH files in other rigs' hierarchies -----------------------------------------------------
#: (name, parent name, body joint (52-index) or None for a rig's own extra joint)
Layout = list[tuple[str, str | None, int | None]]


def _cmu_layout() -> Layout:
    out: Layout = [("Hips", None, 0)]
    for s, side, o in (("L", "Left", 0), ("R", "Right", 1)):
        out += [(f"{s}HipJoint", "Hips", None), (f"{side}Hip", f"{s}HipJoint", 1 + o),
                (f"{side}Knee", f"{side}Hip", 4 + o), (f"{side}Ankle", f"{side}Knee", 7 + o),
                (f"{side}Toe", f"{side}Ankle", 10 + o)]
    out += [("LowerBack", "Hips", 3), ("Spine", "LowerBack", 6), ("Spine1", "Spine", 9),
            ("Neck", "Spine1", 12), ("Neck1", "Neck", None), ("Head", "Neck1", 15)]
    for s, side, o in (("l", "Left", 0), ("r", "Right", 1)):
        out += [(f"{side}Collar", "Spine1", 13 + o), (f"{side}Shoulder", f"{side}Collar", 16 + o),
                (f"{side}Elbow", f"{side}Shoulder", 18 + o),
                (f"{side}Wrist", f"{side}Elbow", 20 + o), (f"{s}hand", f"{side}Wrist", None)]
    return out


def _mixamo_layout() -> Layout:
    ns = "mixamorig:"
    out: Layout = [(ns + "Hips", None, 0)]
    for side, o in (("Left", 0), ("Right", 1)):
        out += [(f"{ns}{side}UpLeg", ns + "Hips", 1 + o),
                (f"{ns}{side}Leg", f"{ns}{side}UpLeg", 4 + o),
                (f"{ns}{side}Foot", f"{ns}{side}Leg", 7 + o),
                (f"{ns}{side}ToeBase", f"{ns}{side}Foot", 10 + o),
                (f"{ns}{side}Toe_End", f"{ns}{side}ToeBase", None)]
    out += [(ns + "Spine", ns + "Hips", 3), (ns + "Spine1", ns + "Spine", 6),
            (ns + "Spine2", ns + "Spine1", 9), (ns + "Neck", ns + "Spine2", 12),
            (ns + "Head", ns + "Neck", 15), (ns + "HeadTop_End", ns + "Head", None)]
    for side, o in (("Left", 0), ("Right", 1)):
        out += [(f"{ns}{side}Shoulder", ns + "Spine2", 13 + o),
                (f"{ns}{side}Arm", f"{ns}{side}Shoulder", 16 + o),
                (f"{ns}{side}ForeArm", f"{ns}{side}Arm", 18 + o),
                (f"{ns}{side}Hand", f"{ns}{side}ForeArm", 20 + o)]
    return out


def _extra_offset(name: str, anchor: int, J: np.ndarray) -> np.ndarray:
    """A rig's own joint (m, body rest frame): CMU's hip/neck joints sit on their parent."""
    if name.endswith("hand"):
        return J[25 if anchor == 20 else 40] - J[anchor]  # toward the middle finger
    if name.endswith("Toe_End"):
        return np.array([0.0, 0.0, 0.05])
    if name.endswith("HeadTop_End"):
        return np.array([0.0, 0.18, 0.0])
    return np.zeros(3)


def write_rig_bvh(path: Path, layout: Layout, seq: PosedSequence, target: TargetSkeleton,
                  unit: float, root_order: str, order: str, fps: float) -> Path:
    """The motion as a BVH in `layout`'s hierarchy, `unit` metres per file unit, Y up."""
    names = [n for n, _, _ in layout]
    parents = np.array([-1 if p is None else names.index(p) for _, p, _ in layout])
    body = [b for _, _, b in layout]
    J = target.joints_rest
    pos = np.zeros((len(layout), 3))  # rest positions (m, body frame)
    offsets = np.zeros((len(layout), 3))
    for i, (name, _, b) in enumerate(layout):
        if parents[i] < 0:
            continue
        anchor = next(body[a] for a in _ancestors(parents, i) if body[a] is not None)
        pos[i] = J[b] if b is not None else pos[parents[i]] + _extra_offset(name, anchor, J)
        offsets[i] = pos[i] - pos[parents[i]]
    rot = tuple(f"{c}rotation" for c in order)
    channels = tuple(((("xposition", "yposition", "zposition")
                       + tuple(f"{c}rotation" for c in root_order)) if p < 0 else rot)
                     for p in parents)
    leaves = {i: np.array([0.0, 0.0, 0.0]) + 0.3 * offsets[i]
              for i in range(len(layout)) if i not in parents}
    sk = BvhSkeleton(tuple(names), parents, offsets / unit, channels,
                     {i: v / unit for i, v in leaves.items()})
    T = seq.num_frames
    local = np.broadcast_to(np.eye(3), (T, len(layout), 3, 3)).copy()
    C_T = Y_UP_TO_Z_UP.T
    for i, b in enumerate(body):
        if b == 0:
            local[:, i] = C_T @ seq.R_world_root
        elif b is not None:
            local[:, i] = seq.local_rots[:, b - 1]
    return write_bvh(path, sk, local, seq.p_world_root @ C_T.T / unit, 1.0 / fps)


def _ancestors(parents: np.ndarray, i: int) -> list[int]:
    out = []
    while parents[i] >= 0:
        i = int(parents[i])
        out.append(i)
    return out


def upsample2(seq: PosedSequence) -> PosedSequence:
    """The motion at twice the frame rate (slerped rotations, linear root)."""
    def mid(R: np.ndarray) -> np.ndarray:
        out = np.empty((2 * len(R) - 1,) + R.shape[1:])
        out[0::2], out[1::2] = R, slerp_matrix(R[:-1], R[1:], 0.5)
        return out
    p = np.empty((2 * seq.num_frames - 1, 3))
    p[0::2], p[1::2] = seq.p_world_root, 0.5 * (seq.p_world_root[:-1] + seq.p_world_root[1:])
    return PosedSequence(mid(seq.R_world_root), p, mid(seq.local_rots), 2 * seq.fps)


CMU = ("cmu", _cmu_layout, UNITS["cmu"], "zyx", "zyx", 2)  # 60 Hz, the ASF unit
MIXAMO = ("mixamo", _mixamo_layout, 0.01, "zxy", "zxy", 1)  # 30 Hz, cm


def _write(tmp: Path, spec: tuple, walk: Walk) -> tuple[Path, PosedSequence]:
    name, layout, unit, root_order, order, up = spec
    seq = upsample2(walk.seq) if up == 2 else walk.seq
    path = write_rig_bvh(tmp / f"{name}_walk.bvh", layout(), seq, walk.target, unit,
                         root_order, order, seq.fps)
    return path, seq


@needs_data
@pytest.mark.parametrize("spec", [CMU, MIXAMO], ids=["cmu", "mixamo"])
def test_other_namings_recover_the_motion(tmp_path: Path, walk: Walk, spec: tuple) -> None:
    path, seq = _write(tmp_path, spec, walk)
    clip = read_bvh(path)
    rig = detect_rig(clip.skeleton, rigs_from_args(None))
    assert rig.name == spec[0]
    src = rig.resolve(clip.skeleton)
    assert abs(src.scale - spec[2]) < 1e-12  # the CMU unit is detected (unit: auto)
    # On the body the motion was written from, retargeting gives that motion back.
    r = Retargeter(walk.target, src).retarget(clip)
    assert abs(r.fps - seq.fps) < 1e-3
    rel = np.swapaxes(r.local_rots[:, :21], -1, -2) @ seq.local_rots[:, :21]
    ang = np.linalg.norm(so3_matrix_log(rel), axis=-1)
    assert np.degrees(ang).max() < 0.05
    _, p = forward_kinematics(r.R_world_root, r.p_world_root, r.local_rots,
                              walk.target.t_parent_joint)
    _, p0 = forward_kinematics(seq.R_world_root, seq.p_world_root, seq.local_rots,
                               walk.target.t_parent_joint)
    assert np.abs(p[:, :22] - p0[:, :22]).max() < 1e-4


@needs_data
@pytest.mark.parametrize("spec", [CMU, MIXAMO], ids=["cmu", "mixamo"])
def test_cpf_from_bvh_other_namings(tmp_path: Path, model: BodyModel, walk: Walk,
                                    spec: tuple) -> None:
    path, seq = _write(tmp_path, spec, walk)
    out, info = cpf_from_bvh(str(path), model)
    assert set(out) == CONTRACT_KEYS and info["rig"] == spec[0]
    assert info["retarget_error_m"] < 0.01
    n = len(downsample_indices(seq.num_frames, seq.fps))
    assert out["Ts_world_cpf"].shape == (n, 7) and out["joints_world"].shape == (n, 52, 3)
    assert np.all(np.abs(np.diff(out["timestamps_ns"]) - 1e9 / 30) < 100)  # 30 Hz (resampled)
    # Feet on the floor: planted toes ~1 cm above floor_z (the walk's floor is z = 0).
    joints = out["joints_world"]
    toe = joints[:, [10, 11]].reshape(-1, 3)
    planted = joint_speeds(joints[:, [10, 11]]).ravel() < 0.005
    assert planted.mean() > 0.2
    assert abs(np.median(toe[planted, 2] - out["floor_z"]) - 0.01) < 0.01
    assert abs(float(out["floor_z"])) < 0.02
    cpf_h = out["Ts_world_cpf"][:, 6] - out["floor_z"]
    assert 1.4 < cpf_h.min() and cpf_h.max() < 1.9
    # The fitted body is not the writer's (limb lengths only), the motion is: pelvis path.
    idx = downsample_indices(seq.num_frames, seq.fps)
    _, p0 = forward_kinematics(seq.R_world_root, seq.p_world_root, seq.local_rots,
                               walk.target.t_parent_joint)
    assert np.abs(joints[:, 0, :2] - p0[idx, 0, :2]).max() < 0.03


# -- frame rates under 30 Hz -------------------------------------------------------------------
def _slow_walk(tmp: Path, fps: float) -> Path:
    """
    The real Bandai walk (30 Hz) as a BVH at `fps`, in its own hierarchy and channels.

    Every k-th frame where 30 / fps is a whole k (exact), else its poses at times j / fps,
    each joint slerped (positions linear) between the two nearest frames.
    """
    clip = read_bvh(WALK)
    step = clip.fps / fps
    if abs(step - round(step)) < 1e-6:
        motion = clip.motion[::int(round(step))]
    else:
        rots, trans = clip.local_transforms()
        t = np.arange(int((clip.num_frames - 1) / step) + 1) * step
        i = np.minimum(np.floor(t).astype(int), clip.num_frames - 2)
        a = t - i
        R = slerp_matrix(rots[i], rots[i + 1], a[:, None, None])
        P = (1 - a)[:, None, None] * trans[i] + a[:, None, None] * trans[i + 1]
        cols = []
        for j, chans in enumerate(clip.skeleton.channels):
            order = "".join(c[0] for c in chans if c.endswith("rotation"))
            angles = np.degrees(matrix_to_euler(R[:, j], order))
            cols += [P[:, j, "xyz".index(c[0])] if c.endswith("position")
                     else angles[:, order.index(c[0])] for c in chans]
        motion = np.stack(cols, axis=1)
    head = gzip.open(WALK, "rt").read().split("MOTION")[0]
    rows = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in motion)
    path = tmp / f"walk_{fps:g}hz.bvh"
    path.write_text(f"{head}MOTION\nFrames: {len(motion)}\nFrame Time: {1.0 / fps:.8f}\n"
                    f"{rows}\n")
    return path


@needs_data
@pytest.mark.parametrize("fps,mean_m,p99_m", [(24.0, 0.003, 0.012), (10.0, 0.010, 0.04)])
def test_slow_sources_are_interpolated_to_30hz(tmp_path: Path, model: BodyModel, fps: float,
                                               mean_m: float, p99_m: float) -> None:
    """
    The walk at 24 / 10 Hz comes back as its 30 Hz motion: slerped joints, a linear root.

    Compared with the 30 Hz original's joints, and with repeating each slow frame until the
    next (what the old index rule did); 10 Hz frames are the original's, 24 Hz ones
    interpolated from it (so both resamplings add up there). Measured: 24 Hz 1.6 mm mean
    (repeating: 25 mm), 10 Hz 5.3 mm (repeating: 49 mm).
    """
    truth, _ = cpf_from_bvh(str(WALK), model, ["bandai"])
    path = _slow_walk(tmp_path, fps)
    slow = read_bvh(path)
    out, info = cpf_from_bvh(str(path), model, ["bandai"])
    n = int((slow.num_frames - 1) * 30.0 / fps + 1e-9) + 1  # no frame past the clip's end
    assert abs(info["fps"] - fps) < 1e-3 and out["joints_world"].shape == (n, 52, 3)
    np.testing.assert_array_equal(out["timestamps_ns"],
                                  np.round(np.arange(n) * 1e9 / 30.0).astype(np.int64))
    J = truth["joints_world"][:n].astype(np.float64)
    err = np.linalg.norm(out["joints_world"] - J, axis=-1)
    r, target, _ = ClipProcessor(model, [load_rig("bandai")]).retargeted(slow)
    _, p = forward_kinematics(r.R_world_root, r.p_world_root, r.local_rots,
                              target.t_parent_joint)
    held = p[np.floor(np.arange(n) * fps / 30.0 + 1e-9).astype(int)]
    rep = np.linalg.norm(held - J, axis=-1)
    assert err.mean() < mean_m and np.percentile(err, 99) < p99_m, (err.mean(), err.max())
    assert err.mean() < 0.25 * rep.mean(), (err.mean(), rep.mean())


# -- rig files --------------------------------------------------------------------------------
@pytest.mark.parametrize("text,needle", [
    ("- a\n- b\n", "a mapping"),
    ("name: x\nunit: furlong\njoints: {pelvis: H}\n", "'unit' must be one of"),
    ("name: x\njoints: {pelvis: H, left_hip: L, right_hip: R}\nbogus: 1\n", "unknown key"),
    ("name: x\njoints: {pelvis: H, left_hip: L, right_hip: R, tail: T}\n", "'tail' is not"),
    ("name: x\njoints: {pelvis: H, left_hip: L}\n", "must map right_hip"),
    ("name: x\njoints: {pelvis: H, left_hip: L, right_hip: R}\nrest_axes: {H: '+X+X+Z'}\n",
     "not a proper rotation"),
    ("name: !!python/object/apply:os.system [echo hi]\njoints: {}\n", "not valid YAML"),
])
def test_rig_file_errors(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    load_rig.cache_clear()
    with pytest.raises(ValueError, match=needle) as err:
        load_rig(str(path))
    assert str(path) in str(err.value)


@needs_data
def test_unmapped_joints_are_named(tmp_path: Path, model: BodyModel) -> None:
    bvh = gzip.decompress(WALK.read_bytes()).decode().replace("LowerLeg_L", "Shin_L")
    path = tmp_path / "renamed.bvh"
    path.write_text(bvh)
    with pytest.raises(ValueError, match=r"left_knee \(LowerLeg_L\)"):
        ClipProcessor(model, [load_rig("bandai")]).source_rig(read_bvh(path))
    with pytest.raises(ValueError, match=r"closest: 'bandai'.*left_knee.*--rig FILE"):
        ClipProcessor(model).source_rig(read_bvh(path))
    # A user's rig file naming the renamed joint maps it.
    rig = (REPO / "egoallo_ros" / "assets" / "rigs" / "bandai.yaml").read_text()
    mine = tmp_path / "mine.yaml"
    mine.write_text(rig.replace("name: bandai", "name: mine").replace(
        "left_knee: LowerLeg_L", "left_knee: Shin_L").replace(
        'LowerLeg_L: "-Y+X+Z"', 'Shin_L: "-Y+X+Z"'))
    src = ClipProcessor(model, rigs_from_args([str(mine)])).source_rig(read_bvh(path))
    assert src.name == "mine" and src.orient[4] == "Shin_L"
    assert src.rest_axes is not None and src.rest_axes["Shin_L"] == "-Y+X+Z"
    assert parse_rig({"name": "x", "joints": {"pelvis": "H", "left_hip": "L",
                                              "right_hip": "R"}}, "x").unit == "m"


# -- Bandai unchanged, rigs mixed ---------------------------------------------------------------
@needs_data
def test_prepare_bandai_unchanged_and_rigs_mixed(tmp_path: Path, model: BodyModel,
                                                 walk: Walk) -> None:
    """
    Today's Bandai training data, now through the rig map, next to a CMU-named clip.

    The reference is `prepare-data`'s output before rig maps (commit 79f61e855a1d, the walk clip,
    seed 0, one shape augmentation). It is compared to float32 rounding and the β fit's
    tolerance: the old code itself changes those last bits with torch's thread count.
    """
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    bandai = tmp_path / "a" / WALK.name  # sorts first: its shape samples' seed is unchanged
    bandai.symlink_to(WALK)
    cmu, _ = _write(tmp_path / "b", CMU, walk)
    st = prepare([str(cmu), str(bandai)], tmp_path / "mixed.h5", model, seed=0, n_shapes=1,
                 val_fraction=0.0, progress=False)
    assert st["failed_clips"] == []
    assert st["sources"]["bandai"]["clips"] == 1 and st["sources"]["cmu"]["clips"] == 1
    assert st["sources"]["cmu"]["mean_retarget_error_m"] < 0.01
    assert set(st["retarget_error_m"]) == {str(bandai), str(cmu)}
    ref = np.load(REFERENCE)
    with h5py.File(tmp_path / "mixed.h5") as f:
        names = [n.decode() for n in f["seq/name"][:]]
        assert names[:2] == list(ref["seq/name"])  # the Bandai clip sorts first
        n = int(ref["seq/length"].sum())
        for k in ("body_quats", "hand_quats"):
            np.testing.assert_allclose(f["frames"][k][:n], ref[f"frames/{k}"], atol=1e-5)
        for k in ("T_world_root", "T_world_cpf", "T_cpf_tm1_cpf_t"):
            np.testing.assert_allclose(f["frames"][k][:, :n], ref[f"frames/{k}"], atol=1e-5)
        np.testing.assert_array_equal(f["frames/contacts"][:, :n], ref["frames/contacts"])
        for k in ("length", "start", "mirrored", "split"):
            np.testing.assert_array_equal(f["seq"][k][:2], ref[f"seq/{k}"])
        np.testing.assert_allclose(f["seq/betas"][:2], ref["seq/betas"], atol=2e-3)
        np.testing.assert_allclose(f["seq/height"][:2], ref["seq/height"], atol=1e-4)
        np.testing.assert_allclose(f["seq/floor_z"][:2], ref["seq/floor_z"], atol=1e-4)
        assert [Path(c.decode()).name for c in f["seq/clip"][:2]] == [
            Path(c).name for c in ref["seq/clip"]]


# -- export -------------------------------------------------------------------------------------
@needs_data
def test_export_round_trip(tmp_path: Path, model: BodyModel) -> None:
    """A real estimate (shipped prior) -> BVH -> cpf-from-bvh --rig smpl: the same joints."""
    from egoallo_ros.diffusion.sampler import SamplerConfig
    from egoallo_ros.io.trajectory import CpfTrajectory
    from egoallo_ros.pipeline.estimate import estimate, load_default_denoiser

    head, _ = cpf_from_bvh(str(WALK), model, ["bandai"])
    traj = CpfTrajectory(head["timestamps_ns"][:49], head["Ts_world_cpf"][:49].astype(float),
                         float(head["floor_z"]))
    est = estimate(traj, load_default_denoiser(), model, 2, SamplerConfig(steps=3), 0)
    npz = tmp_path / "estimate.npz"
    data = est.to_npz_dict()
    np.savez(npz, **data)
    bvh, csv, one = tmp_path / "e.bvh", tmp_path / "e.csv", tmp_path / "one.npz"
    for fmt, out in (("bvh", bvh), ("csv", csv), ("npz", one)):
        assert main(["export", str(npz), "--format", fmt, "--out", str(out),
                     "--sample", "1"]) == 0
    assert main(["cpf-from-bvh", str(bvh), "--rig", "smpl", "--out",
                 str(tmp_path / "back.npz")]) == 0
    back = np.load(tmp_path / "back.npz")
    d = np.linalg.norm(back["joints_world"] - data["joints_world"][1], axis=-1)
    assert d.mean() < 0.003 and np.percentile(d, 99) < 0.008, (d.mean(), d.max())
    np.testing.assert_allclose(back["Ts_world_cpf"][:, 4:], data["Ts_world_cpf"][:, 4:],
                               atol=0.01)
    # CSV: one row per stamp, the estimate's joint positions and world rotations.
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)
    header = csv.read_text().splitlines()[0].split(",")
    assert header[:8] == ["timestamp_ns", "pelvis_x", "pelvis_y", "pelvis_z", "pelvis_qw",
                          "pelvis_qx", "pelvis_qy", "pelvis_qz"]
    assert len(header) == 1 + 7 * len(JOINT_NAMES) and rows.shape == (48, len(header))
    np.testing.assert_array_equal(rows[:, 0].astype(np.int64), data["timestamps_ns"])
    block = rows[:, 1:].reshape(48, 52, 7)
    np.testing.assert_allclose(block[..., :3], data["joints_world"][1], atol=2e-6)
    q_root = data["Ts_world_root"][1, :, :4]
    np.testing.assert_allclose(np.abs(np.sum(block[:, 0, 3:] * q_root, axis=-1)), 1.0,
                               atol=1e-5)
    # World rotations compose: head = root · locals along the chain (independent check).
    R_head = quat_to_matrix(block[:, 15, 3:])
    R = quat_to_matrix(q_root.astype(np.float64))
    for j in (3, 6, 9, 12, 15):
        R = R @ quat_to_matrix(data["body_quats"][1, :, j - 1].astype(np.float64))
    np.testing.assert_allclose(R_head, R, atol=1e-4)
    z = np.load(one)
    assert z["Ts_world_root"].shape == (1, 48, 7)
    np.testing.assert_array_equal(z["body_quats"][0], data["body_quats"][1])
    assert main(["export", str(npz), "--format", "bvh", "--out", str(bvh),
                 "--sample", "5"]) == 2
