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

"""Offline and streaming estimation end to end on the real body model (random tiny denoiser)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from egoallo_ros.body.model import BodyModel
from egoallo_ros.diffusion.sampler import SamplerConfig
from egoallo_ros.geometry import quat_multiply, quat_normalize, yaw_quat
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.config import TINY
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.pipeline.estimate import estimate, local_quats_of
from egoallo_ros.pipeline.stream import GapCounter, ShapeHold, StreamConfig, StreamingEstimator


@pytest.fixture(scope="module")
def body_model() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def denoiser() -> EgoDenoiser:
    torch.manual_seed(0)
    return EgoDenoiser(TINY).eval()


def _walk(n: int, hz: float = 30.0) -> CpfTrajectory:
    """A head walking along +X at 1.2 m/s, 1.6 m above a floor at z = 0.3."""
    t = np.arange(n) / hz
    yaw = torch.as_tensor(0.2 * np.sin(t), dtype=torch.float32)
    base = quat_normalize(torch.tensor([0.5, 0.5, 0.5, 0.5]))  # CPF +Z → world +X, +Y → +Z
    q = quat_multiply(yaw_quat(yaw), base.expand(n, 4)).double().numpy()
    p = np.stack((1.2 * t, 0.05 * np.sin(3 * t), 1.9 + 0.02 * np.sin(6 * t)), axis=-1)
    stamps = (1_000_000_000 + np.round(t * 1e9)).astype(np.int64)
    return CpfTrajectory(stamps, np.concatenate((q, p), axis=-1), floor_z=0.3)


def _bone_lengths(joints: np.ndarray, body_model: BodyModel) -> np.ndarray:
    parents = np.array(body_model.parent_indices) + 1  # into 52-joint indexing
    return np.linalg.norm(joints[..., 1:, :] - joints[..., parents, :], axis=-1)


def test_offline_estimate_aligns_cpf(body_model: BodyModel, denoiser: EgoDenoiser) -> None:
    traj = _walk(150)
    est = estimate(traj, denoiser, body_model, num_samples=2, sampler=SamplerConfig(steps=3))
    out = est.to_npz_dict()
    assert out["Ts_world_root"].shape == (2, 149, 7)
    assert out["body_quats"].shape == (2, 149, 21, 4)
    assert out["left_hand_quats"].shape == (2, 149, 15, 4)
    assert out["joints_world"].shape == (2, 149, 52, 3)
    np.testing.assert_array_equal(out["timestamps_ns"], traj.timestamps_ns[1:])
    # The posed body's CPF is the input CPF pose (Eq. 10), with the per-frame betas.
    shaped = body_model.with_shape(est.state.betas)
    posed = shaped.with_pose(torch.as_tensor(est.Ts_world_root), local_quats_of(est.state))
    cpf = posed.T_world_cpf()[..., 4:].numpy()
    np.testing.assert_allclose(cpf, np.broadcast_to(traj.T_world_cpf[1:, 4:], cpf.shape),
                               atol=1e-4)


@pytest.mark.parametrize("weight", [-1.0, math.inf, math.nan])
def test_stream_config_rejects_a_live_skate_weight_it_cannot_use(weight: float) -> None:
    """A negative, infinite or NaN live skating weight is refused, naming the setting."""
    with pytest.raises(ValueError, match="live_skate_weight"):
        StreamConfig(live_skate_weight=weight)


def test_first_window_waits_then_hops(body_model: BodyModel, denoiser: EgoDenoiser) -> None:
    """A fresh stream's first window comes at `first_window` frames, later ones every hop."""
    assert StreamConfig(hop=16).startup_frames == 16  # 0: one hop
    assert StreamConfig(window=32, hop=8, first_window=100).startup_frames == 32
    with pytest.raises(ValueError, match="first_window"):
        StreamConfig(first_window=-1)
    traj = _walk(50)
    stream = StreamingEstimator(denoiser, body_model,
                                StreamConfig(window=32, hop=8, steps=2, first_window=20))
    stream.set_floor_z(traj.floor_z)
    windows = [len(out) for stamp, pose in zip(traj.timestamps_ns, traj.T_world_cpf)
               if (out := stream.feed(int(stamp), pose))]
    assert windows == [20, 8, 8, 8] and len(stream.flush()) == 49 - 44
    stream.reset()  # a reset starts a fresh stream: the first window waits again
    later = traj.timestamps_ns[-1] + 10_000_000_000
    outs = [len(stream.feed(int(later + k * 33_333_333), traj.T_world_cpf[k])) for k in range(21)]
    assert outs == [0] * 20 + [20]


