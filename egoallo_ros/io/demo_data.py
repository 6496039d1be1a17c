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

"""Where the demo data is: one declaration for the demo, the replay and the benchmarks.

Kept apart from `io/bags.py` so the CLI can name it as a default without importing rosbags.
"""

from __future__ import annotations

from pathlib import Path

#: The embedded demo bag (a real Aria sample, Apache-2.0: data/demo/ATTRIBUTION.md). It lives in
#: the source checkout only, not in the wheel.
DEMO_BAG = Path(__file__).resolve().parents[2] / "data" / "demo" / "aria_sample.mcap"


def demo_bag() -> Path:
    """`DEMO_BAG`, or FileNotFoundError naming it and saying where it comes from."""
    if not DEMO_BAG.is_file():
        raise FileNotFoundError(f"the demo bag {DEMO_BAG} is missing: it ships with the source "
                                "checkout (data/demo/), not the wheel; pass a bag explicitly")
    return DEMO_BAG


#: The demo bag's CPF trajectory (`bags.read_cpf_trajectory(DEMO_BAG)`, `CpfTrajectory.save`d):
#: package data, so `egoallo bench` streams the same poses from a wheel. test_bench.py checks it
#: against the bag.
DEMO_CPF = Path(__file__).resolve().parents[1] / "assets" / "demo_cpf.npz"
