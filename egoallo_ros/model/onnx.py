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

"""The denoiser behind ONNX Runtime, callable exactly as the sampler calls `EgoDenoiser`.

Why: on a 2-core CPU ONNX Runtime runs the denoiser 2–4× faster than eager PyTorch (fused
attention/LayerNorm/GELU kernels, no Python per op), and the sampler only needs
`model(x_t, t, T_world_cpf, T_cpf_tm1_cpf_t, project_output_rotmats=False)` and `model.config`.

The export (torch.export → ONNX, dynamic batch and frame count) takes tens of seconds, so
exported files are cached by a hash of the weights, the config and the exporter versions.
`export_in_subprocess` runs it in a niced child process (`python -m egoallo_ros.model.onnx`),
so a live node keeps streaming on eager PyTorch meanwhile: the export is pure Python for most
of its time and in a thread it would hold the interpreter lock against the node's worker.
Needs `onnxruntime`, and `onnx` + `onnxscript` for a fresh export.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import torch
from torch import nn, Tensor

from egoallo_ros.model.checkpoint import load_denoiser, save_checkpoint
from egoallo_ros.model.config import DenoiserConfig
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.state import DenoiseState

#: Input names of the exported graph, in `EgoDenoiser.forward` order.
INPUT_NAMES = ("x_t_packed", "t", "T_world_cpf", "T_cpf_tm1_cpf_t")


def default_cache_dir() -> Path:
    """`$EGOALLO_CACHE/onnx`, else `~/.cache/egoallo_ros/onnx`."""
    root = os.environ.get("EGOALLO_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "egoallo_ros") / "onnx"


def onnx_available() -> bool:
    """True when ONNX Runtime imports (a cached export can then be run)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def model_key(model: EgoDenoiser) -> str:
    """A 16-hex hash of the config, every weight and the torch version (the cache key)."""
    h = hashlib.sha256(repr(model.config).encode())
    h.update(torch.__version__.encode())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


class _ForwardForExport(nn.Module):
    """The four tensors the sampler passes, positional (what torch.export traces)."""

    def __init__(self, model: EgoDenoiser) -> None:
        super().__init__()
        self.model = model

    def forward(self, x_t: Tensor, t: Tensor, T_world_cpf: Tensor,
                T_cpf_tm1_cpf_t: Tensor) -> Tensor:
        return self.model(x_t, t, T_world_cpf, T_cpf_tm1_cpf_t, project_output_rotmats=False)


def export_onnx(model: EgoDenoiser, path: str | Path) -> Path:
    """Export `model` (B and T dynamic) to one self-contained .onnx file; returns the path.

    The example input uses B = 2, T = 16 so that neither axis is specialised to 1.
    """
    cfg = model.config
    if cfg.include_hand_positions_cond:
        raise NotImplementedError("ONNX export does not cover hand-position conditioning")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval().cpu()
    B, T = 2, 16
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(B, T, cfg.d_state, generator=gen)
    t = torch.full((B,), cfg.max_t // 2, dtype=torch.long)
    q = torch.nn.functional.normalize(torch.randn(B, T, 4, generator=gen), dim=-1)
    poses = torch.cat((q, torch.randn(B, T, 3, generator=gen)), dim=-1)
    b_dim = torch.export.Dim("batch", min=1, max=4096)
    t_dim = torch.export.Dim("frames", min=2, max=65536)
    dyn = {"x_t": {0: b_dim, 1: t_dim}, "t": {0: b_dim},
           "T_world_cpf": {0: b_dim, 1: t_dim}, "T_cpf_tm1_cpf_t": {0: b_dim, 1: t_dim}}
    with torch.no_grad():
        program = torch.export.export(_ForwardForExport(model), (x, t, poses, poses.clone()),
                                      dynamic_shapes=dyn)
        onnx_program = torch.onnx.export(program, (x, t, poses, poses.clone()), None,
                                         dynamo=True, input_names=list(INPUT_NAMES),
                                         output_names=["x_0_hat"], optimize=False)
    assert onnx_program is not None  # None only without dynamo=True
    # Write to a temporary name first so a crashed export never leaves a truncated cache file.
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".onnx.tmp", delete=False) as tmp:
        tmp_path = Path(tmp.name)
    onnx_program.save(str(tmp_path), external_data=False)
    tmp_path.replace(path)
    return path


def cache_path(model: EgoDenoiser, cache_dir: str | Path | None = None) -> Path:
    """Where the export of `model` is cached (whether or not it exists yet)."""
    return Path(cache_dir or default_cache_dir()) / f"denoiser_{model_key(model)}.onnx"


def cached_export(model: EgoDenoiser, cache_dir: str | Path | None = None,
                  export: bool = True) -> Path | None:
    """The cached .onnx of `model`, exporting it first if missing and `export` is set."""
    path = cache_path(model, cache_dir)
    if path.exists():
        return path
    return export_onnx(model, path) if export else None


