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

"""Guidance optimizer: analytic Jacobians, the banded solver, LM behaviour, and the sampler hook.

Uses the shipped body model when it exists, else a synthetic SMPL-H-layout npz written here.
Everything runs on one CPU thread in well under a minute.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from egoallo_ros.body.model import BodyModel, T_world_root_from_cpf
from egoallo_ros.geometry import (
    matrix_to_quat,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    se3_compose,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
)
from egoallo_ros.guidance.banded import block_jacobi_pcg, BlockBanded, PENTADIAGONAL_MIN_BLOCK
from egoallo_ros.guidance.dense import autograd_system, solve_lm_dense
from egoallo_ros.guidance.lie import q2m, qmul, se3_jl_inv, so3_jl_inv, so3_jr_inv
from egoallo_ros.guidance.observations import AriaWristObservations, HandObservations
from egoallo_ros.guidance.optimizer import build_problem, guide, make_guidance
from egoallo_ros.guidance.params import GuidanceParams
from egoallo_ros.guidance.solver import solve_lm
from egoallo_ros.guidance.synthetic import (
    Clip,
    clip_hand_observations,
    load_body_model,
    make_clip,
    write_synthetic_body_model,
)
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.model.state import DenoiseState

FEET = [6, 7, 9, 10]


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> BodyModel:
    return load_body_model(tmp_path_factory.mktemp("body"))


def _aria(T: int, seed: int = 1) -> AriaWristObservations:
    g = torch.Generator().manual_seed(seed)
    return AriaWristObservations(
        torch.rand(T, 2, generator=g) > 0.2, 0.6 + 0.4 * torch.rand(T, 2, generator=g),
        0.3 * torch.randn(T, 2, 3, generator=g), 0.3 * torch.randn(T, 2, 3, generator=g),
        torch.randn(T, 2, 3, generator=g))


def _hands_with_gaps(model: BodyModel, clip: Clip) -> HandObservations:
    hands = clip_hand_observations(model, clip)
    hands.detected[2, 0] = False  # a missed left hand
    hands.has_keypoints[3, 1] = False  # a detection without keypoints
    return hands


def _skate(problem, quats: torch.Tensor) -> torch.Tensor:
    """Mean per-frame foot displacement (S,) — the clips' feet are in contact throughout."""
    _, p = problem.forward_kinematics(quats)
    pf = p[:, :, FEET]
    return (pf[:, 1:] - pf[:, :-1]).norm(dim=-1).mean((1, 2))


def _mpjpe(problem, quats: torch.Tensor, gt_quats: torch.Tensor) -> torch.Tensor:
    _, p = problem.forward_kinematics(quats)
    _, pg = problem.forward_kinematics(gt_quats)
    return (p - pg).norm(dim=-1).mean((1, 2))


# --------------------------------------------------------------------------------------------
# Building blocks


def test_lie_jacobians_match_autograd() -> None:
    torch.manual_seed(0)
    for scale in (1e-5, 0.4, 2.0):
        phi = torch.randn(3, dtype=torch.float64)
        phi = phi / phi.norm() * scale
        right = torch.func.jacfwd(lambda e: so3_log(quat_multiply(so3_exp(phi), so3_exp(e))))
        left = torch.func.jacfwd(lambda e: so3_log(quat_multiply(so3_exp(e), so3_exp(phi))))
        zero = torch.zeros(3, dtype=torch.float64)
        torch.testing.assert_close(right(zero), so3_jr_inv(phi))
        torch.testing.assert_close(left(zero), so3_jl_inv(phi))
        xi = torch.cat((torch.randn(3, dtype=torch.float64), phi))
        se3 = torch.func.jacfwd(lambda e: se3_log(se3_compose(se3_exp(e), se3_exp(xi))))
        torch.testing.assert_close(se3(torch.zeros(6, dtype=torch.float64)), se3_jl_inv(xi))
    a = quat_normalize(torch.randn(6, 4, dtype=torch.float64))
    b = quat_normalize(torch.randn(6, 4, dtype=torch.float64))
    torch.testing.assert_close(qmul(a, b), quat_multiply(a, b))
    torch.testing.assert_close(q2m(a), quat_to_matrix(a))


