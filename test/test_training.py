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

"""Training loop (schedule, EMA, init and resume) and the evaluation's constant-body baseline."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest
import torch

from egoallo_ros.body.model import BodyModel, T_world_root_from_cpf
from egoallo_ros.cli.main import main
from egoallo_ros.diffusion.loss import (diffusion_loss, end_frame_weights, LossConfig,
                                        noise_level_weights)
from egoallo_ros.diffusion.schedule import NoiseSchedule
from egoallo_ros.geometry import (matrix_to_quat, quat_multiply, quat_to_matrix, se3_apply,
                                  se3_compose, se3_inverse)
from egoallo_ros.model.checkpoint import load_denoiser, resolve_checkpoint_dir, save_checkpoint
from egoallo_ros.model.config import TINY
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.state import DenoiseState
from egoallo_ros.motion.dataset import prepare, TrainingSet
from egoallo_ros.pipeline.baseline import constant_body, load_mean_pose, mean_pose_in_cpf_yaw
from egoallo_ros.pipeline.evaluate import (deterministic_slices, EvalConfig, evaluate_on_set,
                                           score_windows)
from egoallo_ros.pipeline.metrics import mpjpe_mm
from egoallo_ros.train import (arrays_to_batch, EMA_DIR, lr_at, train, TrainConfig,
                               WeightAverage)

BANDAI = Path(__file__).resolve().parents[2] / "shared" / "data" / "motion" / "bandai"
CLIPS = [BANDAI / "dataset-1" / "dataset-1_walk_normal_001.bvh.gz",
         BANDAI / "dataset-1" / "dataset-1_bow_active_001.bvh.gz",
         BANDAI / "dataset-2" / "dataset-2_wave-left-hand_normal_001.bvh.gz"]
needs_data = pytest.mark.skipif(not CLIPS[0].exists(), reason="shared Bandai data not present")


@pytest.fixture(scope="module")
def body_model() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory, body_model: BodyModel) -> Path:
    out = tmp_path_factory.mktemp("data") / "train.h5"
    prepare([str(p) for p in CLIPS], out, body_model, seed=3, n_shapes=1, val_fraction=0.34,
            progress=False)
    return out


def test_lr_schedules() -> None:
    const = TrainConfig(learning_rate=1e-3, warmup_steps=10, max_steps=110)
    assert lr_at(0, const) == pytest.approx(1e-4)
    assert lr_at(50, const) == lr_at(109, const) == pytest.approx(1e-3)
    cos = TrainConfig(learning_rate=1e-3, warmup_steps=10, max_steps=1110, lr_schedule="cosine",
                      min_lr_ratio=0.1, schedule_origin=1000)
    assert lr_at(1000, cos) == pytest.approx(1e-4)  # warm-up again from the origin
    assert lr_at(1009, cos) == pytest.approx(1e-3)
    half_way = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 2))
    assert lr_at(1060, cos) == pytest.approx(1e-3 * half_way)
    assert lr_at(1110, cos) == pytest.approx(1e-4) == lr_at(5000, cos)
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_weight_average_is_an_exponential_moving_average() -> None:
    torch.manual_seed(0)
    model = EgoDenoiser(TINY)
    first = {k: v.clone() for k, v in model.state_dict().items()}
    ema = WeightAverage(model, decay=0.9)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    ema.update(model)
    name = "latent_from_cond.weight"
    torch.testing.assert_close(ema.shadow[name], first[name] + 0.1)
    averaged = ema.copy_to(model)
    torch.testing.assert_close(averaged.state_dict()[name], first[name] + 0.1)


@needs_data
def test_train_init_ema_and_resume(tmp_path: Path, data: Path) -> None:
    init_dir = tmp_path / "init"
    first = TrainConfig(batch_size=2, subseq_len=32, max_steps=3, warmup_steps=1, val_every=3,
                        val_windows=2)
    train(data, init_dir, TINY, first)
    assert resolve_checkpoint_dir(init_dir).name == "checkpoints_3"
    config = TrainConfig(batch_size=2, subseq_len=32, max_steps=7, warmup_steps=2,
                         lr_schedule="cosine", schedule_origin=3, ema_decay=0.5,
                         checkpoint_every=2, keep_checkpoints=0, val_every=100, log_every=1,
                         time_warp=0.2, dropout=0.1)
    run = tmp_path / "run"
    train(data, run, TINY, config, init=init_dir)
    steps = sorted(int(p.name.split("_")[-1]) for p in run.glob("checkpoints_*"))
    assert steps == [4, 6, 7]  # counted on from the init's step; keep=0 keeps them all
    assert sorted(int(p.name.split("_")[-1]) for p in (run / EMA_DIR).glob("checkpoints_*")) \
        == steps
    raw, avg = load_denoiser(run), load_denoiser(run / EMA_DIR)
    assert raw.config == TINY  # trained with dropout 0.1; the weights' config is kept
    assert not torch.equal(raw.state_dict()["latent_from_cond.weight"],
                           avg.state_dict()["latent_from_cond.weight"])
    with open(run / "trainlog.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [4, 5, 6, 7]
    assert float(rows[0]["lr"]) == pytest.approx(lr_at(4, config), rel=1e-2)
    # Resuming goes on from step 7 with the saved EMA, not a fresh one.
    train(data, run, TINY, dataclasses.replace(config, max_steps=8))
    assert resolve_checkpoint_dir(run).name == "checkpoints_8"
    assert resolve_checkpoint_dir(run / EMA_DIR).name == "checkpoints_8"


class _Oracle(torch.nn.Module):
    """A stand-in denoiser that answers a fixed x̂₀, to check what the loss makes of it."""

    def __init__(self, x_0_hat: torch.Tensor) -> None:
        super().__init__()
        self.config, self.x_0_hat = TINY, x_0_hat

    def forward(self, *args: object, **kwargs: object) -> torch.Tensor:
        return self.x_0_hat


@needs_data
def test_joint_position_loss_term(data: Path, body_model: BodyModel) -> None:
    batch = arrays_to_batch(TrainingSet(data, split="train").sample_batch(
        np.random.default_rng(0), 2, 16))
    schedule = NoiseSchedule.cosine(TINY.max_t)
    config = LossConfig(joints=1.0)
    with pytest.raises(ValueError, match="body model"):
        diffusion_loss(_Oracle(batch.x_0), schedule, batch, config)
    _, terms = diffusion_loss(_Oracle(batch.x_0), schedule, batch, config, body_model=body_model)
    assert terms["joints"].item() == pytest.approx(0.0, abs=1e-12)
    assert "joints" not in diffusion_loss(_Oracle(batch.x_0), schedule, batch)[1]
    # Bend the spine (joint 3) by 0.3 rad about x: the term is the noise-weighted mean squared
    # displacement of the 22 points in the CPF frame, re-computed here by quaternion FK.
    state = DenoiseState.unpack(batch.x_0)
    bend = torch.tensor([math.cos(0.15), math.sin(0.15), 0.0, 0.0])
    quats = matrix_to_quat(state.body_rotmats)
    bent_quats = quats.clone()
    bent_quats[..., 2, :] = quat_multiply(quats[..., 2, :], bend)
    bent = dataclasses.replace(state, body_rotmats=quat_to_matrix(bent_quats))
    gen = torch.Generator().manual_seed(5)
    _, terms = diffusion_loss(_Oracle(bent.pack()), schedule, batch, config, generator=gen,
                              body_model=body_model)

    def in_cpf(q: torch.Tensor) -> torch.Tensor:
        shaped = body_model.with_shape(state.betas[:, :1])
        T_world_cpf = batch.T_world_cpf
        posed = shaped.with_pose_decomposed(T_world_root_from_cpf(shaped, q, T_world_cpf), q)
        return se3_apply(se3_inverse(T_world_cpf)[..., None, :], posed.joints_world()[..., :22, :])

    sq = ((in_cpf(bent_quats) - in_cpf(quats)) ** 2).mean((-1, -2))  # (B, T)
    t = torch.randint(1, schedule.max_t + 1, (2,), generator=torch.Generator().manual_seed(5))
    w_t = noise_level_weights(schedule)[t]
    mask = batch.mask.float()
    expected = (w_t * (mask * sq).sum(-1)).sum() / mask.sum()
    assert terms["joints"].item() == pytest.approx(expected.item(), rel=1e-3)
    assert sq.mean() > 1e-4  # the bend moved the points (mm scale at least)


@needs_data
def test_noise_level_weightings(data: Path) -> None:
    """Uniform: every noise level at the reference's 0.01; reference: ε-emulating w_t."""
    batch = arrays_to_batch(TrainingSet(data, split="train").sample_batch(
        np.random.default_rng(1), 4, 16))
    schedule = NoiseSchedule.cosine(TINY.max_t)
    state = DenoiseState.unpack(batch.x_0)
    delta = 0.1  # every rotation-matrix entry off by δ: the squared error is δ² everywhere
    off = dataclasses.replace(state, body_rotmats=state.body_rotmats + delta).pack()
    mask = batch.mask.float()
    # A seed whose batch draws a level near t = 1 (most levels weigh 0.01 in both weightings).
    seed = next(s for s in range(10_000) if noise_level_weights(schedule)[torch.randint(
        1, schedule.max_t + 1, (4,), generator=torch.Generator().manual_seed(s))].max() > 0.1)
    t = torch.randint(1, schedule.max_t + 1, (4,), generator=torch.Generator().manual_seed(seed))
    w_t = noise_level_weights(schedule)[t]
    for weighting, expected in (
            ("uniform", 0.01 * delta ** 2),
            ("reference", float((w_t * mask.sum(-1)).sum() / mask.sum()) * delta ** 2)):
        _, terms = diffusion_loss(_Oracle(off), schedule, batch,
                                  LossConfig(noise_weighting=weighting),
                                  generator=torch.Generator().manual_seed(seed))
        assert terms["body_rotmats"].item() == pytest.approx(expected, rel=1e-4), weighting
    with pytest.raises(ValueError, match="noise_weighting"):
        LossConfig(noise_weighting="min_snr")
    with pytest.raises(ValueError, match="noise_weighting"):
        TrainConfig(noise_weighting="min_snr")


