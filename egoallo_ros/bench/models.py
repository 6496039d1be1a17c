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

"""The denoiser per backend: loading, the backends measured, forward and sampler timings."""

from __future__ import annotations

from collections.abc import Callable
import functools
import os
import shutil
import time
from typing import Any

import numpy as np
import torch

from egoallo_ros.bench.machine import stats, time_interleaved
from egoallo_ros.bench.settings import BenchSettings
from egoallo_ros.diffusion.fast import fast_sampler, FastSamplerConfig
from egoallo_ros.diffusion.sampler import sample, SamplerConfig
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import BackendOptions, Denoiser, open_denoiser
from egoallo_ros.model.config import NAMED_CONFIGS
from egoallo_ros.model.network import EgoDenoiser


def load_model(settings: BenchSettings) -> tuple[EgoDenoiser, str]:
    """The given checkpoint's denoiser, else the shipped default, else random weights."""
    from egoallo_ros.model.checkpoint import load_denoiser
    from egoallo_ros.pipeline.estimate import DEFAULT_CHECKPOINT

    candidates = [settings.checkpoint] if settings.checkpoint else []
    if not settings.checkpoint and settings.model_config == "small":
        candidates.append(str(DEFAULT_CHECKPOINT))
    for path in candidates:
        try:
            return load_denoiser(path).eval(), f"checkpoint {path}"
        except (FileNotFoundError, ValueError) as exc:
            if settings.checkpoint:
                raise
            settings.notes.append(f"no trained checkpoint at {path} ({exc}); random weights")
    torch.manual_seed(0)
    return (EgoDenoiser(NAMED_CONFIGS[settings.model_config]).eval(),
            f"random weights ({settings.model_config})")


def make_backends(model: EgoDenoiser, settings: BenchSettings) -> tuple[dict[str, Denoiser],
                                                                        dict[str, Any]]:
    """The `Denoiser` of each backend measured (the table's, plus torch.compile), and notes."""
    backends: dict[str, Denoiser] = {"eager": open_denoiser("eager", model)}
    info: dict[str, Any] = {}
    if settings.onnx:
        from egoallo_ros.model.onnx import onnx_available, OnnxDenoiser

        if not onnx_available():
            info["onnx"] = "skipped: onnxruntime is not installed"
        else:
            try:
                t0 = time.perf_counter()
                onnx = open_denoiser("onnx", model, BackendOptions(export=settings.onnx_export))
                assert isinstance(onnx, OnnxDenoiser)
                info["onnx_export_or_load_s"] = time.perf_counter() - t0
                backends["onnx"] = onnx
                info["onnx_file"] = str(onnx.onnx_path)
            except FileNotFoundError:
                info["onnx"] = ("skipped: no cached export (run `egoallo bench` without "
                                "--quick once to export)")
            except Exception as exc:  # noqa: B902 - any exporter failure only drops a backend
                info["onnx"] = f"failed: {type(exc).__name__}: {exc}"[:300]
    if settings.torch_compile:
        if shutil.which(os.environ.get("CXX", "g++")) is None and not torch.cuda.is_available():
            info["compile"] = "skipped: no C++ compiler for inductor"
        else:
            try:
                compiled = open_denoiser("compile", model)
                x, t, P, R = window_inputs(model, 1)
                t0 = time.perf_counter()
                with torch.inference_mode():
                    compiled(x, t, P, R, project_output_rotmats=False)
                info["compile_s"] = time.perf_counter() - t0
                backends["compile"] = compiled
            except Exception as exc:  # noqa: B902
                info["compile"] = f"failed: {type(exc).__name__}: {exc}"[:300]
    return backends, info


def window_inputs(model: Any, batch: int, frames: int = 128
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random x_t (B, T, D), t (B,) and unit-quaternion poses (B, T, 7) for one forward."""
    gen = torch.Generator().manual_seed(1)
    cfg = model.config
    x = torch.randn(batch, frames, cfg.d_state, generator=gen)
    t = torch.full((batch,), cfg.max_t // 2, dtype=torch.long)
    q = torch.nn.functional.normalize(torch.randn(batch, frames, 4, generator=gen), dim=-1)
    P = torch.cat((q, torch.randn(batch, frames, 3, generator=gen)), dim=-1)
    return x, t, P, P.clone()


def bench_forward(backends: dict[str, Denoiser], repeats: int) -> dict[str, dict[str, float]]:
    """ms per 128-frame forward (B = 1) per backend; eager also on 1 thread when > 1."""
    fns: dict[str, Callable[[], Any]] = {}
    ref = backends["eager"]
    x, t, P, R = window_inputs(ref, 1)
    threads = torch.get_num_threads()

    def call(m: Any) -> Callable[[], Any]:
        def run() -> Any:
            with torch.inference_mode():
                return m(x, t, P, R, project_output_rotmats=False)
        return run

    for name, m in backends.items():
        fns[name] = call(m)
    if threads > 1:
        def eager_1t() -> Any:
            torch.set_num_threads(1)
            try:
                return call(ref)()
            finally:
                torch.set_num_threads(threads)
        fns["eager_1thread"] = eager_1t
        from egoallo_ros.model.onnx import OnnxDenoiser

        onnx = backends.get("onnx")
        if isinstance(onnx, OnnxDenoiser):
            fns["onnx_1thread"] = call(OnnxDenoiser(onnx.onnx_path, ref.config, threads=1))
    times = time_interleaved(fns, repeats)
    return {k: stats(v, 1e3) for k, v in times.items()}


def bench_sampler(backends: dict[str, Denoiser], traj: CpfTrajectory, steps_list: tuple[int, ...],
                  fast: FastSamplerConfig, repeats: int) -> dict[str, dict[str, float]]:
    """Seconds per 128-frame window: cold `sample` at each step count, and a warm fast window.

    The warm window pins the first 112 frames (hop 16), as a streamed window does.
    """
    Ts = torch.as_tensor(traj.T_world_cpf[:129], dtype=torch.float32)
    torch.manual_seed(0)
    prefix = sample(backends["eager"], Ts, traj.floor_z, 1, SamplerConfig(steps=2)).pack()
    prefix = prefix[:, :Ts.shape[0] - 1 - 16]
    fns: dict[str, Callable[[], Any]] = {}
    for name, m in backends.items():
        for steps in steps_list:
            fns[f"{name}/{steps}"] = functools.partial(sample, m, Ts, traj.floor_z, 1,
                                                       SamplerConfig(steps=steps))
        fns[f"{name}/warm{fast.steps}"] = functools.partial(
            fast_sampler(fast), m, Ts, traj.floor_z, 1, SamplerConfig(), x_0_prefix=prefix)
    times = time_interleaved(fns, max(1, repeats // 2), warmup=0)
    out: dict[str, dict[str, float]] = {}
    for key, v in times.items():
        name, label = key.split("/")
        out.setdefault(name, {})[label] = float(np.median(v))
    return out
