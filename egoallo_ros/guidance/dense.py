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

"""Dense references for the structured solver: autograd Jacobians and a dense (T·n)² solve.

Only for tests and benchmarks at small T: the Jacobian here comes from `torch.func.jacfwd` of
the same residuals, so comparing against it checks every analytic block in `problem.py`, and
the dense Cholesky checks the banded one. Memory is O((T·n)²), time O((T·n)³).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from egoallo_ros.guidance.problem import Evaluation, GuidanceProblem, LinearSystem, Step
from egoallo_ros.guidance.solver import LMResult, solve_lm_with


@dataclass
class DenseSystem:
    """JᵀJ (S, N, N) and g (S, T, J, 3), N = T·J·3 in (frame, joint, axis) order."""

    H: Tensor
    g: Tensor

    def solve(self, damping: Tensor) -> Tensor:
        N = self.H.shape[-1]
        eye = torch.eye(N, dtype=self.H.dtype, device=self.H.device)
        A = self.H + damping.reshape(-1, 1, 1) * eye
        L, _ = torch.linalg.cholesky_ex(A)
        x = torch.cholesky_solve(-self.g.reshape(self.g.shape[0], N, 1), L)
        return x.reshape(self.g.shape)


def autograd_system(problem: GuidanceProblem, quats: Tensor) -> DenseSystem:
    """Dense JᵀJ and Jᵀr at `quats` with J = ∂r(q ⊗ exp(δ))/∂δ at δ = 0 by forward-mode AD."""
    S, T, J, _ = quats.shape
    N = T * J * 3

    with torch.inference_mode(False), torch.enable_grad():
        q = quats.clone()  # a normal tensor even when called under inference mode

        def residuals(delta: Tensor) -> Tensor:
            return problem.evaluate(problem.retract(q, delta.reshape(S, T, J, 3))) \
                .residual_vector()

        zero = q.new_zeros(S, N)
        Jfull = torch.func.jacfwd(residuals)(zero)  # (S, m, S, N)
        r = residuals(zero)
    idx = torch.arange(S, device=quats.device)
    Jac = Jfull[idx, :, idx, :]  # (S, m, N)
    H = Jac.transpose(-1, -2) @ Jac
    g = (Jac.transpose(-1, -2) @ r[..., None])[..., 0]
    return DenseSystem(H.detach(), g.detach().reshape(S, T, J, 3))


class DenseProblem:
    """A GuidanceProblem whose linearization is dense (autograd or densified analytic)."""

    def __init__(self, problem: GuidanceProblem,
                 jacobian: Literal["autograd", "structured"] = "autograd") -> None:
        self.problem = problem
        self.jacobian = jacobian
        self.params = problem.params
        self.q_init = problem.q_init

    def evaluate(self, quats: Tensor) -> Evaluation:
        return self.problem.evaluate(quats)

    def retract(self, quats: Tensor, delta: Tensor) -> Tensor:
        return self.problem.retract(quats, delta)

    def linearize(self, ev: Evaluation) -> DenseSystem:
        if self.jacobian == "autograd":
            return autograd_system(self.problem, ev.quats)
        system: LinearSystem = self.problem.linearize(ev)
        return DenseSystem(system.to_dense(), system.g)


def solve_lm_dense(problem: GuidanceProblem,
                   jacobian: Literal["autograd", "structured"] = "autograd",
                   max_iters: int | None = None) -> LMResult:
    """The same LM with a dense linear system (reference / baseline)."""
    return solve_lm_with(DenseProblem(problem, jacobian), max_iters,
                         lambda system, lam: Step(system.solve(lam)))
