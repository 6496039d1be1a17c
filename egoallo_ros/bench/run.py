"""Benchmarks of the whole estimator, measured side by side in one run (`egoallo bench`).

Why side by side: the machines this runs on are small and often shared, so absolute times drift
by factors between runs; only ratios measured in the same run (calls interleaved round-robin,
best and median of several) are comparable. Absolute numbers are written too, with the machine
(CPU count, torch threads, load average) so a reader can judge them.

Measured: the denoiser forward on one 128-frame window per backend (eager, ONNX Runtime,
torch.compile), the sampler per window at 30/10/5 steps and the warm-started fast window,
guidance per LM iteration, streaming latency and real-time factor on the demo bag (poses at
their recorded 30 Hz pacing in simulated time), offline `estimate` throughput against sequence
length, and peak memory. Optionally, accuracy of the streaming settings against the full
30-step offline sampler on clips with ground truth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
import functools
import importlib.util
import json
import math
import os
from pathlib import Path
import platform
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
from typing import Any

import numpy as np
import torch

from egoallo_ros.diffusion.fast import fast_sampler, FastSamplerConfig
from egoallo_ros.diffusion.sampler import sample, SamplerConfig
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.backends import BackendOptions, Denoiser, open_denoiser
from egoallo_ros.model.config import NAMED_CONFIGS
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.pipeline.stream import StreamConfig, StreamingEstimator, WindowRun

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_BAG = REPO_ROOT / "data" / "demo" / "aria_sample.mcap"
GUIDANCE_BENCH = REPO_ROOT / "bench" / "bench_guidance.py"

#: Keys every JSON report has (the tests check them).
REQUIRED_KEYS = ("streaming_rtf", "latency_p50_s", "latency_p95_s", "forward_ms",
                 "guidance_iter_ms", "machine")


@dataclass(frozen=True)
class StreamVariant:
    """One streaming setting to simulate: the stream config and the backend it runs on."""

    name: str
    stream: StreamConfig = StreamConfig()
    backend: str = "eager"
    #: torch / ONNX Runtime intra-op threads for this variant (None: torch's default).
    threads: int | None = None
    #: Stream at most this much of the clip (slow variants; their latency then grows less).
    max_seconds: float | None = None


#: The recommended real-time setting on a 2-core CPU (what `streaming_rtf` etc. report): one
#: intra-op thread (two OpenMP threads collapse when the cores are shared), ONNX Runtime, warm
#: starts with 4 network calls per window.
FAST_VARIANT = StreamVariant("fast", StreamConfig(hop=16, steps=10, warm_steps=4,
                                                  t_restart=400), backend="onnx", threads=1)
#: The same without ONNX Runtime (what the warm start alone gives).
FAST_EAGER_VARIANT = replace(FAST_VARIANT, name="fast_eager", backend="eager")
#: 10 cold steps, hop 16, eager (no warm start) on one thread.
COLD_1T_VARIANT = StreamVariant("cold10_1t", StreamConfig(hop=16, steps=10, warm_start=False),
                                backend="eager", threads=1)
#: The same on torch's threads, over 6 s of the clip.
BASELINE_VARIANT = StreamVariant("baseline", StreamConfig(hop=16, steps=10, warm_start=False),
                                 backend="eager", max_seconds=6.0)


@dataclass
class BenchSettings:
    """What `run_bench` measures; `quick` shrinks every part to fit in under a minute."""

    quick: bool = False
    checkpoint: str | None = None
    model_config: str = "small"
    threads: int | None = None
    bag: Path = DEMO_BAG
    repeats: int = 5
    sampler_steps: tuple[int, ...] = (30, 10, 5)
    stream_seconds: float | None = None
    offline_lengths: tuple[int, ...] = (128, 348, 696)
    offline_steps: int = 30
    onnx: bool = True
    onnx_export: bool = True
    torch_compile: bool = True
    guidance: bool = True
    variants: tuple[StreamVariant, ...] = (FAST_VARIANT, FAST_EAGER_VARIANT, COLD_1T_VARIANT,
                                           BASELINE_VARIANT)
    accuracy_clips: tuple[Path, ...] = ()
    notes: list[str] = field(default_factory=list)

    @classmethod
    def quick_settings(cls, **overrides: Any) -> "BenchSettings":
        """Few repetitions, a 5.5 s clip, one offline length, no export and no compile."""
        base = cls(quick=True, repeats=2, sampler_steps=(5,), stream_seconds=5.5,
                   offline_lengths=(96,), offline_steps=5, onnx_export=False,
                   torch_compile=False,
                   variants=(FAST_VARIANT,))
        return replace(base, **overrides)


# -- machine and memory ------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    """CPU count, torch threads, platform and load: what an absolute number depends on."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    model_name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model_name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__, "python": platform.python_version(),
        "platform": platform.platform(), "cpu_model": model_name, "load_avg": load,
        "cuda": torch.cuda.is_available(),
    }
    try:
        import onnxruntime

        info["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        info["onnxruntime"] = None
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) so a phase's peak can be read; Linux only."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    """VmHWM (peak RSS since the last reset) in MiB, else the process's ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# -- timing -------------------------------------------------------------------------------------
def time_interleaved(fns: dict[str, Callable[[], Any]], repeats: int,
                     warmup: int = 1) -> dict[str, list[float]]:
    """Wall seconds of each callable, called round-robin so load drifts hit all alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out


def _stats(samples: list[float], scale: float = 1.0) -> dict[str, float]:
    a = np.asarray(samples) * scale
    return {"min": float(a.min()), "median": float(np.median(a)), "n": int(a.size)}


# -- models -------------------------------------------------------------------------------------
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
                x, t, P, R = _window_inputs(model, 1)
                t0 = time.perf_counter()
                with torch.inference_mode():
                    compiled(x, t, P, R, project_output_rotmats=False)
                info["compile_s"] = time.perf_counter() - t0
                backends["compile"] = compiled
            except Exception as exc:  # noqa: B902
                info["compile"] = f"failed: {type(exc).__name__}: {exc}"[:300]
    return backends, info


def _window_inputs(model: Any, batch: int, frames: int = 128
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
    x, t, P, R = _window_inputs(ref, 1)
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
    return {k: _stats(v, 1e3) for k, v in times.items()}


def _trajectory(settings: BenchSettings) -> CpfTrajectory:
    from egoallo_ros.io.bags import read_cpf_trajectory

    return read_cpf_trajectory(settings.bag)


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


def bench_guidance(quick: bool) -> tuple[float | None, str]:
    """ms per LM iteration (body mode, T = 128) from bench/bench_guidance.py, if it exists."""
    if importlib.util.find_spec("egoallo_ros.guidance") is None or not GUIDANCE_BENCH.exists():
        return None, "guidance or bench/bench_guidance.py not present"
    try:
        spec = importlib.util.spec_from_file_location("_bench_guidance", GUIDANCE_BENCH)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        with tempfile.TemporaryDirectory() as tmp:
            body = mod.load_body_model(tmp)
        row = mod.bench_row(body, "body", 128, 1, 1 if quick else 3, 1 if quick else 3,
                            dense_max_vars=0, dense_iters=0)
        return float(row["structured_ms_per_iter"]), (
            f"bench_guidance.bench_row body T=128 S=1, {torch.get_num_threads()} thread(s)")
    except Exception as exc:  # noqa: B902 - their code may change; never fail the whole bench
        return None, f"failed: {type(exc).__name__}: {exc}"[:300]


# -- streaming ----------------------------------------------------------------------------------
def make_estimator(variant: StreamVariant, backends: dict[str, Denoiser], body_model: Any,
                   seed: int = 0) -> StreamingEstimator:
    """A streaming estimator for `variant` (falls back to eager when its backend is absent).

    Sets torch's thread count to the variant's (the caller restores it).
    """
    model = backends.get(variant.backend, backends["eager"])
    if variant.threads:
        torch.set_num_threads(variant.threads)
        from egoallo_ros.model.onnx import OnnxDenoiser

        if isinstance(model, OnnxDenoiser):
            model = OnnxDenoiser(model.onnx_path, model.config, threads=variant.threads)
    return StreamingEstimator(model, body_model, replace(variant.stream, seed=seed))


def simulate_stream(estimator: StreamingEstimator, traj: CpfTrajectory,
                    poll_s: float = 0.01) -> dict[str, Any]:
    """Feed poses at their recorded pacing to one worker, as the estimator node does.

    Simulated time: pose i arrives at (stamp_i − stamp_0); the worker (polling every `poll_s`
    when idle) feeds each pose once it has arrived; a window occupies it for its measured wall
    time. When the stream ends the frames short of a hop are flushed (the node does so once
    its input has been idle for `idle_flush_s`; here the end is known at once), so every frame
    is emitted. A frame's latency is its emission time minus its pose's arrival, so it counts
    the wait for the hop, any backlog and the window itself. RTF = stream duration / total
    processing time.
    """
    stamps = np.asarray(traj.timestamps_ns, dtype=np.int64)
    arrival = (stamps - stamps[0]) * 1e-9
    estimator.set_floor_z(traj.floor_z)
    arrival_of = {int(s): float(a) for s, a in zip(stamps, arrival)}
    now = 0.0
    windows: list[WindowRun] = []
    latencies: list[float] = []

    def emitted(frames: list[Any]) -> None:
        nonlocal now
        if not frames or estimator.last_window is None:
            return
        windows.append(estimator.last_window)
        now += estimator.last_window.wall_s
        latencies.extend(now - arrival_of[f.timestamp_ns] for f in frames)

    for i in range(len(stamps)):
        if arrival[i] > now:
            now = math.ceil(arrival[i] / poll_s - 1e-9) * poll_s
        emitted(estimator.feed(int(stamps[i]), traj.T_world_cpf[i]))
    emitted(estimator.flush())
    duration = float(arrival[-1] - arrival[0]) + (float(np.median(np.diff(arrival)))
                                                  if len(arrival) > 1 else 0.0)
    busy = sum(w.wall_s for w in windows)
    busy_cpu = sum(w.cpu_s for w in windows)
    lat = np.asarray(latencies) if latencies else np.zeros(1)
    full = [w.wall_s for w in windows if w.buffer_fill == estimator.config.window + 1]
    return {
        "duration_s": duration, "poses": int(len(stamps)), "frames_emitted": len(latencies),
        "windows": len(windows), "processing_s": busy, "processing_cpu_s": busy_cpu,
        "rtf": duration / busy if busy > 0 else float("inf"),
        "rtf_cpu": duration / busy_cpu if busy_cpu > 0 else float("inf"),
        "latency_p50_s": float(np.percentile(lat, 50)),
        "latency_p95_s": float(np.percentile(lat, 95)),
        "latency_max_s": float(lat.max()),
        "window_wall_s_median": float(np.median([w.wall_s for w in windows]))
        if windows else None,
        "full_window_wall_s_median": float(np.median(full)) if full else None,
        "latencies_s": [float(v) for v in latencies],
        "window_wall_s": [w.wall_s for w in windows],
    }


def _prefix_of(traj: CpfTrajectory, seconds: float | None) -> CpfTrajectory:
    if seconds is None:
        return traj
    stamps = np.asarray(traj.timestamps_ns)
    n = int(np.searchsorted(stamps, stamps[0] + seconds * 1e9)) + 1
    return CpfTrajectory(stamps[:n], traj.T_world_cpf[:n], traj.floor_z)


# -- offline and accuracy -----------------------------------------------------------------------
def _ping_pong(traj: CpfTrajectory, length: int) -> CpfTrajectory:
    """`length` + 1 poses: the trajectory forwards, backwards, … (continuous; for timing)."""
    idx: list[int] = []
    n = len(traj.timestamps_ns)
    forward = True
    while len(idx) < length + 1:
        seq = range(n) if forward else range(n - 2, 0, -1)
        idx.extend(seq)
        forward = not forward
    idx = idx[:length + 1]
    stamps = traj.timestamps_ns[0] + np.arange(length + 1, dtype=np.int64) * 33_333_333
    return CpfTrajectory(stamps, traj.T_world_cpf[idx], traj.floor_z)


def bench_offline(backends: dict[str, Denoiser], body_model: Any, traj: CpfTrajectory,
                  lengths: tuple[int, ...], steps: int) -> list[dict[str, Any]]:
    """Offline `estimate` seconds and frames/s per sequence length and backend."""
    from egoallo_ros.pipeline.estimate import estimate

    rows = []
    for length in lengths:
        sub = _ping_pong(traj, length)
        for name, m in backends.items():
            if name == "compile":
                continue  # compiled for B = 1, T = 128 only; the offline batch differs
            t0 = time.perf_counter()
            estimate(sub, m, body_model, sampler=SamplerConfig(steps=steps))
            dt = time.perf_counter() - t0
            rows.append({"backend": name, "frames": length, "steps": steps, "seconds": dt,
                         "frames_per_s": length / dt, "rtf": length / 30.0 / dt})
    return rows


def _stream_frames(estimator: StreamingEstimator, traj: CpfTrajectory) -> dict[int, np.ndarray]:
    """Joints (52, 3) per stamp of every frame (the remainder flushed at the end)."""
    estimator.set_floor_z(traj.floor_z)
    frames = [f for s, T in zip(traj.timestamps_ns, traj.T_world_cpf)
              for f in estimator.feed(int(s), T)]
    frames += estimator.flush()
    return {f.timestamp_ns: f.joints_world for f in frames}


def bench_accuracy(model: EgoDenoiser, backends: dict[str, Denoiser], body_model: Any,
                   clips: tuple[Path, ...], variants: tuple[StreamVariant, ...],
                   max_frames: int = 600) -> dict[str, Any]:
    """MPJPE (mm) of the full 30-step offline sampler and of each streaming variant vs truth.

    Clips are `egoallo cpf-from-bvh` npz files (source world, floor at `floor_z`).
    """
    from egoallo_ros.pipeline.estimate import estimate
    from egoallo_ros.pipeline.metrics import mpjpe_mm

    per_clip = []
    for clip in clips:
        data = np.load(clip)
        n = min(len(data["timestamps_ns"]), max_frames + 1)
        traj = CpfTrajectory(data["timestamps_ns"][:n].astype(np.int64),
                             data["Ts_world_cpf"][:n].astype(np.float64),
                             float(data["floor_z"]))
        gt = data["joints_world"][1:n]
        row: dict[str, Any] = {"clip": Path(clip).name, "frames": n - 1}
        offline = estimate(traj, model, body_model, sampler=SamplerConfig(steps=30))
        row["offline_30"] = mpjpe_mm(offline.joints_world[0], gt)
        for v in variants:
            frames = _stream_frames(make_estimator(v, backends, body_model), traj)
            pred = np.stack([frames[int(s)] for s in traj.timestamps_ns[1:]])
            row[v.name] = mpjpe_mm(pred, gt)
        per_clip.append(row)
    keys = ["offline_30", *(v.name for v in variants)]
    mean = {k: float(np.mean([r[k] for r in per_clip])) for k in keys}
    ref = mean["offline_30"]
    return {"clips": per_clip, "mean_mpjpe_mm": mean,
            "relative_to_offline_30": {k: mean[k] / ref - 1.0 for k in keys if ref > 0}}


# -- the whole run ------------------------------------------------------------------------------
def run_bench(settings: BenchSettings, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Measure everything `settings` asks for; returns the JSON-able report."""
    if settings.threads:
        torch.set_num_threads(settings.threads)
    from egoallo_ros.body.model import BodyModel

    t_start = time.perf_counter()
    report: dict[str, Any] = {"machine": machine_info(), "settings": _settings_dict(settings)}
    model, source = load_model(settings)
    report["model"] = {"source": source, "params": sum(p.numel() for p in model.parameters()),
                       "config": asdict(model.config)}
    body_model = BodyModel.load()
    traj = _trajectory(settings)
    log(f"model: {source}, {report['model']['params'] / 1e6:.2f} M params; "
        f"{report['machine']['cpu_count']} CPUs, {torch.get_num_threads()} torch threads, "
        f"load {report['machine']['load_avg']}")

    backends, backend_info = make_backends(model, settings)
    report["backends"] = backend_info
    log(f"backends: {', '.join(backends)} {backend_info}")

    forward = bench_forward(backends, settings.repeats)
    report["forward_detail"] = forward
    report["forward_ms"] = {k: v["median"] for k, v in forward.items()}
    report["forward_speedup_vs_eager"] = {
        k: forward["eager"]["median"] / v["median"] for k, v in forward.items()}
    log(f"forward done ({time.perf_counter() - t_start:.0f} s)")
    # The rest runs on whichever thread count the forward showed faster (one thread wins by
    # far when the two cores are shared with other work).
    default_threads = torch.get_num_threads()
    one = forward.get("eager_1thread")
    best_threads = 1 if one and one["median"] < forward["eager"]["median"] else default_threads
    report["bench_threads"] = best_threads
    torch.set_num_threads(best_threads)
    from egoallo_ros.model.onnx import OnnxDenoiser

    onnx = backends.get("onnx")
    if isinstance(onnx, OnnxDenoiser) and best_threads != default_threads:
        backends["onnx"] = OnnxDenoiser(onnx.onnx_path, model.config, threads=best_threads)

    fast_cfg = next((v.stream.fast for v in settings.variants if v.stream.warm_start),
                    FAST_VARIANT.stream.fast)
    report["sampler_s_per_window"] = bench_sampler(backends, traj, settings.sampler_steps,
                                                   fast_cfg, settings.repeats)
    log(f"sampler done ({time.perf_counter() - t_start:.0f} s)")

    if settings.guidance:
        report["guidance_iter_ms"], report["guidance_note"] = bench_guidance(settings.quick)
    else:
        report["guidance_iter_ms"], report["guidance_note"] = None, "not requested"

    report["streaming"] = {}
    memory: dict[str, Any] = {}
    for variant in settings.variants:
        if variant.backend not in backends:
            settings.notes.append(f"{variant.name}: backend {variant.backend} unavailable, "
                                  "using eager")
        torch.set_num_threads(variant.threads or default_threads)
        warm = make_estimator(variant, backends, body_model)
        for s, T in zip(traj.timestamps_ns[:40], traj.T_world_cpf[:40]):
            warm.feed(int(s), T)
        can_reset = _reset_peak_rss()
        seconds = min(settings.stream_seconds or math.inf, variant.max_seconds or math.inf)
        result = simulate_stream(make_estimator(variant, backends, body_model),
                                 _prefix_of(traj, None if math.isinf(seconds) else seconds))
        torch.set_num_threads(best_threads)
        result["backend"] = variant.backend if variant.backend in backends else "eager"
        stream = variant.stream
        result["settings"] = {"hop": stream.hop,
                              "steps": stream.warm_steps if stream.warm_start else stream.steps,
                              "threads": variant.threads or default_threads,
                              "window": stream.window,
                              "fast": asdict(stream.fast) if stream.warm_start else None}
        report["streaming"][variant.name] = result
        memory[f"stream_{variant.name}_peak_rss_mb"] = _peak_rss_mb() if can_reset else None
        log(f"stream {variant.name}: RTF {result['rtf']:.2f}, latency p50 "
            f"{result['latency_p50_s']:.2f} s p95 {result['latency_p95_s']:.2f} s "
            f"({time.perf_counter() - t_start:.0f} s)")
    main = report["streaming"][settings.variants[0].name]
    report["streaming_variant"] = settings.variants[0].name
    report["streaming_rtf"] = main["rtf"]
    report["streaming_rtf_cpu"] = main["rtf_cpu"]
    report["latency_p50_s"] = main["latency_p50_s"]
    report["latency_p95_s"] = main["latency_p95_s"]

    # Python-heap peak of one streamed window (tracemalloc does not see torch's allocator):
    # hop = window, so the 129th pose runs the first, full window.
    first = settings.variants[0]
    est = make_estimator(replace(first, stream=replace(first.stream, hop=first.stream.window)),
                         backends, body_model)
    for s, T in zip(traj.timestamps_ns[:128], traj.T_world_cpf[:128]):
        est.feed(int(s), T)
    tracemalloc.start()
    est.feed(int(traj.timestamps_ns[128]), traj.T_world_cpf[128])
    memory["python_heap_peak_mb_one_window"] = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    torch.set_num_threads(best_threads)

    can_reset = _reset_peak_rss()
    report["offline"] = bench_offline(backends, body_model, traj, settings.offline_lengths,
                                      settings.offline_steps)
    memory["offline_peak_rss_mb"] = _peak_rss_mb() if can_reset else None
    memory["process_max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    report["memory"] = memory
    log(f"offline done ({time.perf_counter() - t_start:.0f} s)")

    if settings.accuracy_clips:
        report["accuracy"] = bench_accuracy(model, backends, body_model,
                                            settings.accuracy_clips, settings.variants)
        log(f"accuracy done ({time.perf_counter() - t_start:.0f} s)")
    report["machine"]["load_avg_end"] = machine_info()["load_avg"]
    report["notes"] = settings.notes
    torch.set_num_threads(default_threads)
    report["bench_seconds"] = time.perf_counter() - t_start
    return report


def _settings_dict(settings: BenchSettings) -> dict[str, Any]:
    d = asdict(settings)
    d["bag"] = str(settings.bag)
    d["accuracy_clips"] = [str(c) for c in settings.accuracy_clips]
    return d


# -- output -------------------------------------------------------------------------------------
def format_table(report: dict[str, Any]) -> str:
    """The report as plain-text tables (stdout)."""
    m = report["machine"]
    lines = [
        f"machine: {m['cpu_model']}, {m['cpu_count']} CPUs, torch {m['torch']} on "
        f"{m['torch_threads']} threads, load avg {m['load_avg']} -> {m.get('load_avg_end')}",
        f"model: {report['model']['source']} ({report['model']['params'] / 1e6:.2f} M params)",
        "",
        f"{'forward, 128 frames':24s} {'median ms':>10s} {'min ms':>8s} {'x eager':>8s}",
    ]
    for k, v in report["forward_detail"].items():
        lines.append(f"{k:24s} {v['median']:10.1f} {v['min']:8.1f} "
                     f"{report['forward_speedup_vs_eager'][k]:8.2f}")
    lines += ["", "sampler, s per 128-frame window (median)"]
    for name, row in report["sampler_s_per_window"].items():
        lines.append(f"  {name:10s} " + "  ".join(f"{k:>6s}: {v:6.2f}" for k, v in row.items()))
    g = report.get("guidance_iter_ms")
    lines += ["", f"guidance: {'—' if g is None else f'{g:.1f} ms'} per LM iteration "
              f"({report.get('guidance_note')})", "",
              f"{'streaming':10s} {'backend':8s} {'hop':>4s} {'steps':>5s} {'RTF':>6s} "
              f"{'RTF cpu':>7s} {'p50 s':>6s} {'p95 s':>6s} {'max s':>6s} {'win s':>6s}"]
    for name, s in report["streaming"].items():
        st = s["settings"]
        steps = f"{st['fast']['steps']}w" if st["fast"] else str(st["steps"])
        lines.append(f"{name:10s} {s['backend']:8s} {st['hop']:4d} {steps:>5s} {s['rtf']:6.2f} "
                     f"{s['rtf_cpu']:7.2f} {s['latency_p50_s']:6.2f} {s['latency_p95_s']:6.2f} "
                     f"{s['latency_max_s']:6.2f} {s['window_wall_s_median']:6.2f}")
    lines += ["", f"{'offline':10s} {'backend':8s} {'frames':>6s} {'steps':>5s} {'s':>7s} "
              f"{'frames/s':>9s} {'RTF':>6s}"]
    for r in report["offline"]:
        lines.append(f"{'':10s} {r['backend']:8s} {r['frames']:6d} {r['steps']:5d} "
                     f"{r['seconds']:7.2f} {r['frames_per_s']:9.1f} {r['rtf']:6.2f}")
    lines += ["", "memory: " + ", ".join(
        f"{k} {v:.0f}" for k, v in report["memory"].items() if v is not None)]
    if "accuracy" in report:
        acc = report["accuracy"]
        lines += ["", "accuracy, MPJPE mm (mean over clips): " + ", ".join(
            f"{k} {v:.1f} ({acc['relative_to_offline_30'].get(k, 0) * 100:+.1f} %)"
            for k, v in acc["mean_mpjpe_mm"].items())]
    for note in report.get("notes", []):
        lines.append(f"note: {note}")
    return "\n".join(lines)


def write_plot(report: dict[str, Any], path: str | Path) -> Path:
    """Forward ms per backend, streaming latency distributions, offline throughput (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    fw = report["forward_detail"]
    axes[0].bar(list(fw), [v["median"] for v in fw.values()], color="tab:blue")
    axes[0].set_ylabel("ms per 128-frame forward (median)")
    axes[0].set_title("denoiser forward")
    axes[0].tick_params(axis="x", rotation=30)
    for name, s in report["streaming"].items():
        lat = np.sort(s["latencies_s"])
        axes[1].plot(lat, np.linspace(0, 1, lat.size), label=f"{name} (RTF {s['rtf']:.2f})")
    axes[1].axvline(1.2, color="k", ls="--", lw=1, label="1.2 s target")
    axes[1].set_xscale("log")
    axes[1].set_xlabel("pose arrival → frame emitted, s (log)")
    axes[1].set_ylabel("fraction of frames")
    axes[1].set_title("streaming latency (demo bag, simulated 30 Hz)")
    axes[1].legend(fontsize=8)
    for backend in sorted({r["backend"] for r in report["offline"]}):
        rows = [r for r in report["offline"] if r["backend"] == backend]
        axes[2].plot([r["frames"] for r in rows], [r["frames_per_s"] for r in rows], "o-",
                     label=backend)
    axes[2].set_xlabel("sequence length, frames")
    axes[2].set_ylabel("frames per second")
    steps = report["offline"][0]["steps"] if report["offline"] else "?"
    axes[2].set_title(f"offline estimate ({steps} steps)")
    axes[2].legend(fontsize=8)
    m = report["machine"]
    fig.suptitle(f"{m['cpu_count']} CPUs, {m['torch_threads']} threads, load {m['load_avg']} "
                 f"— {report['model']['source']}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_json(report: dict[str, Any], path: str | Path) -> Path:
    """The report as indented JSON (non-finite floats as null)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(report), indent=2, default=str))
    return path


def main_from_args(json_path: str | None, quick: bool, checkpoint: str | None,
                   plot: str | None, **overrides: Any) -> int:
    """Shared body of `egoallo bench` and bench/bench_all.py."""
    settings = (BenchSettings.quick_settings(checkpoint=checkpoint, **overrides) if quick
                else BenchSettings(checkpoint=checkpoint, **overrides))
    report = run_bench(settings, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(format_table(report))
    if json_path:
        print(f"wrote {write_json(report, json_path)}")
    if plot:
        print(f"wrote {write_plot(report, plot)}")
    return 0