@pytest.mark.parametrize("T,n,bandwidth,group,band2_vars", [
    (9, 5, 2, None, None), (10, 3, 1, None, None), (7, 4, 2, 3, None), (1, 3, 2, None, None),
    (2, 6, 2, None, None), (13, 3, 1, 4, None),
    (5, PENTADIAGONAL_MIN_BLOCK, 2, None, None),  # block-pentadiagonal: band 2 on every var
    (6, PENTADIAGONAL_MIN_BLOCK, 2, None, [1, 4, 5, 90]),  # … on some (the velocity term's)
    (4, PENTADIAGONAL_MIN_BLOCK, 2, None, []),  # … on none: block-tridiagonal, stored as band 2
    (6, PENTADIAGONAL_MIN_BLOCK, 2, None, [92, 93, 94, 95]),  # … on the last ones (also as a
    (7, 10, 2, None, [7, 8, 9]),                              # tail-only second band)
])
def test_banded_solve_matches_dense(T: int, n: int, bandwidth: int, group: int | None,
                                    band2_vars: list[int] | None) -> None:
    torch.manual_seed(T * n)
    B = 2
    N = T * n
    # A random SPD matrix with the band structure: Σ over windows of (w frames) of JᵀJ; the
    # three-frame windows only act on `band2_vars` of their first and last frame.
    H = torch.zeros(B, N, N, dtype=torch.float64)
    for t in range(T):
        w = min(bandwidth + 1, T - t)
        Jw = torch.randn(B, n + 2, w * n, dtype=torch.float64)
        if band2_vars is not None:
            Jw[:, :, 2 * n:] = 0
            if w == 3:
                Jw2 = torch.zeros(B, n + 2, w * n, dtype=torch.float64)
                for v in band2_vars:
                    Jw2[:, :, [v, 2 * n + v]] = torch.randn(B, n + 2, 2, dtype=torch.float64)
                Jw = torch.cat((Jw, Jw2), dim=1)
        H[:, t * n:(t + w) * n, t * n:(t + w) * n] += Jw.mT @ Jw
    H4 = H.reshape(B, T, n, T, n)
    t = torch.arange(T)
    band = BlockBanded(H4[:, t, :, t].transpose(0, 1),
                       H4[:, t[1:], :, t[:-1]].transpose(0, 1),
                       H4[:, t[2:], :, t[:-2]].transpose(0, 1) if bandwidth == 2 else None)
    torch.testing.assert_close(band.to_dense(), H)
    x = torch.randn(B, T, n, dtype=torch.float64)
    torch.testing.assert_close(band.matvec(x).reshape(B, N), (H @ x.reshape(B, N, 1))[..., 0])
    lam = torch.tensor([1e-3, 0.5], dtype=torch.float64)
    rhs = torch.randn(B, T, n, dtype=torch.float64)
    ref = torch.linalg.solve(H + lam[:, None, None] * torch.eye(N, dtype=torch.float64),
                             rhs.reshape(B, N, 1))[..., 0]
    torch.testing.assert_close(band.solve(rhs, lam, group=group).reshape(B, N), ref)
    if group is None:  # small enough for the dense path: check the banded ones too
        for lapack in (True, False):
            torch.testing.assert_close(
                band.solve(rhs, lam, dense=False, lapack=lapack).reshape(B, N), ref)
    if band2_vars and band2_vars == list(range(n - len(band2_vars), n)):
        m = len(band2_vars)
        tail = BlockBanded(band.diag, band.off1, band.off2[:, :, -m:, -m:])
        torch.testing.assert_close(tail.to_dense(), H)
        torch.testing.assert_close(tail.matvec(x).reshape(B, N), (H @ x.reshape(B, N, 1))[..., 0])
        torch.testing.assert_close(tail.solve(rhs, lam, group=group).reshape(B, N), ref)
        for lapack in (True, False):
            torch.testing.assert_close(
                tail.solve(rhs, lam, dense=False, lapack=lapack).reshape(B, N), ref)


