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

"""Benchmarks of the whole estimator, measured side by side in one run (`egoallo bench`).

Why side by side: the machines this runs on are small and often shared, so absolute times drift
by factors between runs; only ratios measured in the same run (calls interleaved round-robin,
best and median of several) are comparable. Absolute numbers are written too, with the machine
(CPU count, torch threads, load average) so a reader can judge them.

Measured: the denoiser forward on one 128-frame window per backend (eager, ONNX Runtime,
torch.compile), the sampler per window at 30/10/5 steps and the warm-started fast window,
guidance per LM iteration, streaming latency and real-time factor on the demo bag's CPF poses
(at their recorded 30 Hz pacing in simulated time), offline `estimate` throughput against
sequence length, and peak memory. Optionally, accuracy of the streaming settings against the
full 30-step offline sampler on clips with ground truth.

One concern per module: `settings` (variants, `BenchSettings`), `machine` (machine info, peak
memory, interleaved timing), `models` (backends, forward, sampler), `guidance`, `streaming`
(simulated-time streaming), `offline` (throughput, accuracy), `hands` (the hand pipeline),
`gpu` (the network on an accelerator), `report` (table, plot, JSON) and `run` (the whole run).
Everything it reads ships in the package (the demo's CPF poses: `io.demo_data.DEMO_CPF`), so
`egoallo bench` runs from an installed wheel; `bench/*.py` are thin scripts over it.
"""

from egoallo_ros.bench.run import main_from_args, run_bench
from egoallo_ros.bench.settings import BenchSettings, REQUIRED_KEYS
from egoallo_ros.bench.streaming import simulate_stream

__all__ = ["BenchSettings", "REQUIRED_KEYS", "main_from_args", "run_bench", "simulate_stream"]
