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

"""Time per LM iteration of the guidance: structured (banded) vs dense torch, same problem.

Each row builds one synthetic clip (`egoallo_ros.guidance.synthetic`: the shipped body model if
present), then times full LM iterations (linearize + solve + evaluate the proposal; tolerances
off so every iteration runs) and reports the best of `repeats`. The dense LM shares the exact
residuals and Jacobian blocks but forms the (T·J·3)² normal matrix and factors it with
torch.linalg.cholesky; it only runs where that matrix is at most `dense_max_vars` wide (it is
O(N²) memory and O(N³) time), and the row says where it was skipped.
"""

from __future__ import annotations

from dataclasses import replace
import tempfile
import time
from typing import Any, Callable

import torch

from egoallo_ros.body.model import BodyModel
from egoallo_ros.guidance.dense import solve_lm_dense
from egoallo_ros.guidance.optimizer import build_problem
from egoallo_ros.guidance.params import GuidanceParams
from egoallo_ros.guidance.solver import solve_lm
from egoallo_ros.guidance.synthetic import clip_hand_observations, load_body_model, make_clip

#: Row key → (guidance mode, what it solves).
MODES = {
    "body": ("no_hands", "body only (63 vars/frame)"),
    "hands": ("hamer_wrist", "hands + wrist SE(3) (153 vars/frame)"),
    "reproj": ("hamer_reproj2", "hands + wrist + reprojection, post phase (153, 117 coupled)"),
}


def time_lm(run: Callable[[int], Any], iters: int, repeats: int) -> float:
    """Best-of-repeats seconds per LM iteration (the machine may be shared)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = run(iters)
        dt = time.perf_counter() - t0
        if result.iterations != iters:
            raise RuntimeError(f"LM stopped after {result.iterations} of {iters} iterations")
        best = min(best, dt / iters)
    return best


def bench_row(model: BodyModel, key: str, T: int, samples: int, iters: int, repeats: int,
              dense_max_vars: int, dense_iters: int) -> dict[str, Any]:
    """One mode at one clip length: ms per iteration, its parts, and the dense comparison."""
    mode, _ = MODES[key]
    clip = make_clip(model, T, S=samples, arm_noise=0.2, hand_noise=0.2)
    hands = clip_hand_observations(model, clip) if key != "body" else None
    params = replace(GuidanceParams.defaults(mode, "post"), cost_tolerance=0.0,
                     parameter_tolerance=0.0, gradient_tolerance=0.0)
    problem = build_problem(model, clip.T_world_cpf, clip.init, params, hands=hands)
    n_vars = T * problem.J * 3
    with torch.no_grad():
        solve_lm(problem, max_iters=1)  # warm-up (allocator, lazy tables)
        structured = time_lm(lambda k: solve_lm(problem, max_iters=k), iters, repeats)
        # Split one iteration into its parts for the table.
        ev = problem.evaluate(problem.q_init)
        t0 = time.perf_counter()
        system = problem.linearize(ev)
        t1 = time.perf_counter()
        system.solve(torch.full((samples,), 0.1, dtype=problem.dtype))
        t2 = time.perf_counter()
        problem.evaluate(problem.q_init)
        t3 = time.perf_counter()
        dense, dense_note = None, ""
        if n_vars <= dense_max_vars:
            dense = time_lm(lambda k: solve_lm_dense(problem, "structured", max_iters=k),
                            dense_iters, 1)
        else:
            dense_note = (f"skipped: N = {n_vars} > {dense_max_vars} "
                          f"(H alone {n_vars ** 2 * 4 * samples / 2 ** 30:.1f} GiB, "
                          f"~N³/3 = {n_vars ** 3 / 3e9:.0f} GFLOP per factorization)")
    return {
        "mode": key, "guidance_mode": mode, "T": T, "samples": samples,
        "vars_per_frame": problem.J * 3, "coupled_vars_per_frame": 3 * len(problem.coupled_joints),
        "structured_ms_per_iter": 1e3 * structured,
        "structured_us_per_frame_iter": 1e6 * structured / T,
        "linearize_ms": 1e3 * (t1 - t0), "solve_ms": 1e3 * (t2 - t1),
        "evaluate_ms": 1e3 * (t3 - t2),
        "dense_ms_per_iter": None if dense is None else 1e3 * dense,
        "dense_note": dense_note,
        "speedup_vs_dense": None if dense is None else dense / structured,
        "speedup_vs_reference_1s_at_T128": (1.0 * T / 128) / structured,
    }


def bench_guidance(quick: bool) -> tuple[float | None, str]:
    """ms per LM iteration (body mode, T = 128, S = 1) for `egoallo bench`, and a note."""
    try:
        with tempfile.TemporaryDirectory() as tmp:
            body = load_body_model(tmp)
        row = bench_row(body, "body", 128, 1, 1 if quick else 3, 1 if quick else 3,
                        dense_max_vars=0, dense_iters=0)
        return float(row["structured_ms_per_iter"]), (
            f"bench_row body T=128 S=1, {torch.get_num_threads()} thread(s)")
    except Exception as exc:  # noqa: B902 - a failing part never fails the whole bench
        return None, f"failed: {type(exc).__name__}: {exc}"[:300]
