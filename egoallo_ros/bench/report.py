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

"""The report as a table (stdout), a plot (PNG) and JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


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