def test_end_frame_weighting(data: Path) -> None:
    """The K newest valid frames weigh E times the rest, counted from each window's last."""
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2])
    assert end_frame_weights(mask, 2, 3.0).tolist() == [[1, 1, 1, 1, 3, 3], [1, 1, 3, 3, 0, 0]]
    assert end_frame_weights(mask, 0, 3.0).tolist() == mask.float().tolist()
    T, K, E = 16, 4, 5.0
    batch = arrays_to_batch(TrainingSet(data, split="train").sample_batch(
        np.random.default_rng(2), 3, T))
    assert bool(batch.mask.all())
    schedule = NoiseSchedule.cosine(TINY.max_t)
    state = DenoiseState.unpack(batch.x_0)
    delta = 0.1  # only the K newest frames' rotations are off, by δ in every entry
    bent = state.body_rotmats.clone()
    bent[:, T - K:] += delta
    off = dataclasses.replace(state, body_rotmats=bent).pack()
    for config, share in ((LossConfig(noise_weighting="uniform"), K / T),
                          (LossConfig(noise_weighting="uniform", end_frames=K, end_weight=E),
                           E * K / (T - K + E * K))):
        _, terms = diffusion_loss(_Oracle(off), schedule, batch, config,
                                  generator=torch.Generator().manual_seed(0))
        assert terms["body_rotmats"].item() == pytest.approx(0.01 * delta ** 2 * share, rel=1e-4)
    with pytest.raises(ValueError, match="end_weight"):
        TrainConfig(end_frames=4, end_weight=0.0)
    with pytest.raises(ValueError, match="end_frames"):
        LossConfig(end_frames=-1)