def test_banded_solve_flags_indefinite_systems_with_nan() -> None:
    # The LM rejects a step whose solve is NaN: the dense and LAPACK paths give NaN (not an
    # error), and only for the batch entry whose system is indefinite.
    torch.manual_seed(0)
    T, n = 5, PENTADIAGONAL_MIN_BLOCK
    diag = torch.eye(n).repeat(2, T, 1, 1)
    diag[1, 3, 7, 7] = -1.0
    band = BlockBanded(diag, torch.zeros(2, T - 1, n, n), torch.zeros(2, T - 2, n, n))
    rhs = torch.randn(2, T, n)
    for dense in (True, False):
        x = band.solve(rhs, 0.0, dense=dense, lapack=True)
        torch.testing.assert_close(x[0], rhs[0])
        assert torch.isnan(x[1]).any()


def _random_banded(B: int, T: int, n: int, m: int, coupling: float) -> BlockBanded:
    """A random SPD block-banded system with two groups of variables per frame.

    The first n − m variables have bandwidth 1, the last m bandwidth 2; terms within a frame
    couple the two groups, `coupling` times as strong as their own.
    """
    N, s = T * n, n - m
    H = torch.eye(N, dtype=torch.float64).repeat(B, 1, 1)
    frames = torch.arange(T)
    for t in range(T):
        for cols, scale in (
                ([f * n + v for f in frames[t:t + 2] for v in range(s)], 1.0),
                ([f * n + v for f in frames[t:t + 3] for v in range(s, n)], 1.0),
                ([t * n + v for v in range(n)], coupling)):
            Jt = scale * torch.randn(B, len(cols), len(cols), dtype=torch.float64)
            idx = torch.tensor(cols)
            H[:, idx[:, None], idx[None, :]] += Jt.mT @ Jt
    H4 = H.reshape(B, T, n, T, n)
    return BlockBanded(H4[:, frames, :, frames].transpose(0, 1),
                       H4[:, frames[1:], :, frames[:-1]].transpose(0, 1),
                       H4[:, frames[2:], :, frames[:-2]].transpose(0, 1)[..., s:, s:])


def test_block_jacobi_pcg_solves_the_whole_system() -> None:
    torch.manual_seed(1)
    B, T, n, m = 2, 12, 20, 8
    band = _random_banded(B, T, n, m, coupling=0.3)
    H = band.to_dense()
    lam = torch.tensor([1e-3, 0.5], dtype=torch.float64)
    rhs = torch.randn(B, T, n, dtype=torch.float64)
    ref = torch.linalg.solve(H + lam[:, None, None] * torch.eye(T * n, dtype=torch.float64),
                             rhs.reshape(B, -1, 1))[..., 0].reshape(B, T, n)
    # Sub-systems and their factors are the dense matrix's.
    for group in (slice(0, 5), slice(9, 16), slice(n - m, n)):  # bandwidth 1, mixed, 2
        sub = band.restrict(group)
        flat = (torch.arange(T)[:, None] * n + torch.arange(n)[group]).reshape(-1)
        torch.testing.assert_close(sub.to_dense(), H[:, flat][:, :, flat])
        solve = sub.factor(lam)
        for _ in range(2):
            r = torch.randn(B, T, group.stop - group.start, dtype=torch.float64)
            torch.testing.assert_close(solve(r), sub.solve(r, lam))
    groups = [slice(0, n - m), slice(n - m, n)]
    x, _ = block_jacobi_pcg(band, rhs, lam, groups, rtol=1e-13, max_iters=200)
    torch.testing.assert_close(x, ref, atol=1e-9, rtol=1e-9)
    # One group holding every variable: the preconditioner is the inverse, one step solves it.
    x1, _ = block_jacobi_pcg(band, rhs, lam, [slice(0, n)], rtol=1e-13, max_iters=1)
    torch.testing.assert_close(x1, ref, atol=1e-9, rtol=1e-9)
    # Weakly coupled groups converge in a few steps, strongly coupled ones take more.

    def residual(system: BlockBanded) -> float:
        x, r = block_jacobi_pcg(system, rhs, lam, groups, rtol=0.0, max_iters=3)
        # the residual CG carries is the true one, up to rounding
        torch.testing.assert_close(r, rhs - system.matvec(x) - lam[:, None, None] * x)
        return float(r.norm() / rhs.norm())
    assert residual(_random_banded(B, T, n, m, 0.05)) < 1e-6
    assert residual(_random_banded(B, T, n, m, 3.0)) > 0.1
    # An indefinite group gives NaN for that entry only (the LM rejects the step).
    bad = BlockBanded(band.diag.clone(), band.off1, band.off2)
    bad.diag[1, 4, 2, 2] = -1e3
    xb, _ = block_jacobi_pcg(bad, rhs, lam, groups, rtol=1e-13, max_iters=50)
    assert bool(torch.isfinite(xb[0]).all()) and bool(torch.isnan(xb[1]).any())


