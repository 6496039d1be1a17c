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

"""The whole `egoallo bench` run: every part measured side by side, into one report."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, replace
import math
import resource
import sys
import time
import tracemalloc
from typing import Any

import torch

from egoallo_ros.bench.guidance import bench_guidance
from egoallo_ros.bench.machine import machine_info, peak_rss_mb, reset_peak_rss
from egoallo_ros.bench.models import bench_forward, bench_sampler, load_model, make_backends
from egoallo_ros.bench.offline import bench_accuracy, bench_offline
from egoallo_ros.bench.report import format_table, write_json, write_plot
from egoallo_ros.bench.settings import BenchSettings, FAST_VARIANT
from egoallo_ros.bench.streaming import make_estimator, prefix_of, simulate_stream
from egoallo_ros.io.trajectory import CpfTrajectory


def bench_trajectory(settings: BenchSettings) -> CpfTrajectory:
    """The CPF poses the bench streams (`settings.bag`: any input `load_trajectory` reads)."""
    from egoallo_ros.io.inputs import load_trajectory

    return load_trajectory(settings.bag)


def run_bench(settings: BenchSettings, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Measure everything `settings` asks for; returns the JSON-able report."""
    if settings.threads:
        torch.set_num_threads(settings.threads)
    from egoallo_ros.body.model import BodyModel

    t_start = time.perf_counter()
    report: dict[str, Any] = {"machine": machine_info(), "settings": settings_dict(settings)}
    model, source = load_model(settings)
    report["model"] = {"source": source, "params": sum(p.numel() for p in model.parameters()),
                       "config": asdict(model.config)}
    body_model = BodyModel.load()
    traj = bench_trajectory(settings)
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
        can_reset = reset_peak_rss()
        seconds = min(settings.stream_seconds or math.inf, variant.max_seconds or math.inf)
        result = simulate_stream(make_estimator(variant, backends, body_model),
                                 prefix_of(traj, None if math.isinf(seconds) else seconds))
        torch.set_num_threads(best_threads)
        result["backend"] = variant.backend if variant.backend in backends else "eager"
        stream = variant.stream
        result["settings"] = {"hop": stream.hop,
                              "steps": stream.warm_steps if stream.warm_start else stream.steps,
                              "threads": variant.threads or default_threads,
                              "window": stream.window,
                              "fast": asdict(stream.fast) if stream.warm_start else None}
        report["streaming"][variant.name] = result
        memory[f"stream_{variant.name}_peak_rss_mb"] = peak_rss_mb() if can_reset else None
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

    can_reset = reset_peak_rss()
    report["offline"] = bench_offline(backends, body_model, traj, settings.offline_lengths,
                                      settings.offline_steps)
    memory["offline_peak_rss_mb"] = peak_rss_mb() if can_reset else None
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


def settings_dict(settings: BenchSettings) -> dict[str, Any]:
    d = asdict(settings)
    d["bag"] = str(settings.bag)
    d["accuracy_clips"] = [str(c) for c in settings.accuracy_clips]
    return d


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