@needs_data
def test_time_warped_windows_replay_the_source_at_another_speed(data: Path) -> None:
    """Speed 1 gives the stored window; speed ½ puts the slerp/lerp midpoints between frames.

    The midpoints are re-computed independently (normalized quaternion sums, mean positions);
    the relative CPF motion must be that of consecutive warped frames, so the conditioning
    sees the new tempo.
    """
    ts = TrainingSet(data, split="train", in_memory=True)
    seq = np.array([int(ts.indices[0])])
    var, start = np.array([0]), np.array([5])
    plain = ts.window(int(seq[0]), 0, 5, 40)
    same = ts.warped_windows(seq, var, start, np.array([1.0]), 40)
    for key in ("body_quats", "hand_quats", "T_world_cpf", "T_world_root", "contacts", "mask"):
        np.testing.assert_allclose(same[key][0], plain[key], atol=1e-6, err_msg=key)
    np.testing.assert_allclose(same["T_cpf_tm1_cpf_t"][0], plain["T_cpf_tm1_cpf_t"], atol=2e-5)

    slow = ts.warped_windows(seq, var, start, np.array([0.5]), 40)
    np.testing.assert_allclose(slow["body_quats"][0, ::2], plain["body_quats"][:20], atol=1e-6)

    def aligned_mid(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
        mid = q0 + q1
        return mid / np.linalg.norm(mid, axis=-1, keepdims=True)

    src = plain["body_quats"].astype(np.float64)
    np.testing.assert_allclose(slow["body_quats"][0, 1::2], aligned_mid(src[:20], src[1:21]),
                               atol=1e-5)
    T = plain["T_world_cpf"].astype(np.float64)
    np.testing.assert_allclose(slow["T_world_cpf"][0, 1::2, 4:], (T[:20, 4:] + T[1:21, 4:]) / 2,
                               atol=1e-5)
    warped = torch.from_numpy(slow["T_world_cpf"][0].astype(np.float64))
    rel = se3_compose(se3_inverse(warped[:-1]), warped[1:])
    rel_stored = torch.from_numpy(slow["T_cpf_tm1_cpf_t"][0, 1:].astype(np.float64))
    rel_stored = torch.where(rel_stored[:, :1] * rel[:, :1] < 0, -rel_stored, rel_stored)
    np.testing.assert_allclose(rel_stored[:, 4:], rel[:, 4:], atol=1e-5)
    np.testing.assert_allclose(rel_stored[:, :4].abs(), rel[:, :4].abs(), atol=1e-5)

    n = int(ts.sequence_lengths[0])
    fast = ts.warped_windows(seq, var, np.array([n - 30]), np.array([1.2]), 40)
    assert fast["mask"][0].sum() == 25  # frames n−30 + 1.2·k ≤ n − 1: k ≤ 24

    a = ts.sample_warped_batch(np.random.default_rng(7), 6, 32, time_warp=0.2)
    b = ts.sample_warped_batch(np.random.default_rng(7), 6, 32, time_warp=0.2)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert a["body_quats"].shape == (6, 32, 21, 4) and a["mask"].shape == (6, 32)
    np.testing.assert_allclose(np.linalg.norm(a["body_quats"], axis=-1), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="time_warp"):
        ts.sample_warped_batch(np.random.default_rng(7), 2, 32, time_warp=1.0)
    with pytest.raises(ValueError, match="in_memory"):
        TrainingSet(data, split="train").warped_windows(seq, var, start, np.array([1.0]), 8)
    with pytest.raises(ValueError, match="time_warp"):
        TrainConfig(time_warp=-0.1)
    with pytest.raises(ValueError, match="dropout"):
        TrainConfig(dropout=1.0)


@needs_data
def test_constant_body_baseline(tmp_path: Path, data: Path, body_model: BodyModel) -> None:
    mean_pose = mean_pose_in_cpf_yaw(data, body_model, windows=8, length=32)
    assert mean_pose.shape == (52, 3)
    assert -1.0 < mean_pose[0, 2] < -0.4  # the pelvis hangs well below the eyes
    assert mean_pose[7, 2] < mean_pose[4, 2] < mean_pose[0, 2]  # ankle below knee below pelvis
    # Independent placement: rotate by the CPF's heading (forward = its +Z axis) and shift.
    psi, p = 0.7, np.array([1.0, -2.0, 1.6])
    fwd = np.array([np.cos(psi), np.sin(psi), -0.3])
    fwd /= np.linalg.norm(fwd)
    left = np.cross([0.0, 0.0, 1.0], fwd)
    left /= np.linalg.norm(left)
    R = np.stack((left, np.cross(fwd, left), fwd), axis=1)  # columns x, y, z of the CPF
    w = (1 + np.trace(R)) ** 0.5 / 2
    q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                  (R[1, 0] - R[0, 1]) / (4 * w)])
    placed = constant_body(mean_pose, np.concatenate((q, p))[None])[0]
    Rz = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
    np.testing.assert_allclose(placed, mean_pose @ Rz.T + p, atol=1e-6)
    # The shipped pose file is the same kind of pose.
    shipped = load_mean_pose()
    assert shipped.shape == (52, 3) and shipped[7, 2] < shipped[0, 2] < 0
    bad = tmp_path / "bad.json"
    bad.write_text('{"joints": [[0, 0]]}')
    with pytest.raises(ValueError, match="expected 52 finite"):
        load_mean_pose(bad)


