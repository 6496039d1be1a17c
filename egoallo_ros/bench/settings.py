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

"""What `egoallo bench` measures: the streaming variants and the run's settings."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from egoallo_ros.io.demo_data import DEMO_CPF
from egoallo_ros.pipeline.stream import StreamConfig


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
#: intra-op thread (two OpenMP threads collapse when the cores are shared), ONNX Runtime, 4
#: network calls per window after the first (the windowed defaults).
FAST_VARIANT = StreamVariant("fast", StreamConfig(hop=16, steps=10, warm_steps=4),
                             backend="onnx", threads=1)
#: The same without ONNX Runtime (what the short schedule alone gives).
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
    #: The input's CPF poses (a bag, a trajectory npz, ...: `io.inputs.load_trajectory`); by
    #: default the demo bag's, shipped in the package so the bench runs from a wheel.
    bag: Path = DEMO_CPF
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
