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

"""`egoallo estimate` writes the stream's one β beside the per-window β it sampled.

The real path: the Aria sample's closed-loop walk, the shipped checkpoint and body model, the
CLI writing its npz. The stream's β is checked against the per-frame β independently (numpy,
float64, over the sampler's own window tiling) and against `ShapeHold`, the streaming
estimator's held shape and its measure of a body (bone lengths and height).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egoallo_ros.body.model import BodyModel
from egoallo_ros.cli.main import main
from egoallo_ros.diffusion.sampler import SamplerConfig, window_starts
from egoallo_ros.io.inputs import load_trajectory
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.pipeline.stream import ShapeHold, StreamConfig


def test_estimate_npz_holds_one_stream_beta(tmp_path: Path, aria_dir: Path) -> None:
    """npz `stream_betas` (S, 16): one β per sampled stream, what its windows' β imply."""
    vrs = aria_dir / "aea" / "recording.vrs"
    full = load_trajectory(aria_dir / "mps_sample" / "trajectory" / "closed_loop_trajectory.csv",
                           vrs=vrs)
    sampler = SamplerConfig()
    # 2 · 128 output frames: three windows of the offline sampler (128 frames, overlap 32).
    keep = slice(0, 2 * sampler.window + 1)
    traj = CpfTrajectory(full.timestamps_ns[keep], full.T_world_cpf[keep], full.floor_z)
    out = tmp_path / "estimate.npz"
    assert main(["estimate", str(traj.save(tmp_path / "traj.npz")), "--steps", "3",
                 "--samples", "2", "--out", str(out)]) == 0
    with np.load(out) as z:
        betas, stream = z["betas"].astype(np.float64), z["stream_betas"].astype(np.float64)
    S, T = betas.shape[:2]
    assert (S, T) == (2, len(traj.timestamps_ns) - 1)
    assert stream.shape == (S, 16)  # one β per stream, not per frame

    starts = window_starts(T, sampler.window, sampler.overlap)
    assert len(starts) >= 2
    # The per-window β really differ (each window samples its own), so a wrong stream β shows.
    assert np.abs(betas - betas[:, :1]).max() > 1e-3
    # The windows' strides tile the sequence; their frame-weighted mean β is the stream's.
    bounds = [*starts, T]
    chunks = [betas[:, a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    weights = np.array([c.shape[1] for c in chunks], dtype=np.float64)
    means = np.stack([c.mean(axis=1) for c in chunks], axis=1)  # (S, windows, 16)
    np.testing.assert_allclose(stream, np.einsum("w,swk->sk", weights / weights.sum(), means),
                               rtol=0, atol=1e-5)

    body_model = BodyModel.load()
    config = StreamConfig()
    for s in range(S):
        # ShapeHold shown the whole stream as one window holds exactly that β ...
        hold = ShapeHold(body_model, config.shape_tolerance_m, horizon=T)
        assert hold.update(betas[s]) and hold.betas is not None
        np.testing.assert_allclose(hold.betas, stream[s], rtol=0, atol=1e-5)
        # ... and its body (51 bone lengths and the height, ShapeHold's measure) is the mean
        # body of the stream's frames, far inside the 2 mm the issue allows bones to vary.
        frame_sizes = np.stack([hold.size(b) for b in betas[s]])
        np.testing.assert_allclose(hold.size(stream[s]), frame_sizes.mean(axis=0), rtol=0,
                                   atol=1e-4)