@needs_data
def test_evaluate_on_set_reports_the_baseline(data: Path, body_model: BodyModel) -> None:
    torch.manual_seed(0)
    denoiser = EgoDenoiser(TINY).eval()
    mean_pose = mean_pose_in_cpf_yaw(data, body_model, windows=8, length=32)
    cfg = EvalConfig(length=32, max_windows=2, steps=3, samples=2)
    result = evaluate_on_set(denoiser, body_model, data, "val", cfg, guidance_post=False,
                             mean_pose=mean_pose)
    assert result["windows"] == 2 and result["samples"] == 2
    for key in ("mpjpe_legs_mm", "mean_of_samples/mpjpe_mm", "baseline/mpjpe_arms_mm",
                "gt_foot_skate"):
        assert np.isfinite(result[key]), key
    assert result["ratio/mpjpe_mm"] == pytest.approx(
        result["mpjpe_mm"] / result["baseline/mpjpe_mm"])
    # The same windows one by one (what a paired comparison of two models uses).
    rows = score_windows(denoiser, body_model, data, "val", cfg, guidance_post=False,
                         mean_pose=mean_pose)
    assert len(rows) == 2
    assert np.mean([r["mpjpe_mm"] for r in rows]) == pytest.approx(result["mpjpe_mm"])
    # The baseline recomputed here on the first window's frames.
    ts = TrainingSet(data, "val")
    w = ts.window(int(ts.indices[0]), 0, 0, 33)
    gt = body_model.with_shape(torch.as_tensor(w["betas"])[None]).with_pose(
        torch.as_tensor(w["T_world_root"][1:]),
        torch.cat((torch.as_tensor(w["body_quats"][1:]), torch.as_tensor(w["hand_quats"][1:])),
                  dim=-2)).joints_world().numpy()
    single = evaluate_on_set(denoiser, body_model, data, "val",
                             EvalConfig(length=32, max_windows=1, steps=3),
                             guidance_post=False, mean_pose=mean_pose)
    assert single["baseline/mpjpe_mm"] == pytest.approx(
        mpjpe_mm(constant_body(mean_pose, w["T_world_cpf"][1:]), gt), rel=1e-5)
    name = ts.names[int(ts.indices[0])]
    mirrored = evaluate_on_set(denoiser, body_model, data, "val",
                               EvalConfig(length=32, max_windows=4, steps=3, only="_mirror"),
                               guidance_post=False, mean_pose=mean_pose)
    assert mirrored["windows"] == 4 and not name.endswith("_mirror")
    assert mirrored["baseline/mpjpe_mm"] != pytest.approx(single["baseline/mpjpe_mm"])
    with pytest.raises(ValueError, match="whose name contains 'no-such-motion'"):
        evaluate_on_set(denoiser, body_model, data, "val",
                        EvalConfig(length=32, max_windows=1, only="no-such-motion"),
                        mean_pose=mean_pose)