def test_reprojection_steps_match_the_exact_solve(model: BodyModel) -> None:
    # The hands' reprojection systems go to conjugate gradients; their steps must stay those of
    # the exact solve in all but rounding, and LM then reaches the same cost.
    clip = make_clip(model, 48, S=2, arm_noise=0.2, hand_noise=0.2, seed=5)
    hands = clip_hand_observations(model, clip)
    params = replace(GuidanceParams.defaults("hamer_reproj2", "post"), cost_tolerance=0.0,
                     parameter_tolerance=0.0, gradient_tolerance=0.0)
    problem = build_problem(model, clip.T_world_cpf, clip.init, params, hands=hands)
    system = problem.linearize(problem.evaluate(problem.q_init))
    assert len(system.groups) == 3  # left hand, right hand, body
    lam = torch.tensor([0.1, 1e-4])
    exact = system.solve(lam, exact=True)

    def model_decrease(x: torch.Tensor) -> torch.Tensor:  # −(gᵀx + ½ xᵀ(JᵀJ + λI)x)
        S = x.shape[0]
        return -((system.g * x).reshape(S, -1).sum(-1) + 0.5 * system.quadratic(x)
                 + 0.5 * lam * x.reshape(S, -1).square().sum(-1))
    step = system.step(lam)
    assert step.residual_dot is not None and system.step(lam, exact=True).residual_dot is None
    # δᵀJᵀJδ from CG's residual is the mat-vec's.
    d = step.delta.reshape(2, -1)
    curvature = -(system.g.reshape(2, -1) * d).sum(-1) - lam * d.square().sum(-1) \
        - step.residual_dot
    torch.testing.assert_close(curvature, system.quadratic(step.delta), rtol=1e-4, atol=0)
    ratio = model_decrease(step.delta) / model_decrease(exact)
    assert bool((ratio > 0.999).all()) and bool((ratio < 1.0 + 1e-4).all())
    cg = solve_lm(problem, max_iters=10)
    ref = solve_lm(problem, max_iters=10,
                   linear_solver=lambda system, lam: system.step(lam, exact=True))
    torch.testing.assert_close(cg.costs[-1], ref.costs[-1], rtol=1e-3, atol=0)
    assert float(cg.costs[-1].max()) < 0.5 * float(cg.costs[0].min())


def test_forward_kinematics_matches_body_model(model: BodyModel) -> None:
    clip = make_clip(model, 6, S=2, hand_noise=0.2)
    hands = clip_hand_observations(model, clip)
    problem = build_problem(model, clip.T_world_cpf, clip.init,
                            GuidanceParams.defaults("hamer_wrist"), hands=hands)
    q = problem.q_init
    R, p = problem.forward_kinematics(q)
    shaped = model.with_shape(clip.init.betas.mean(1, keepdim=True))
    root = T_world_root_from_cpf(shaped, q, clip.T_world_cpf.float().expand(2, 6, 7))
    posed = shaped.with_pose(root, q)
    torch.testing.assert_close(p, posed.Ts_world_joint[..., 4:], atol=2e-5, rtol=0)
    torch.testing.assert_close(matrix_to_quat(R), quat_normalize(posed.Ts_world_joint[..., :4]),
                               atol=2e-5, rtol=0)


# --------------------------------------------------------------------------------------------
# The structured linearization and solve against a dense autograd reference


