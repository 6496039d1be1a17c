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

"""`egoallo bench --quick --json` end to end, the warm-start sampler, and ONNX vs eager."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from egoallo_ros.bench import REQUIRED_KEYS, simulate_stream
from egoallo_ros.diffusion.fast import FastSamplerConfig, restart_ts, sample_fast
from egoallo_ros.diffusion.sampler import sample, SamplerConfig
from egoallo_ros.io.demo_data import DEMO_BAG, DEMO_CPF
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.config import TINY
from egoallo_ros.model.network import EgoDenoiser


@pytest.fixture(scope="module")
def tiny() -> EgoDenoiser:
    torch.manual_seed(0)
    return EgoDenoiser(TINY).eval()


def _poses(n: int) -> torch.Tensor:
    """N poses (N, 7) of a head walking along +X, 1.6 m up."""
    t = torch.arange(n, dtype=torch.float32) / 30.0
    q = torch.tensor([0.5, 0.5, 0.5, 0.5]).expand(n, 4)
    p = torch.stack((1.2 * t, 0.05 * torch.sin(3 * t), 1.6 + 0.02 * torch.sin(6 * t)), dim=-1)
    return torch.cat((q, p), dim=-1)


def test_bench_quick_writes_the_keys(tmp_path: Path) -> None:
    from egoallo_ros.cli.bench import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "bench.json"
    plot = tmp_path / "bench.png"
    # tiny random weights keep this well under a minute even on a loaded 2-core machine.
    args = parser.parse_args(["bench", "--quick", "--json", str(out), "--plot", str(plot),
                              "--model-config", "tiny",
                              "--no-guidance", "--threads", "1"])
    assert args.func(args) == 0
    report = json.loads(out.read_text())
    for key in REQUIRED_KEYS:
        assert key in report, key
    assert report["streaming_rtf"] > 0
    assert 0 < report["latency_p50_s"] <= report["latency_p95_s"]
    assert "eager" in report["forward_ms"] and report["forward_ms"]["eager"] > 0
    assert report["machine"]["cpu_count"] == __import__("os").cpu_count()
    assert report["streaming"]["fast"]["frames_emitted"] > 0
    assert set(report["memory"]) == {"stream_fast_peak_rss_mb", "python_heap_peak_mb_one_window",
                                     "offline_peak_rss_mb", "process_max_rss_mb"}
    assert plot.stat().st_size > 0


@pytest.mark.skipif(not DEMO_BAG.exists(), reason="demo bag missing")
def test_packaged_demo_poses_are_the_demo_bags() -> None:
    """The bench's shipped CPF poses (package data) are the demo bag's, stamp for stamp."""
    from egoallo_ros.io.bags import read_cpf_trajectory

    shipped, bag = CpfTrajectory.load(DEMO_CPF), read_cpf_trajectory(DEMO_BAG)
    np.testing.assert_array_equal(shipped.timestamps_ns, bag.timestamps_ns)
    np.testing.assert_array_equal(shipped.T_world_cpf, bag.T_world_cpf)
    assert shipped.floor_z == bag.floor_z


def test_gpu_streaming_script_runs_on_cpu(tmp_path: Path) -> None:
    """bench/gpu_streaming.py runs end to end on the CPU (tiny random model, 50 poses)."""
    import runpy

    traj = CpfTrajectory.load(DEMO_CPF)
    short = CpfTrajectory(traj.timestamps_ns[:50], traj.T_world_cpf[:50], traj.floor_z)
    poses = short.save(tmp_path / "short.npz")
    out = tmp_path / "gpu.json"
    script = Path(__file__).resolve().parents[1] / "bench" / "gpu_streaming.py"
    main = runpy.run_path(str(script), run_name="gpu_streaming")["main"]
    assert main(["--device", "cpu", "--config", "tiny", "--bag", str(poses), "--repeats", "1",
                 "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["forward_ms"]) == {"cpu_fp32", "cpu_bf16"}
    assert 0 < report["bf16_vs_fp32_max_abs_diff"] < 1.0
    for name in ("bf16_cold10", "bf16_warm4", "fp32_cold10"):
        assert report["streaming"][name]["frames_emitted"] == 49, name
    assert 0 < report["latency_p50_s"] <= report["latency_p95_s"]


def test_restart_schedule() -> None:
    assert restart_ts(4, 400) == [400, 225, 100, 25, 0]
    assert restart_ts(1, 1000) == [1000, 0]
    ts = restart_ts(30, 1000)
    assert ts[0] == 1000 and ts[-1] == 0 and len(ts) == 31


def test_cold_fast_sampler_matches_sample(tiny: EgoDenoiser) -> None:
    """Without a prefix and with cold_steps = steps, sample_fast is sample, bit for bit."""
    Ts = _poses(41)
    a = sample(tiny, Ts, 0.0, 2, SamplerConfig(steps=5), torch.Generator().manual_seed(3))
    b = sample_fast(tiny, Ts, 0.0, 2, SamplerConfig(), torch.Generator().manual_seed(3),
                    fast=FastSamplerConfig(cold_steps=5))
    assert torch.equal(a.pack(), b.pack())


def test_warm_start_pins_the_prefix(tiny: EgoDenoiser) -> None:
    Ts = _poses(41)
    prefix = sample(tiny, Ts, 0.0, 1, SamplerConfig(steps=3)).pack()[:, :24]
    calls = []
    out = sample_fast(tiny, Ts, 0.0, 1, SamplerConfig(), torch.Generator().manual_seed(0),
                      x_0_prefix=prefix, progress=lambda i, n: calls.append(n),
                      fast=FastSamplerConfig(steps=3, t_restart=300))
    assert len(calls) == 3
    packed = out.pack()
    assert packed.shape == (1, 40, TINY.d_state)
    # The pinned frames come back exactly (they are not projected again).
    assert torch.equal(packed[:, :24], prefix)
    assert torch.isfinite(packed).all()


def test_warm_start_from_the_previous_guess(tiny: EgoDenoiser) -> None:
    """`x_0_guess` is where the frames after the prefix start; the prefix stays pinned."""
    Ts = _poses(41)
    first = sample(tiny, Ts, 0.0, 1, SamplerConfig(steps=3)).pack()
    fast = FastSamplerConfig(steps=1, t_restart=200)
    out = {}
    for name, guess in (("held", None), ("guess", first[:, 24:30])):
        out[name] = sample_fast(tiny, Ts, 0.0, 1, SamplerConfig(),
                                torch.Generator().manual_seed(0), x_0_prefix=first[:, :24],
                                fast=fast, x_0_guess=guess).pack()
        assert torch.equal(out[name][:, :24], first[:, :24])
    assert not torch.allclose(out["held"][:, 24:30], out["guess"][:, 24:30])


def test_seam_decay_carries_the_miss_over(tiny: EgoDenoiser) -> None:
    """New frames move by decay^(k+1) × the network's miss on the last pinned frame."""
    Ts = _poses(41)
    prefix = sample(tiny, Ts, 0.0, 1, SamplerConfig(steps=3)).pack()[:, :24]
    out = {}
    for decay in (0.0, 0.8):
        out[decay] = sample_fast(tiny, Ts, 0.0, 1, SamplerConfig(),
                                 torch.Generator().manual_seed(0), x_0_prefix=prefix,
                                 fast=FastSamplerConfig(steps=1, t_restart=300,
                                                        seam_decay=decay)).pack()
    # Betas are not projected: their shift is exactly the faded miss.
    shift = (out[0.8] - out[0.0])[0, 24:, :16]
    assert shift.abs().amax() > 1e-4
    torch.testing.assert_close(shift[1:], 0.8 * shift[:-1], rtol=1e-3, atol=1e-6)
    with pytest.raises(ValueError, match="seam_decay"):
        FastSamplerConfig(seam_decay=1.0)