def test_streaming_emits_every_frame_once(body_model: BodyModel, denoiser: EgoDenoiser) -> None:
    traj = _walk(80)
    stream = StreamingEstimator(denoiser, body_model, StreamConfig(window=32, hop=8, steps=2))
    stream.set_floor_z(traj.floor_z)
    emitted, windows = [], []
    for stamp, pose in zip(traj.timestamps_ns, traj.T_world_cpf):
        frames = stream.feed(int(stamp), pose)
        emitted.extend(frames)
        windows += [len(frames)] if frames else []
    # Whole hops while poses arrive, then the 79 - 72 frames short of a hop when flushed.
    assert windows == [8] * 9
    rest = stream.flush()
    assert len(rest) == 7 and stream.last_window is not None and stream.last_window.frames == 7
    assert stream.flush() == []
    emitted += rest
    stamps = [f.timestamp_ns for f in emitted]
    assert stamps == list(traj.timestamps_ns[1:])
    joints = np.stack([f.joints_world for f in emitted])
    lengths = _bone_lengths(joints, body_model)
    # One held shape for the stream: every frame has its β and its bones (float32 FK).
    betas = np.stack([f.betas for f in emitted])
    np.testing.assert_array_equal(betas, np.broadcast_to(betas[0], betas.shape))
    rest = body_model.with_shape(torch.as_tensor(betas[0], dtype=torch.float32))
    want = rest.t_parent_joint.norm(dim=-1).double().numpy()
    np.testing.assert_allclose(lengths, np.broadcast_to(want, lengths.shape), atol=1e-4)
    with pytest.raises(ValueError, match="does not follow"):
        stream.feed(int(traj.timestamps_ns[-1]), traj.T_world_cpf[-1])


def test_shape_hold_keeps_one_body_until_it_really_changes(body_model: BodyModel) -> None:
    """Noisy windows of one wearer keep the first shape; a lasting other wearer re-shapes it."""
    rng = np.random.default_rng(0)
    hold = ShapeHold(body_model, tolerance_m=0.03, horizon=48)
    small, tall = np.zeros(16), np.zeros(16)
    small[0], tall[0] = -1.5, 1.5

    def window(mean: np.ndarray) -> np.ndarray:
        return mean + 0.3 * rng.standard_normal((16, 16))  # 16 frames' sampled β

    assert hold.update(window(small)) and hold.betas is not None  # the first window holds
    first = hold.betas.copy()
    assert not any(hold.update(window(small)) for _ in range(30))
    np.testing.assert_array_equal(hold.betas, first)
    changed = [hold.update(window(tall)) for _ in range(30)]
    # A new wearer 3 β₀ taller: re-shaped once (twice if the evidence was still mixed), never
    # before the windows of one horizon (48 frames) differ, never again once held.
    height = [hold.size(b)[-1] for b in (small, tall)]
    assert height[1] - height[0] > 0.1
    assert 1 <= hold.changes == sum(changed) <= 2 and not any(changed[:2])
    assert not any(changed[10:])
    assert np.max(np.abs(hold.size(hold.betas) - hold.size(tall))) < 0.03
    with pytest.raises(ValueError):
        ShapeHold(body_model, tolerance_m=0.0, horizon=10)


def test_streaming_post_guidance_reduces_skating(body_model: BodyModel,
                                                 denoiser: EgoDenoiser) -> None:
    """Guidance in the stream runs on each window and keeps the frames aligned to the head."""
    from egoallo_ros.pipeline.metrics import foot_skate

    traj = _walk(40)
    runs = {}
    for mode in ("off", "post"):
        stream = StreamingEstimator(denoiser, body_model,
                                    StreamConfig(window=40, hop=39, steps=2, guidance=mode))
        stream.set_floor_z(traj.floor_z)
        runs[mode] = [f for stamp, pose in zip(traj.timestamps_ns, traj.T_world_cpf)
                      for f in stream.feed(int(stamp), pose)]  # one window: 39 = hop frames
    for frames in runs.values():
        head = np.stack([f.T_world_cpf[4:] for f in frames])
        np.testing.assert_allclose(head, traj.T_world_cpf[1:, 4:], atol=1e-5)
    joints = {m: np.stack([f.joints_world for f in frames]) for m, frames in runs.items()}
    assert not np.allclose(joints["off"], joints["post"])
    assert foot_skate(joints["post"]) <= foot_skate(joints["off"]) + 1e-6
    with pytest.raises(ValueError, match="guidance"):
        StreamConfig(guidance="sometimes")