@pytest.mark.parametrize("mode", ["no_hands", "hamer_wrist", "hamer_reproj2", "aria_hamer"])
def test_dense_reference_takes_the_same_steps(model: BodyModel, mode: str) -> None:
    # Forward-mode autograd over all T·J·3 directions is the slow part: keep the hand modes
    # (153 variables per frame) to one sample and 4 frames; body-only checks the batching.
    T, S, iters = (6, 2, 3) if mode == "no_hands" else (4, 1, 2)
    clip = make_clip(model, T, S=S, arm_noise=0.2, hand_noise=0.2)
    hands = _hands_with_gaps(model, clip)
    params = replace(GuidanceParams.defaults(mode, "post"), dtype="float64")
    problem = build_problem(model, clip.T_world_cpf, clip.init, params, hands=hands,
                            aria=_aria(T))
    # JᵀJ and Jᵀr: analytic banded blocks vs forward-mode autograd of the residual vector.
    ev = problem.evaluate(problem.q_init)
    system = problem.linearize(ev)
    dense = autograd_system(problem, problem.q_init)
    scale = dense.H.abs().max()
    torch.testing.assert_close(system.to_dense() / scale, dense.H / scale, atol=1e-10, rtol=0)
    torch.testing.assert_close(system.g, dense.g, atol=1e-9 * dense.g.abs().max(), rtol=0)
    lam = torch.tensor([0.1, 1e-4], dtype=torch.float64)[:S]
    torch.testing.assert_close(system.solve(lam, exact=True), dense.solve(lam),
                               atol=1e-9, rtol=1e-9)
    # Whole LM runs agree step for step (with the exact solve: reprojection's is inexact).
    ours = solve_lm(problem, max_iters=iters,
                    linear_solver=lambda system, lam: system.step(lam, exact=True))
    ref = solve_lm_dense(problem, "autograd", max_iters=iters)
    assert torch.equal(ours.accepted, ref.accepted)
    torch.testing.assert_close(ours.costs, ref.costs, rtol=1e-9, atol=0)
    torch.testing.assert_close(ours.quats, ref.quats, atol=1e-9, rtol=0)


# --------------------------------------------------------------------------------------------
# LM behaviour


@pytest.mark.parametrize("mode", ["no_hands", "hamer_wrist", "hamer_reproj2"])
def test_cost_never_increases_on_accepted_steps(model: BodyModel, mode: str) -> None:
    clip = make_clip(model, 16, S=2, arm_noise=0.2, hand_noise=0.2, seed=3)
    hands = clip_hand_observations(model, clip)
    params = replace(GuidanceParams.defaults(mode, "post"), cost_tolerance=0.0,
                     parameter_tolerance=0.0, gradient_tolerance=0.0)
    result = solve_lm(build_problem(model, clip.T_world_cpf, clip.init, params, hands=hands))
    assert result.iterations == 20
    costs = result.costs
    assert bool((costs[1:] <= costs[:-1]).all())
    acc = result.accepted
    assert bool((result.proposed[acc] < costs[:-1][acc]).all())
    assert bool((costs[1:][~acc] == costs[:-1][~acc]).all())  # rejected steps change nothing
    assert bool(acc[0].all()) and float(costs[-1].max()) < 0.5 * float(costs[0].min())


def test_skating_falls_and_gt_error_does_not_grow(model: BodyModel) -> None:
    T = 48
    clip = make_clip(model, T, S=2, skate=0.15, seed=1)
    params = GuidanceParams.defaults("no_hands", "post")
    problem = build_problem(model, clip.T_world_cpf, clip.init, params)
    gt = clip.gt_quats[None, :, :21].expand(2, T, 21, 4).to(problem.q_init)
    guided, _ = guide(model, clip.T_world_cpf, clip.init, params)
    q = matrix_to_quat(guided.body_rotmats)
    skate0, skate1 = _skate(problem, problem.q_init), _skate(problem, q)
    assert float(_skate(problem, gt).max()) < 1e-5  # the GT feet are planted
    assert bool((skate0 > 0.015).all())
    assert bool((skate1 < skate0 / 8).all()), (skate0, skate1)
    err0, err1 = _mpjpe(problem, problem.q_init, gt), _mpjpe(problem, q, gt)
    assert bool((err1 <= err0).all()), (err0, err1)
    # Guidance leaves the inputs it does not optimize alone.
    assert torch.equal(guided.betas, clip.init.betas)
    assert torch.equal(guided.contacts, clip.init.contacts)
    assert torch.equal(guided.hand_rotmats, clip.init.hand_rotmats)


