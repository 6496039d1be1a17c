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

"""The `Denoiser` seam: what the sampler calls, and the backends that provide it.

Everything above `model/` (the sampler, streaming, the benchmarks, the estimator node) is typed
against `Denoiser`, never against one implementation. Backends are plug-ins in one table, the
way rosbags registers its storage plug-ins: `BACKENDS[name]` opens a `Denoiser` over an eager
`EgoDenoiser`; `register_backend` adds one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, cast, Protocol

import torch
from torch import nn, Tensor

from egoallo_ros.model.config import DenoiserConfig
from egoallo_ros.model.network import EgoDenoiser


class Denoiser(Protocol):
    """x̂₀ from x_t: `EgoDenoiser.forward`'s call as the sampler makes it, plus its config."""

    @property
    def config(self) -> DenoiserConfig:
        """The network's settings (state size, max_t, hands)."""
        ...

    def __call__(self, x_t_packed: Tensor, t: Tensor, T_world_cpf: Tensor,
                 T_cpf_tm1_cpf_t: Tensor, *, project_output_rotmats: bool = False) -> Tensor:
        """x̂₀ (B, T, D) float32 from x_t (B, T, D), t (B,) in [1, max_t], poses (B, T, 7)."""
        ...


@dataclass(frozen=True)
class BackendOptions:
    """Settings a backend may read; each ignores the ones it has no use for."""

    #: Intra-op threads (ONNX Runtime); 0 = torch's thread count.
    threads: int = 0
    #: ONNX: export when no cached export exists (else `FileNotFoundError`), and where the
    #: exports are cached (None = `model.onnx.default_cache_dir()`).
    export: bool = True
    cache_dir: str | None = None
    #: Device backend: where the network runs, and the autocast dtype of its forward.
    device: str = "cuda"
    autocast_dtype: torch.dtype | None = None


#: Opens a `Denoiser` over an eager model.
BackendFactory = Callable[[EgoDenoiser, BackendOptions], Denoiser]


class DeviceDenoiser(nn.Module):
    """Runs a denoiser on `device` (optionally under autocast) for a sampler working on CPU.

    Why: the streaming estimator keeps its buffers on the CPU; moving one (S, 128, 496) window
    per call costs ~0.25 MB, far less than a GPU forward saves. Outputs come back as float32 on
    the inputs' device, so the sampler's arithmetic is unchanged.
    """

    def __init__(self, model: EgoDenoiser, device: str | torch.device,
                 autocast_dtype: torch.dtype | None = None) -> None:
        """Move `model` to `device`; `autocast_dtype` (e.g. torch.bfloat16) for its forward."""
        super().__init__()
        self.device = torch.device(device)
        self.inner = model.to(self.device).eval()
        self.autocast_dtype = autocast_dtype

    @property
    def config(self) -> DenoiserConfig:
        """The wrapped model's `DenoiserConfig`."""
        return self.inner.config

    def forward(self, x_t_packed: Tensor, t: Tensor, T_world_cpf: Tensor,
                T_cpf_tm1_cpf_t: Tensor, *args: Any, **kwargs: Any) -> Tensor:
        """x̂₀ (B, T, D) float32 on x_t's device; arguments as `EgoDenoiser.forward`."""
        home = x_t_packed.device
        dev = self.device
        moved = [a.to(dev) if isinstance(a, Tensor) else a for a in args]
        kw = {k: v.to(dev) if isinstance(v, Tensor) else v for k, v in kwargs.items()}
        with torch.autocast(dev.type, dtype=self.autocast_dtype or torch.float32,
                            enabled=self.autocast_dtype is not None):
            out = self.inner(x_t_packed.to(dev), t.to(dev), T_world_cpf.to(dev),
                             T_cpf_tm1_cpf_t.to(dev), *moved, **kw)
        return out.float().to(home)


def _eager(model: EgoDenoiser, options: BackendOptions) -> Denoiser:
    return model


def _onnx(model: EgoDenoiser, options: BackendOptions) -> Denoiser:
    from egoallo_ros.model.onnx import cached_export, OnnxDenoiser  # needs onnxruntime

    path = cached_export(model, options.cache_dir, export=options.export)
    if path is None:
        raise FileNotFoundError("no cached ONNX export of this model (open once with export)")
    return OnnxDenoiser(path, model.config, threads=options.threads or None)


def _device(model: EgoDenoiser, options: BackendOptions) -> Denoiser:
    return DeviceDenoiser(model, options.device, options.autocast_dtype)


def _compile(model: EgoDenoiser, options: BackendOptions) -> Denoiser:
    # torch.compile of a Module returns an OptimizedModule that forwards the call and `config`
    # to the model; its annotation is a plain callable, hence the cast.
    return cast(Denoiser, torch.compile(model, dynamic=False))


#: Backend name -> factory: "eager" (PyTorch as is), "onnx" (ONNX Runtime on the CPU, from the
#: cached export), "device" (PyTorch on `options.device`, e.g. a GPU), "compile" (torch.compile,
#: needs a C++ compiler on the CPU).
BACKENDS: dict[str, BackendFactory] = {"eager": _eager, "onnx": _onnx, "device": _device,
                                       "compile": _compile}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Add (or replace) a backend in the table."""
    BACKENDS[name] = factory


def open_denoiser(backend: str, model: EgoDenoiser,
                  options: BackendOptions = BackendOptions()) -> Denoiser:
    """The `Denoiser` of `backend` over `model`; `KeyError` names the known backends."""
    try:
        factory = BACKENDS[backend]
    except KeyError:
        known = sorted(BACKENDS)
        raise KeyError(f"unknown denoiser backend {backend!r}; known: {known}") from None
    return factory(model, options)