def test_streaming_hand_observations_pull_the_wrist(body_model: BodyModel,
                                                    denoiser: EgoDenoiser) -> None:
    """Image-frame wrist observations (every third frame) move the stream's wrist onto them."""
    from egoallo_ros.body.joints import LEFT_WRIST
    from egoallo_ros.geometry.numpy_se3 import se3_compose, se3_inverse
    from egoallo_ros.hands.observations import TimedHand

    traj = _walk(49)
    # The real Aria extrinsics (device ← CPF, device ← RGB camera) of the demo recording.
    T_device_cpf = np.array([0.6634, 0.2097, -0.2447, 0.6753, 0.0050, -0.0491, -0.0492])
    T_device_camera = np.array([0.9433, 0.3278, 0.0384, 0.0337, -0.0046, -0.0117, -0.0049])
    T_device_cpf[:4] /= np.linalg.norm(T_device_cpf[:4])
    T_device_camera[:4] /= np.linalg.norm(T_device_camera[:4])
    T_camera_cpf = se3_compose(se3_inverse(T_device_camera), T_device_cpf)

    def run(hands: list[TimedHand]) -> tuple[list, StreamingEstimator]:
        stream = StreamingEstimator(denoiser, body_model, StreamConfig(
            window=48, hop=48, steps=2, guidance="post", hand_mode="hamer_wrist"))
        stream.set_floor_z(traj.floor_z)
        stream.set_T_camera_cpf(T_camera_cpf)
        for h in hands:
            stream.push_hand(h)
        frames = [f for stamp, pose in zip(traj.timestamps_ns, traj.T_world_cpf)
                  for f in stream.feed(int(stamp), pose)]  # one window: 48 = hop frames
        return frames, stream

    before, _ = run([])
    observed = list(range(0, 48, 3))
    targets, hands = {}, []
    for k in observed:
        T_world_wrist = before[k].Ts_world_joint[LEFT_WRIST].copy()
        T_world_wrist[6] += 0.25  # the hand raised by 25 cm
        targets[k] = T_world_wrist[4:]
        T_camera_wrist = se3_compose(T_camera_cpf, se3_compose(
            se3_inverse(before[k].T_world_cpf), T_world_wrist))
        hands.append(TimedHand(int(traj.timestamps_ns[k + 1]), "left", T_camera_wrist,
                               before[k].local_quats[21:36], np.zeros((21, 3)), 1.0))
    after, stream = run(hands)
    assert stream.last_window is not None and stream.last_window.hand_frames == len(observed)

    def error(frames: list) -> float:
        return float(np.mean([np.linalg.norm(frames[k].Ts_world_joint[LEFT_WRIST, 4:]
                                             - targets[k]) for k in observed]))

    # The priors (rotation, smoothness) pull back, so the 25 cm are not all made up.
    assert error(before) > 0.2
    assert error(after) < 0.4 * error(before)
    head = np.stack([f.T_world_cpf[4:] for f in after])
    np.testing.assert_allclose(head, traj.T_world_cpf[1:, 4:], atol=1e-5)
    with pytest.raises(ValueError, match="hand_quats"):
        stream.push_hand(TimedHand(0, "left", T_camera_cpf, np.zeros((14, 4)),
                                   np.zeros((21, 3)), 1.0))
    with pytest.raises(ValueError, match="hand_mode"):
        StreamConfig(hand_mode="no_hands")


def test_gap_counter_counts_missing_poses_at_any_rate() -> None:
    """Gaps beyond 1.5 periods (measured or known) are missing poses; breaks, jitter are not."""
    for step in (1_000_000, 33_333_333):  # 1 kHz device poses, a 30 Hz VIO
        for period in (None, float(step)):
            gaps = GapCounter(max_step_ns=500_000_000, period_ns=period)
            rng = np.random.default_rng(0)
            t = 0
            for k in range(400):
                t += int(step * rng.uniform(0.9, 1.1))  # clock jitter: no loss
                if k == 100:
                    t += 3 * step  # 3 poses lost
                if k == 200:
                    t += step  # 1 pose lost
                gaps.add(t)
            assert (gaps.gaps, gaps.missing) == (2, 4), (step, period)
            gaps.add(t + 10**9)  # beyond max_step_ns: a stream break, not a loss
            assert (gaps.gaps, gaps.missing) == (2, 4)
            # A clock stepped back: steps are taken from the new stamps at once, no loss.
            t -= 5 * 10**8
            for _ in range(5):
                t += step
                gaps.add(t)
            assert (gaps.gaps, gaps.missing) == (2, 4)
