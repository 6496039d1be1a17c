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

"""Levenberg–Marquardt with λ·I damping and jaxls-style step acceptance, batched over samples.

Each sample keeps its own λ and stops on its own; a finished sample's variables freeze while the
others iterate (what `vmap` over a while-loop does in the reference).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import torch
from torch import Tensor

from egoallo_ros.guidance.banded import BlockBanded
from egoallo_ros.guidance.params import GuidanceParams
from egoallo_ros.guidance.problem import Evaluation, GuidanceProblem, LinearSystem, Step

#: (linear system, λ (S,)) -> its step (δ, and δᵀr where inexact); swap in a dense solver for
#: references.
LinearSolver = Callable[[LinearSystem, Tensor], Step]


class LMSystem(Protocol):
    """What LM itself reads of a linearization: g = Jᵀr (S, T, J, 3)."""

    g: Tensor


SystemT = TypeVar("SystemT", bound=LMSystem)
SystemT_co = TypeVar("SystemT_co", bound=LMSystem, covariant=True)


class LMProblem(Protocol[SystemT_co]):
    """What LM needs of a problem (`GuidanceProblem`; the dense reference's wrapper)."""

    @property
    def params(self) -> GuidanceParams: ...

    @property
    def q_init(self) -> Tensor: ...

    def evaluate(self, quats: Tensor) -> Evaluation: ...

    def retract(self, quats: Tensor, delta: Tensor) -> Tensor: ...

    def linearize(self, ev: Evaluation) -> SystemT_co: ...


def banded_solver(system: LinearSystem, damping: Tensor) -> Step:
    """The structured O(T) solve."""
    return system.step(damping)


def _decouple(band: BlockBanded, fixed: int) -> None:
    """Cut the first `fixed` frames out of `band` in place: identity blocks, no coupling."""
    band.diag[:, :fixed] = torch.eye(band.diag.shape[-1], dtype=band.diag.dtype,
                                     device=band.diag.device)
    for off in (band.off1, band.off2):
        if off is not None:
            off[:, :fixed] = 0.0


def pinned_solver(fixed: int) -> LinearSolver:
    """The banded solve with the first `fixed` frames held where they are (δ = 0 there).

    Why: a streamed window guides only the frames it emits; the frames before them are already
    published and must not move, yet their residuals (smoothness, velocity, skate across the
    seam) must still pull the new frames. Dropping their rows and columns from JᵀJ and g gives
    exactly the reduced normal equations of the free frames, so LM's predicted decrease stays
    consistent. Edits the system in place (it is rebuilt every iteration).
    """
    def solve(system: LinearSystem, damping: Tensor) -> Step:
        if fixed > 0:
            system.g[:, :fixed] = 0.0
            for band in (system.coupled, system.chains):
                if band is not None:
                    _decouple(band, fixed)
        return system.step(damping)

    return solve


@dataclass
class LMResult:
    """Optimized quats (S, T, J, 4) and the per-iteration history.

    costs (iters + 1, S): cost after each iteration (index 0 = initial); proposed (iters, S):
    the cost of each proposed step; accepted (iters, S) bool; lambdas (iters, S): λ used.
    """

    quats: Tensor
    costs: Tensor
    proposed: Tensor
    accepted: Tensor
    lambdas: Tensor
    iterations: int


def _select(mask: Tensor, a: Tensor, b: Tensor) -> Tensor:
    return torch.where(mask.reshape(mask.shape + (1,) * (a.dim() - 1)), a, b)


def solve_lm(problem: GuidanceProblem, max_iters: int | None = None,
             linear_solver: LinearSolver = banded_solver,
             callback: Callable[[int, Evaluation, LinearSystem, Tensor], None] | None = None,
             ) -> LMResult:
    """Minimize the problem's cost from its initial pose.

    Per iteration: linearize, solve (JᵀJ + λI)δ = −Jᵀr, evaluate q ⊗ exp(δ), accept when the
    step quality (actual / predicted decrease) ≥ threshold; λ ← λ/f on accept, λ·f otherwise,
    clipped to [λ_min, λ_max]. Termination: relative cost change, gradient (from a start step)
    and step-size tolerances, as jaxls's TerminationConfig [its exact checks are unverified].
    """
    return solve_lm_with(problem, max_iters, linear_solver, callback)


def solve_lm_with(problem: LMProblem[SystemT], max_iters: int | None,
                  linear_solver: Callable[[SystemT, Tensor], Step],
                  callback: Callable[[int, Evaluation, SystemT, Tensor], None] | None = None,
                  ) -> LMResult:
    """`solve_lm` for any problem and its own kind of linear system (the dense reference)."""
    P = problem.params
    iters = P.max_iters if max_iters is None else max_iters
    quats = problem.q_init
    ev = problem.evaluate(quats)
    cost = ev.cost
    S = cost.shape[0]
    lam = torch.full((S,), P.lambda_initial, dtype=cost.dtype, device=cost.device)
    active = torch.ones(S, dtype=torch.bool, device=cost.device)
    costs, proposed, accepted, lambdas = [cost], [], [], []
    done_iters = 0
    for it in range(iters):
        system = problem.linearize(ev)
        if it >= P.gradient_tolerance_start_step:
            grad_max = system.g.reshape(S, -1).abs().amax(-1)
            active = active & (grad_max >= P.gradient_tolerance)
        if not bool(active.any()):
            break
        step = linear_solver(system, lam)
        delta = step.delta
        if callback is not None:
            callback(it, ev, system, delta)
        # Linearized cost ‖r + Jδ‖² = ‖r‖² + 2 gᵀδ + δᵀJᵀJδ; with (JᵀJ + λI)δ = −g − ρ
        # (ρ the solve's residual, 0 when exact), δᵀJᵀJδ = −gᵀδ − λ‖δ‖² − δᵀρ, which saves a
        # banded mat-vec per iteration.
        S_ = delta.reshape(S, -1)
        g_delta = (system.g.reshape(S, -1) * S_).sum(-1)
        predicted = cost + g_delta - lam * S_.square().sum(-1)
        if step.residual_dot is not None:  # an inexact solve (conjugate gradients)
            predicted = predicted - step.residual_dot
        new_quats = problem.retract(quats, delta)
        ev_new = problem.evaluate(new_quats)
        new_cost = ev_new.cost
        denom = torch.clamp(predicted - cost, max=-1e-30)
        quality = (new_cost - cost) / denom
        accept = active & torch.isfinite(new_cost) & (quality >= P.step_quality_min)
        step_norm = S_.norm(dim=-1)
        x_norm = quats.reshape(S, -1).norm(dim=-1)
        rel_change = (cost - new_cost).abs() / cost.clamp_min(1e-30)
        lambdas.append(lam)
        lam = torch.where(accept, lam / P.lambda_factor, lam * P.lambda_factor)
        lam = lam.clamp(P.lambda_min, P.lambda_max)
        lam = torch.where(active, lam, lambdas[-1])
        if bool(accept.all()):
            quats, ev = new_quats, ev_new
        elif bool(accept.any()):
            quats = _select(accept, new_quats, quats)
            ev = problem.evaluate(quats)
        cost = torch.where(accept, new_cost, cost)
        costs.append(cost)
        proposed.append(new_cost)
        accepted.append(accept)
        done_iters = it + 1
        converged = accept & ((rel_change < P.cost_tolerance)
                              | (step_norm < P.parameter_tolerance
                                 * (x_norm + P.parameter_tolerance)))
        active = active & ~converged
        if not bool(active.any()):
            break
    stack = (lambda xs: torch.stack(xs) if xs else cost.new_zeros(0, S))
    return LMResult(quats, torch.stack(costs), stack(proposed),
                    torch.stack(accepted) if accepted else torch.zeros(0, S, dtype=torch.bool),
                    stack(lambdas), done_iters)
