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

"""The low-latency streaming mode (`LOW_LATENCY`) on the shipped checkpoint and the demo bag.

Structural properties only (no timing): frames at the input cadence with a fixed lag, the
input stamps, published frames that the next windows continue from unchanged, nothing left
after a flush; and the live guidance that makes it possible (`guide(..., fixed_frames=k)`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
import time
from typing import Callable

import numpy as np
import pytest
import torch

from egoallo_ros.body.model import BodyModel
from egoallo_ros.diffusion.sampler import sample, SamplerConfig
from egoallo_ros.guidance.optimizer import build_problem, guide
from egoallo_ros.guidance.params import GuidanceParams
from egoallo_ros.io.bags import read_cpf_trajectory
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import Denoiser
from egoallo_ros.model.config import DenoiserConfig
from egoallo_ros.model.state import DenoiseState
from egoallo_ros.nodes.pacer import OutputPacer
from egoallo_ros.pipeline.estimate import load_default_denoiser, pose_bodies
from egoallo_ros.pipeline.metrics import foot_skate
from egoallo_ros.pipeline.stream import FrameEstimate, LOW_LATENCY, StreamingEstimator

DEMO_BAG = Path(__file__).resolve().parents[1] / "data" / "demo" / "aria_sample.mcap"
#: Poses streamed per run: 22 windows after the preset's 32-pose start-up.
POSES = 75


@pytest.fixture(scope="module")
def body_model() -> BodyModel:
    return BodyModel.load()


@pytest.fixture(scope="module")
def denoiser() -> Denoiser:
    return load_default_denoiser()


@pytest.fixture(scope="module")
def demo() -> CpfTrajectory:
    traj = read_cpf_trajectory(DEMO_BAG)
    return CpfTrajectory(traj.timestamps_ns[:POSES], traj.T_world_cpf[:POSES], traj.floor_z)


class _Counting:
    """The real denoiser, counting its calls."""

    def __init__(self, denoiser: Denoiser) -> None:
        self.denoiser, self.n = denoiser, 0

    @property
    def config(self) -> DenoiserConfig:
        return self.denoiser.config

    def __call__(self, x_t_packed: torch.Tensor, t: torch.Tensor, T_world_cpf: torch.Tensor,
                 T_cpf_tm1_cpf_t: torch.Tensor, *,
                 project_output_rotmats: bool = False) -> torch.Tensor:
        self.n += 1
        return self.denoiser(x_t_packed, t, T_world_cpf, T_cpf_tm1_cpf_t,
                             project_output_rotmats=project_output_rotmats)


def _copy(f: FrameEstimate) -> dict[str, np.ndarray]:
    return {k: np.array(getattr(f, k)) for k in ("T_world_root", "local_quats", "joints_world")}


def test_low_latency_follows_the_input(body_model: BodyModel, denoiser: Denoiser,
                                       demo: CpfTrajectory) -> None:
    """After the start-up window ≤ 2 frames per feed at a fixed lag, input stamps, kept frames.

    The start-up window comes once `first_window` frames are buffered and emits all but the
    lookahead of them.
    """
    hop, lookahead = LOW_LATENCY.hop, LOW_LATENCY.lookahead
    first = LOW_LATENCY.startup_frames
    assert first == LOW_LATENCY.first_window < LOW_LATENCY.window  # then the buffer grows
    assert hop <= 2 and LOW_LATENCY.window + 1 < POSES
    calls = _Counting(denoiser)
    stream = StreamingEstimator(calls, body_model, LOW_LATENCY)
    stream.set_floor_z(demo.floor_z)
    pose_of = {int(s): T for s, T in zip(demo.timestamps_ns, demo.T_world_cpf)}
    frames: list[FrameEstimate] = []
    published: list[dict[str, np.ndarray]] = []
    for i, (stamp, pose) in enumerate(zip(demo.timestamps_ns, demo.T_world_cpf)):
        out = stream.feed(int(stamp), pose)
        frames += out
        published += [_copy(f) for f in out]
        if i < first:  # the start-up: nothing until `first` frames are buffered, then those
            assert not out
            continue
        assert len(out) == first - lookahead if i == first else len(out) <= 2
        # Pose i completes frame i (N + 1 poses give N frames); only the `lookahead` newest
        # and those short of a hop wait.
        assert i - len(frames) <= lookahead + hop - 1
        for f in out:
            # Each frame is aligned to the CPF pose of its own stamp.
            np.testing.assert_allclose(f.T_world_cpf, pose_of[f.timestamp_ns], atol=1e-6)
    waiting = POSES - 1 - len(frames)
    assert lookahead <= waiting <= lookahead + hop - 1
    # One network call every `sample_every` windows after the first (cold) one.
    windows = stream._window_index
    assert calls.n == LOW_LATENCY.steps + (windows - 1) // LOW_LATENCY.sample_every
    rest = stream.flush()
    assert len(rest) == waiting and stream.flush() == []
    frames += rest
    assert [f.timestamp_ns for f in frames] == [int(s) for s in demo.timestamps_ns[1:]]
    # Nothing published is touched afterwards (no shared buffers behind the arrays).
    for f, before in zip(frames, published):
        for k, v in before.items():
            np.testing.assert_array_equal(getattr(f, k), v)
    # The next windows continue from exactly what was published: the pinned states, posed
    # again independently, give the published joints (so a frame never jumps afterwards).
    pinned = dict(stream._emitted)  # stamp → packed x₀ (S, D) the next window pins
    check = [f for f in frames if f.timestamp_ns in pinned][:-1]
    assert len(check) >= LOW_LATENCY.window - 2
    state = DenoiseState.unpack(torch.as_tensor(np.stack(
        [pinned[f.timestamp_ns] for f in check], axis=1)), denoiser.config.include_hands)
    Ts = torch.as_tensor(np.stack([f.T_world_cpf for f in check]), dtype=torch.float32)
    with torch.inference_mode():
        joints = pose_bodies(body_model, state, Ts).joints_world()[0].numpy()
    np.testing.assert_allclose(joints, np.stack([f.joints_world for f in check]), atol=1e-4)


def test_live_guidance_reduces_skating(body_model: BodyModel, denoiser: Denoiser,
                                       demo: CpfTrajectory) -> None:
    """The live LM over each window's new frames lowers the streamed foot skate."""
    joints = {}
    for mode in ("off", "live"):
        stream = StreamingEstimator(denoiser, body_model, replace(LOW_LATENCY, guidance=mode))
        stream.set_floor_z(demo.floor_z)
        frames = [f for s, T in zip(demo.timestamps_ns[:41], demo.T_world_cpf[:41])
                  for f in stream.feed(int(s), T)] + stream.flush()
        joints[mode] = np.stack([f.joints_world for f in frames])
    assert not np.allclose(joints["off"], joints["live"])
    assert foot_skate(joints["live"]) < foot_skate(joints["off"])