@needs_data
def test_compare_pairs_two_models_on_the_same_windows(tmp_path: Path, data: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    # Two tiny models, two sampler seeds each, through the real `evaluate-set` and `compare`.
    runs: dict[str, list[str]] = {"a": [], "b": []}
    for torch_seed, name in ((0, "a"), (1, "b")):
        torch.manual_seed(torch_seed)
        ckpt = save_checkpoint(tmp_path / name, 1, EgoDenoiser(TINY))
        for seed in (0, 1):
            out = tmp_path / f"{name}_s{seed}.json"
            assert main(["evaluate-set", "--data", str(data), "--checkpoint", str(ckpt),
                         "--lengths", "32", "--windows", "3", "--steps", "2", "--guidance",
                         "off", "--seed", str(seed), "--out", str(out)]) == 0
            runs[name].append(str(out))
    capsys.readouterr()
    assert main(["compare", "--length", "32", "--a", *runs["a"], "--b", *runs["b"]]) == 0
    result = json.loads(capsys.readouterr().out)

    def per_window(paths: list[str]) -> np.ndarray:
        return np.mean([json.loads(Path(p).read_text())["32"]["per_window_mpjpe_mm"]
                        for p in paths], axis=0)

    d = per_window(runs["a"]) - per_window(runs["b"])
    assert result["windows"] == 3 and result["a_better_windows"] == int((d < 0).sum())
    assert result["a_minus_b_mm"] == pytest.approx(d.mean())
    assert result["a_minus_b_sem_mm"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
    assert result["a_beats_b_by_2_se"] == (-d.mean() > 2 * d.std(ddof=1) / np.sqrt(3))
    # Other windows (here: another first window, seen by its baseline error) are refused.
    other = json.loads(Path(runs["a"][0]).read_text())
    other["32"]["per_window_baseline_mpjpe_mm"][0] += 1.0
    (tmp_path / "other.json").write_text(json.dumps(other))
    assert main(["compare", "--length", "32", "--a", str(tmp_path / "other.json"),
                 "--b", runs["b"][0]]) == 2
    assert "not scored on the same windows" in capsys.readouterr().err


@needs_data
def test_stream_accuracy_scores_streams_beside_offline(data: Path,
                                                       body_model: BodyModel) -> None:
    # tools/stream_accuracy.py's scorer on two val slices with a tiny model; the mocap's
    # acceleration re-computed here from the stored windows.
    from egoallo_ros.bench.latency import accuracy_on_val, LatencyVariant
    from egoallo_ros.pipeline.baseline import window_joints
    from egoallo_ros.pipeline.stream import LOW_LATENCY

    torch.manual_seed(0)
    variants = (LatencyVariant("low_latency", LOW_LATENCY),
                LatencyVariant("seam0", dataclasses.replace(LOW_LATENCY, seam_decay=0.0)))
    report = accuracy_on_val(EgoDenoiser(TINY).eval(), body_model, data, variants, length=40,
                             max_windows=2)
    val = TrainingSet(data, split="val")
    expected = []
    for (j, start), row in zip(deterministic_slices(val.sequence_lengths, 40, 2),
                               report["clips"]):
        seq = int(val.indices[j])
        assert row["clip"] == f"{val.names[seq]}@{start}"
        p = window_joints(body_model, val.window(seq, 0, start, 41), slice(1, None))[:, :22]
        expected.append(np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=-1).mean() * 1000)
        assert row["mocap_acceleration_mm"] == pytest.approx(expected[-1], rel=1e-5)
        for name in ("offline_30", "offline_30_post", "low_latency", "seam0"):
            assert np.isfinite(row[name]["acceleration_mm"]) and row[name]["mpjpe_mm"] > 0
    assert len(report["clips"]) == 2
    assert report["mocap_acceleration_mm"] == pytest.approx(np.mean(expected), rel=1e-5)
    assert report["mpjpe_vs_offline_30"]["offline_30"] == 0.0


def test_plan_steps_sizes_a_cycle_from_the_probe(tmp_path: Path) -> None:
    # The training scripts' planner: 90 % of the budget at the probe's pace after its first row.
    log = tmp_path / "trainlog.csv"
    log.write_text("step,loss,elapsed_s\n10,1,20.0\n20,1,23.0\n30,1,26.0\n")
    tool = Path(__file__).resolve().parents[1] / "tools" / "plan_steps.py"
    run = [sys.executable, str(tool), str(log)]
    assert subprocess.run(run + ["10"], capture_output=True, text=True,
                          check=True).stdout.strip() == str(int(0.9 * 600 / 0.3))
    assert subprocess.run(run + ["0.1"], capture_output=True, text=True,
                          check=True).stdout.strip() == "100"  # the floor
    log.write_text("step,loss,elapsed_s\n10,1,20.0\n")
    failed = subprocess.run(run + ["10"], capture_output=True, text=True)
    assert failed.returncode != 0 and "fewer than two logged steps" in failed.stderr


def test_soup_is_the_mean_of_the_checkpoints(tmp_path: Path) -> None:
    # tools/soup.py makes a shipping candidate: the element-wise mean, loadable like any
    # checkpoint; checkpoints of another network are refused with a one-line error.
    tool = Path(__file__).resolve().parents[1] / "tools" / "soup.py"
    models = []
    for seed, step in ((0, 100), (1, 300)):
        torch.manual_seed(seed)
        models.append(EgoDenoiser(TINY))
        save_checkpoint(tmp_path / f"run{seed}", step, models[-1])
    run = [sys.executable, str(tool), "--out", str(tmp_path / "soup"),
           str(tmp_path / "run0"), str(tmp_path / "run1" / "checkpoints_300")]
    out = subprocess.run(run, capture_output=True, text=True, check=True).stdout.strip()
    assert Path(out) == tmp_path / "soup" / "checkpoints_200"
    soup = load_denoiser(tmp_path / "soup").state_dict()
    a, b = (m.state_dict() for m in models)
    assert soup.keys() == a.keys()
    for k in a:
        torch.testing.assert_close(soup[k], (a[k] + b[k]) / 2)
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the two really differ
    other = dataclasses.replace(TINY, d_latent=TINY.d_latent * 2)
    save_checkpoint(tmp_path / "other", 100, EgoDenoiser(other))
    failed = subprocess.run(run[:2] + ["--out", str(tmp_path / "soup2"), str(tmp_path / "run0"),
                                       str(tmp_path / "other")], capture_output=True, text=True)
    assert failed.returncode == 1 and "different model configs" in failed.stderr
    assert not (tmp_path / "soup2").exists()


def test_deterministic_slices_spread_over_the_split() -> None:
    lengths = np.array([200] * 10 + [50] + [300] * 9)  # 19 long-enough sequences, one short
    few = deterministic_slices(lengths, 128, 4)
    assert [i for i, _ in few] == [0, 6, 13, 19]  # spread, first and last included
    assert all(start == 0 for _, start in few)
    many = deterministic_slices(lengths, 128, 25)  # all 19, then second slices from each
    assert [i for i, _ in many[:19]] == [i for i in range(20) if i != 10]
    assert many[19] == (0, 128 % (200 - 129))


@needs_data
def test_data_parallel_training_on_two_cpu_processes(tmp_path: Path, data: Path) -> None:
    # Two gloo processes on loopback; a time limit reaches the ranks at different moments, and
    # they must still stop at the same step (a rank left in the all-reduce would hang).
    egoallo = Path(sys.executable).with_name("egoallo")
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(egoallo), "train", "--data", str(data), "--out", str(out), "--config", "tiny",
           "--batch-size", "2", "--steps", "100000", "--ema", "0.9",
           "--val-every", "100000", "--checkpoint-every", "100000", "--minutes", "0.1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_ADDR": "127.0.0.1",
           "GLOO_SOCKET_IFNAME": "lo"}  # loopback only
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    # torchrun's own summary fills the last 2,000 characters; the failing rank's message is
    # before it (a one-off SIGABRT of rank 1 was cut off).
    assert proc.returncode == 0, proc.stderr[-8000:]
    step = int(resolve_checkpoint_dir(out).name.split("_")[-1])
    assert step > 0
    assert resolve_checkpoint_dir(out / EMA_DIR).name == f"checkpoints_{step}"
    with open(out / "trainlog.csv", newline="") as f:
        rows = list(csv.DictReader(f))  # one header, written by rank 0 only
    assert rows and all(int(r["step"]) % 10 == 0 for r in rows)