def export_in_subprocess(model: EgoDenoiser, cache_dir: str | Path | None = None,
                         niceness: int = 10, timeout_s: float = 900.0,
                         stop: threading.Event | None = None) -> Path:
    """The cached .onnx of `model`, exported first (if missing) by a niced child process.

    The child gets the weights as a float32 safetensors checkpoint (the same bytes, so the same
    cache key) and one thread. Setting `stop` kills the child (a node shutting down mid-export
    leaves no process behind; the child also dies with its parent). Raises RuntimeError with
    the child's last line if it fails, is stopped or runs past `timeout_s`.
    """
    path = cache_path(model, cache_dir)
    if path.exists():
        return path
    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory(prefix="egoallo_export_") as tmp:
        ckpt = save_checkpoint(tmp, 0, model)
        env = dict(os.environ, OMP_NUM_THREADS="1")
        with subprocess.Popen(
                [sys.executable, "-m", "egoallo_ros.model.onnx", str(ckpt),
                 "--cache-dir", str(path.parent), "--nice", str(niceness)],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) as child:
            while True:
                try:
                    stderr = child.communicate(timeout=0.25)[1]
                    break
                except subprocess.TimeoutExpired:
                    stopped = stop is not None and stop.is_set()
                    if stopped or time.monotonic() > deadline:
                        child.kill()
                        child.communicate()
                        raise RuntimeError("ONNX export " + (
                            "stopped" if stopped else f"timed out after {timeout_s:.0f} s"))
    if child.returncode != 0 or not path.exists():
        last = (stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"ONNX export failed (exit {child.returncode}): {last}")
    return path


def _die_with_parent() -> None:
    """Linux: have the kernel send this process SIGTERM when its parent exits."""
    if not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM))


def main(argv: list[str] | None = None) -> int:
    """`python -m egoallo_ros.model.onnx CHECKPOINT [--cache-dir D] [--nice N]`: export it."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("checkpoint")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--nice", type=int, default=0, help="lower this process's priority")
    args = parser.parse_args(argv)
    os.nice(args.nice)  # in the child itself: no pre-exec hook in a threaded parent
    _die_with_parent()
    torch.set_num_threads(1)
    print(cached_export(load_denoiser(args.checkpoint), args.cache_dir))
    return 0


class OnnxDenoiser:
    """An ONNX Runtime session with `EgoDenoiser.forward`'s call signature (float32, CPU).

    Only what the sampler uses is supported: hand-position conditioning, key masks and
    conditioning dropout raise (they are training-time or ablation inputs).
    """

    def __init__(self, onnx_path: str | Path, config: DenoiserConfig,
                 threads: int | None = None, allow_spinning: bool = False) -> None:
        """Open a session on `threads` intra-op threads (default: torch's thread count).

        `allow_spinning=False` keeps idle worker threads from busy-waiting, which only steals
        CPU from the rest of the pipeline (and other processes) on a small, shared machine.
        """
        import onnxruntime as ort

        self.config = config
        self.onnx_path = Path(onnx_path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads or torch.get_num_threads())
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning",
                                      "1" if allow_spinning else "0")
        self.session = ort.InferenceSession(str(self.onnx_path), opts,
                                            providers=["CPUExecutionProvider"])

    def __call__(
        self,
        x_t_packed: Tensor,
        t: Tensor,
        T_world_cpf: Tensor,
        T_cpf_tm1_cpf_t: Tensor,
        hand_positions_wrt_cpf: Tensor | None = None,
        mask: Tensor | None = None,
        cond_dropout_keep_mask: Tensor | None = None,
        project_output_rotmats: bool = False,
    ) -> Tensor:
        """x̂₀ (B, T, D) float32 from x_t (B, T, D), t (B,) in [1, max_t], poses (B, T, 7)."""
        if hand_positions_wrt_cpf is not None or mask is not None or (
                cond_dropout_keep_mask is not None):
            raise NotImplementedError("OnnxDenoiser supports only the sampler's inputs")
        feed = {
            "x_t_packed": _np32(x_t_packed),
            "t": t.detach().cpu().to(torch.long).contiguous().numpy(),
            "T_world_cpf": _np32(T_world_cpf),
            "T_cpf_tm1_cpf_t": _np32(T_cpf_tm1_cpf_t),
        }
        out = torch.from_numpy(self.session.run(None, feed)[0])
        if project_output_rotmats:  # as EgoDenoiser does it: U·Vᵀ of body and hand blocks
            state = DenoiseState.unpack(out, self.config.include_hands)
            U, _, Vh = torch.linalg.svd(state.body_rotmats)
            hands = None
            if state.hand_rotmats is not None:
                Uh, _, Vhh = torch.linalg.svd(state.hand_rotmats)
                hands = Uh @ Vhh
            out = DenoiseState(state.betas, U @ Vh, state.contacts, hands).pack()
        return out

    forward = __call__


def _np32(x: Tensor) -> np.ndarray:
    return x.detach().cpu().to(torch.float32).contiguous().numpy()


if __name__ == "__main__":
    sys.exit(main())