def test_height_gate_lets_lifted_feet_go(model: BodyModel) -> None:
    T = 48
    clip = make_clip(model, T, S=2, skate=0.15, seed=1)
    plain = GuidanceParams.defaults("no_hands", "post")
    gated = replace(plain, skate_height_gate=True)
    problem = build_problem(model, clip.T_world_cpf, clip.init, plain)
    _, p0 = problem.forward_kinematics(problem.q_init)
    z = p0[:, :, FEET, 2]  # the clip's feet hover 6-17 cm above z = 0
    skate0 = _skate(problem, problem.q_init)

    def run(floor_z: float):
        gp = build_problem(model, clip.T_world_cpf, clip.init, gated, floor_z=floor_z)
        guided, _ = guide(model, clip.T_world_cpf, clip.init, gated, floor_z=floor_z)
        return gp.contact_pair, _skate(problem, matrix_to_quat(guided.body_rotmats))

    # Every foot below the floor: the reference's term, the same guidance.
    pair, skate = run(float(z.max()) + 0.01)
    torch.testing.assert_close(pair, problem.contact_pair, rtol=0, atol=0)
    plain_guided, _ = guide(model, clip.T_world_cpf, clip.init, plain)
    torch.testing.assert_close(skate, _skate(problem, matrix_to_quat(plain_guided.body_rotmats)))
    assert bool((skate < skate0 / 8).all())
    # A metre above the floor nothing is held: the feet slide as before.
    pair, skate = run(float(z.min()) - 1.0)
    assert float(pair.abs().max()) == 0.0
    assert bool((skate > 0.9 * skate0).all()), (skate, skate0)
    # Floor at the lowest foot: the metric's weight 2 - 2^(z/H) below H, 0 above, per frame.
    floor = float(z.min())
    pair, skate = run(floor)
    h = (z - floor) / torch.tensor([0.08, 0.08, 0.04, 0.04])
    w = torch.where(h < 1, 2.0 - 2.0 ** h.clamp(0, 1), torch.zeros_like(h))
    torch.testing.assert_close(pair, problem.contact_pair * 0.5 * (w[:, :-1] + w[:, 1:]))
    assert 0.0 < float(pair.mean()) < float(problem.contact_pair.mean())
    assert bool((skate < skate0).all())


@pytest.mark.parametrize("mode", ["hamer_wrist", "hamer_reproj2"])
def test_wrist_target_is_reached(model: BodyModel, mode: str) -> None:
    T = 16
    clip = make_clip(model, T, S=2, skate=0.05, arm_noise=0.25, hand_noise=0.2, seed=2)
    hands = clip_hand_observations(model, clip)
    params = GuidanceParams.defaults(mode, "post")
    problem = build_problem(model, clip.T_world_cpf, clip.init, params, hands=hands)
    gt = clip.gt_quats[None].expand(2, T, 51, 4).to(problem.q_init)
    guided, _ = guide(model, clip.T_world_cpf, clip.init, params, hands=hands)
    q = matrix_to_quat(torch.cat((guided.body_rotmats, guided.hand_rotmats), dim=2))
    R, p = problem.forward_kinematics(q)
    Rg, pg = problem.forward_kinematics(gt)
    _, p0 = problem.forward_kinematics(problem.q_init)
    w = [19, 20]
    err0 = (p0[:, :, w] - pg[:, :, w]).norm(dim=-1)
    err = (p[:, :, w] - pg[:, :, w]).norm(dim=-1)
    ang = so3_log(matrix_to_quat(R[:, :, w].mT @ Rg[:, :, w])).norm(dim=-1)
    assert float(err0.mean()) > 0.1
    assert float(err.max()) < 0.015 and float(err.mean()) < 0.006, err
    assert float(ang.max()) < np.radians(2.0)
    # Observed finger rotations are taken over (local pose weight 5 vs prior 0.1).
    hand_err = so3_log(quat_multiply(q[:, :, 21:] * torch.tensor([1, -1, -1, -1.0]),
                                     gt[:, :, 21:])).norm(dim=-1)
    assert float(hand_err.max()) < 0.01