def test_guide_holds_fixed_frames(body_model: BodyModel, denoiser: Denoiser,
                                  demo: CpfTrajectory) -> None:
    """`fixed_frames` leaves those frames where they were and still lowers the cost.

    (Up to the retraction's renormalization of q ⊗ exp(0); the stream never reads them back.)
    """
    Ts = torch.as_tensor(demo.T_world_cpf[:13], dtype=torch.float32)
    state = sample(denoiser, Ts, demo.floor_z, 1, SamplerConfig(steps=3),
                   torch.Generator().manual_seed(0))
    T_world_cpf = torch.as_tensor(demo.T_world_cpf[1:13])
    params = replace(GuidanceParams.defaults("no_hands", "post"), max_iters=4)
    problem = build_problem(body_model, T_world_cpf, state, params)
    q0 = problem.q_init
    for fixed in (0, 2, 10):
        guided, result = guide(body_model, T_world_cpf, state, params, fixed_frames=fixed)
        q = result.quats
        torch.testing.assert_close(q[:, :fixed], q0[:, :fixed], rtol=0.0, atol=1e-6)
        assert (q[:, fixed:] - q0[:, fixed:]).abs().amax() > 1e-3
        assert float(result.costs[-1, 0]) < float(result.costs[0, 0])
        assert guided.body_rotmats.shape == state.body_rotmats.shape
    with pytest.raises(ValueError, match="fixed_frames"):
        guide(body_model, T_world_cpf, state, params, fixed_frames=13)


def test_output_pacer_spaces_frames_and_keeps_the_order() -> None:
    """Frames leave ≥ min_interval apart, other messages in their place without delay."""
    sent: list[tuple[str, float]] = []
    errors: list[Exception] = []
    pacer = OutputPacer(0.02, errors.append)
    try:
        def item(name: str) -> Callable[[], None]:
            return lambda: sent.append((name, time.monotonic()))

        pacer.put(item("shape"), frame=False)
        for k in range(6):  # one clump, as a late window and its successor would hand it over
            pacer.put(item(f"frame{k}"), frame=True)
        pacer.put(lambda: 1 / 0, frame=False)  # a failing publish is reported, not fatal
        pacer.put(item("reset"), frame=False)
        pacer.put(item("frame6"), frame=True)
        assert pacer.drain(5.0) and pacer.frames_waiting == 0
    finally:
        pacer.close()
    assert [n for n, _ in sent] == ["shape", *(f"frame{k}" for k in range(6)), "reset",
                                    "frame6"]
    frame_times = [t for n, t in sent if n.startswith("frame")]
    assert min(np.diff(frame_times)) >= 0.02 - 1e-4
    assert len(errors) == 1 and isinstance(errors[0], ZeroDivisionError)
    pacer.put(item("late"), frame=True)  # closed: nothing more goes out
    time.sleep(0.05)
    assert sent[-1][0] == "frame6"
