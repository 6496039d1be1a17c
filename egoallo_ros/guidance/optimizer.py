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

"""Entry point: the sampler's guidance hook (`make_guidance`) and a one-shot `guide`.

The hook gets x̂₀ (inner phase, every denoising step) or the final sample (post phase) and returns
it with body (and, in hand modes, hand) rotations replaced by the LM optimum; betas and contacts
pass through untouched, as in the reference.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from egoallo_ros.body.model import BodyModel
from egoallo_ros.guidance.lie import q2m
from egoallo_ros.guidance.observations import AriaWristObservations, HandObservations
from egoallo_ros.guidance.params import GuidanceParams, MODE_ALIASES, MODES
from egoallo_ros.guidance.problem import GuidanceProblem, NUM_BODY
from egoallo_ros.guidance.solver import LMResult, pinned_solver, solve_lm
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.state import DenoiseState

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def build_problem(body_model: BodyModel, T_world_cpf: Tensor, state: DenoiseState,
                  params: GuidanceParams, hands: HandObservations | None = None,
                  aria: AriaWristObservations | None = None,
                  floor_z: float = 0.0) -> GuidanceProblem:
    """The LM problem for a state (S, T, …) and the T output frames' world CPF poses (T, 7)."""
    return GuidanceProblem(
        body_model, T_world_cpf, state.betas, state.body_rotmats, state.contacts,
        state.hand_rotmats, params, hands=hands, aria=aria, dtype=_DTYPES[params.dtype],
        floor_z=floor_z)


def guide(body_model: BodyModel, T_world_cpf: Tensor, state: DenoiseState,
          params: GuidanceParams, hands: HandObservations | None = None,
          aria: AriaWristObservations | None = None,
          fixed_frames: int = 0, floor_z: float = 0.0) -> tuple[DenoiseState, LMResult]:
    """Run the LM on `state` and return the guided state (input dtype) and the LM history.

    The first `fixed_frames` frames stay as they are (`solver.pinned_solver`): their residuals
    still shape the others (streaming guides only the frames a window emits). `floor_z`: the
    floor's world height, for a height-gated skating term.
    """
    if not 0 <= fixed_frames <= state.body_rotmats.shape[1]:
        raise ValueError(f"fixed_frames must be in [0, {state.body_rotmats.shape[1]}], "
                         f"got {fixed_frames}")
    with torch.no_grad():
        problem = build_problem(body_model, T_world_cpf, state, params, hands, aria, floor_z)
        result = solve_lm(problem, linear_solver=pinned_solver(fixed_frames))
        R = q2m(result.quats).to(state.body_rotmats.dtype)  # unit quats (q_init or retracted)
        hand_rotmats = state.hand_rotmats
        if problem.optimize_hands:
            hand_rotmats = R[:, :, NUM_BODY:]
        guided = DenoiseState(state.betas, R[:, :, :NUM_BODY], state.contacts, hand_rotmats)
    return guided, result


def make_guidance(body_model: BodyModel, trajectory: CpfTrajectory, mode: str = "no_hands",
                  hands: HandObservations | None = None,
                  params: GuidanceParams | dict[str, GuidanceParams] | None = None,
                  aria: AriaWristObservations | None = None, skating: str = "horizontal"):
    """The sampler hook for a trajectory of N+1 CPF poses: frame i is aligned to pose i+1.

    `params` overrides the mode's defaults (`GuidanceParams.defaults(mode, phase, skating)`):
    one GuidanceParams for both phases (its max_iters is replaced per phase: 5 inner, 20 post)
    or a dict {"inner": ..., "post": ...}.
    """
    mode = MODE_ALIASES.get(mode, mode)
    if mode not in MODES:
        raise ValueError(f"unknown guidance mode {mode!r}; expected one of {MODES}")
    T_world_cpf = torch.from_numpy(np.asarray(trajectory.T_world_cpf, dtype=np.float64)[1:])

    def phase_params(phase: Literal["inner", "post"]) -> GuidanceParams:
        if params is None:
            return GuidanceParams.defaults(mode, phase, skating)
        if isinstance(params, dict):
            return params[phase]
        return replace(params, max_iters=GuidanceParams.defaults(mode, phase).max_iters)

    by_phase = {phase: phase_params(phase) for phase in ("inner", "post")}

    def guidance(state: DenoiseState, phase: Literal["inner", "post"]) -> DenoiseState:
        if state.body_rotmats.shape[1] != T_world_cpf.shape[0]:
            raise ValueError(f"state has {state.body_rotmats.shape[1]} frames, the trajectory "
                             f"gives {T_world_cpf.shape[0]} output frames")
        guided, _ = guide(body_model, T_world_cpf.to(state.body_rotmats.device), state,
                          by_phase[phase], hands=hands, aria=aria,
                          floor_z=trajectory.floor_z)
        return guided

    return guidance
