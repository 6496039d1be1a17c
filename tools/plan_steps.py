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

"""Optimizer steps that fit a training budget, from a short probe run's trainlog.csv.

A cosine cycle must know its length in steps, and this project's machines differ by 3-4x in
speed from one session to the next, so the training scripts measure before they plan.

    python3 tools/plan_steps.py PROBE/trainlog.csv MINUTES   # prints the steps (>= 100)
"""

import csv
import sys


def plan_steps(trainlog: str, minutes: float) -> int:
    """90 % of `minutes` at the probe's seconds per step (its first logged step excluded)."""
    with open(trainlog, newline="") as f:
        rows = list(csv.DictReader(f))
    if len(rows) < 2:
        raise SystemExit(f"plan_steps: {trainlog} has fewer than two logged steps")
    first, last = rows[0], rows[-1]
    per_step = (float(last["elapsed_s"]) - float(first["elapsed_s"])) / max(
        int(last["step"]) - int(first["step"]), 1)
    return max(100, int(0.9 * 60 * minutes / per_step))


if __name__ == "__main__":
    print(plan_steps(sys.argv[1], float(sys.argv[2])))
