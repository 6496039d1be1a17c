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
