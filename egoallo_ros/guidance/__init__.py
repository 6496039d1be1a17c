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

"""Guidance: the reference's LM refinement of sampled bodies (§6.1), structured for O(T).

`make_guidance(body_model, trajectory, mode, hands, params)` gives the sampler's hook; `guide`
runs one solve. Residuals and analytic Jacobians live in `problem`, the banded block Cholesky in
`banded`, the LM loop in `solver`, dense autograd references in `dense`.
"""

from egoallo_ros.guidance.observations import (
    AriaWristObservations,
    HandDetection,
    HandObservations,
)
from egoallo_ros.guidance.optimizer import build_problem, guide, make_guidance
from egoallo_ros.guidance.params import GuidanceParams

__all__ = [
    "AriaWristObservations", "GuidanceParams", "HandDetection", "HandObservations",
    "build_problem", "guide", "make_guidance",
]