# --------------------------------------------------------------------------------------------
# The sampler hook


def test_make_guidance_hook_under_inference_mode(model: BodyModel) -> None:
    N = 20
    clip = make_clip(model, N, S=2, seed=4)
    T_world_cpf = np.concatenate((clip.T_world_cpf[:1].numpy(), clip.T_world_cpf.numpy()))
    trajectory = CpfTrajectory(np.arange(N + 1, dtype=np.int64) * 33_000_000, T_world_cpf, 0.0)
    hook = make_guidance(model, trajectory)
    with torch.inference_mode():
        state = DenoiseState(*(x.clone() for x in (clip.init.betas, clip.init.body_rotmats,
                                                   clip.init.contacts, clip.init.hand_rotmats)))
        inner = hook(state, "inner")
        post = hook(state, "post")
    for out in (inner, post):
        assert out.body_rotmats.shape == state.body_rotmats.shape
        assert out.body_rotmats.dtype == torch.float32
        assert torch.equal(out.betas, state.betas) and torch.equal(out.contacts, state.contacts)
        eye = torch.eye(3).expand_as(out.body_rotmats)
        torch.testing.assert_close(out.body_rotmats.mT @ out.body_rotmats, eye, atol=1e-5,
                                   rtol=0)
    problem = build_problem(model, clip.T_world_cpf, state, GuidanceParams.defaults())
    s_in, s_inner, s_post = (_skate(problem, matrix_to_quat(x.body_rotmats))
                             for x in (state, inner, post))
    assert bool((s_inner < s_in).all()) and bool((s_post <= s_inner * 1.01).all())
    with pytest.raises(ValueError, match="frames"):
        short = (x[:, :-1] for x in (state.betas, state.body_rotmats, state.contacts,
                                     state.hand_rotmats))
        hook(DenoiseState(*short), "post")
    with pytest.raises(ValueError, match="mode"):
        make_guidance(model, trajectory, mode="bogus")


def test_params_defaults_follow_the_reference() -> None:
    inner, post = GuidanceParams.defaults("no_hands", "inner"), GuidanceParams.defaults()
    assert (inner.max_iters, post.max_iters) == (5, 20)
    assert not (post.hand_quat_priors or post.hamer_reproj or post.aria_wrists)
    r_in, r_post = (GuidanceParams.defaults("hamer_reproj2", ph) for ph in ("inner", "post"))
    assert not r_in.hamer_reproj and r_post.hamer_reproj and r_post.hamer_wrist_pose
    assert GuidanceParams.defaults("aria_wrist_only").aria_wrists
    assert not GuidanceParams.defaults("aria_wrist_only").hamer_local_pose
    assert (post.prior_quat_weight, post.prior_pos_weight) == (1.0, 5.0)
    ref = GuidanceParams.defaults(skating="reference")
    assert (ref.skate_weight, ref.skate_vertical_scale) == (30.0, 1.0)
    # This project's post skating term: horizontal sliding weighed more, vertical motion at the
    # reference's absolute weight; the inner phase keeps the reference's.
    assert post.skate_weight > 30.0
    assert post.skate_weight * post.skate_vertical_scale == pytest.approx(30.0)
    assert (inner.skate_weight, inner.skate_vertical_scale) == (30.0, 1.0)
    # Only the streamed term lets lifted feet go.
    assert GuidanceParams.defaults(skating="streamed").skate_height_gate
    assert not (post.skate_height_gate or ref.skate_height_gate or inner.skate_height_gate)
    assert not GuidanceParams.defaults("no_hands", "inner", "streamed").skate_height_gate
    with pytest.raises(ValueError, match="skating"):
        GuidanceParams.defaults(skating="bogus")
    assert (post.body_quat_delta_smoothness_weight, post.body_quat_vel_smoothness_weight) \
        == (10.0, 5.0)
    assert (post.lambda_initial, post.lambda_factor, post.step_quality_min) == (0.1, 2.0, 1e-3)


def test_synthetic_model_loads(tmp_path) -> None:
    synthetic = BodyModel.load(write_synthetic_body_model(tmp_path / "s.npz"))
    assert synthetic.parent_indices[14] == 11 and synthetic.num_betas == 16