def test_simulated_stream_accounts_latency(tiny: EgoDenoiser) -> None:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.pipeline.stream import StreamConfig, StreamingEstimator

    n = 70
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 33_333_333
    traj = CpfTrajectory(stamps, _poses(n).double().numpy(), floor_z=0.0)
    est = StreamingEstimator(tiny, BodyModel.load(), StreamConfig(hop=16, steps=2))
    r = simulate_stream(est, traj)
    # Windows after 16, 32, 48, 64 new frames, and the last 5 flushed when the stream ends.
    assert r["windows"] == 5 and r["frames_emitted"] == 69
    # A window's first frame waited at least 15 periods for its hop to fill.
    assert r["latency_max_s"] >= 15 / 30
    assert r["rtf"] > 0 and len(r["latencies_s"]) == 69


def test_onnx_matches_eager(tiny: EgoDenoiser, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from egoallo_ros.model.backends import BackendOptions, open_denoiser
    from egoallo_ros.model.onnx import OnnxDenoiser

    onnx_model = open_denoiser("onnx", tiny, BackendOptions(threads=1, cache_dir=str(tmp_path)))
    assert isinstance(onnx_model, OnnxDenoiser) and onnx_model.onnx_path.parent == tmp_path
    with pytest.raises(FileNotFoundError):  # a model without a cached export, export off
        open_denoiser("onnx", EgoDenoiser(TINY), BackendOptions(cache_dir=str(tmp_path),
                                                                export=False))
    gen = torch.Generator().manual_seed(0)
    for B, T in ((1, 128), (3, 37)):
        x = torch.randn(B, T, TINY.d_state, generator=gen)
        t = torch.randint(1, 1000, (B,), generator=gen)
        poses = _poses(T + 1)
        from egoallo_ros.model.conditioning import relative_cpf_motion

        P = poses[1:].expand(B, T, 7).contiguous()
        R = relative_cpf_motion(poses).expand(B, T, 7).contiguous()
        with torch.inference_mode():
            want = tiny(x, t, P, R)
        got = onnx_model(x, t, P, R, project_output_rotmats=False)
        assert got.shape == want.shape and got.dtype == torch.float32
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    # The sampler runs on it and agrees with eager up to float noise.
    a = sample(tiny, _poses(41), 0.0, 1, SamplerConfig(steps=3), torch.Generator().manual_seed(1))
    b = sample(onnx_model, _poses(41), 0.0, 1, SamplerConfig(steps=3),
               torch.Generator().manual_seed(1))
    torch.testing.assert_close(a.pack(), b.pack(), atol=1e-3, rtol=1e-3)
