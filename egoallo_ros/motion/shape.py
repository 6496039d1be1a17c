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

"""
Body shape: fit β to a source skeleton, sample β for augmentation, rescale the motion.

Fit: the body model's rest limb-bone lengths are matched to the source skeleton's (in its
rest T-pose, from `Retargeter.rest_frames`) by ridge-regularized Gauss-Newton on β with a
finite-difference Jacobian, so any body model exposing `with_shape` works, linear in β or
not. The ridge term keeps β near the mean shape where the lengths do not determine it.

Augmentation: a random body height h ~ U(1.50, 1.95) m and a random shape direction; β is
moved along the height gradient until the model is h tall. The motion keeps its local joint
rotations; the root trajectory is scaled by the ratio of leg lengths (see
`scale_trajectory`), so a foot that was planted stays planted.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from egoallo_ros.motion.bvh import BvhClip
from egoallo_ros.motion.retarget import Retargeter, SourceRig
from egoallo_ros.motion.sequence import PosedSequence
from egoallo_ros.motion.skeleton import skeleton_from_model, SMPLH_PARENTS, TargetSkeleton

NUM_BETAS = 16
#: Segments between target joints (52-index; a tuple means the midpoint of those joints) that
#: are fitted: the long limb bones only. Joint placement conventions differ elsewhere (the
#: Bandai rig's hip and shoulder joints sit ~5 cm closer to the midline than SMPL-H's, its
#: neck and head joints ~15 cm lower relative to the hips, its toe joint nearer the ankle),
#: so matching those lengths would distort the body instead of measuring it.
SEGMENTS: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...] = (
    ((1,), (4,)), ((2,), (5,)), ((4,), (7,)), ((5,), (8,)),  # thighs, shins
    ((16,), (18,)), ((17,), (19,)), ((18,), (20,)), ((19,), (21,)),  # upper arms, forearms
)
HEIGHT_RANGE = (1.50, 1.95)


def source_rest_joints(retargeter: Retargeter, clip: BvhClip) -> np.ndarray:
    """Source joint positions (J, 3) in its rest T-pose (SMPL frame, metres)."""
    R, p = retargeter.source_world(clip)
    R_rest = retargeter.rest_frames(clip, R, p)[0]
    sk = clip.skeleton
    _, trans = clip.local_transforms()
    off = np.median(trans, axis=0) * retargeter.scale
    pos = np.zeros((sk.num_joints, 3))
    for j, par in enumerate(sk.parents):
        if par >= 0:
            pos[j] = pos[par] + R_rest[par] @ off[j]
    return pos


#: Ridge weight of the β fit per rig `fit` mode: "all" fits a skeleton that is the body
#: model's own (an export), where every bone is informative and β must be recovered.
FIT_REG = {"limbs": 1e-3, "all": 1e-7}


def fit_segments(rig: SourceRig) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
    """The segments β is fitted to: `SEGMENTS`, or for `fit: all` every mapped bone."""
    if rig.fit != "all":
        return SEGMENTS
    out = []
    for k in sorted(rig.orient):
        if k == 0:
            continue
        a = int(SMPLH_PARENTS[k])
        while a not in rig.orient:
            a = int(SMPLH_PARENTS[a])
        out.append(((a,), (k,)))
    return tuple(out)


def _lengths(points: dict[int, np.ndarray],
             segments: tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]) -> np.ndarray:
    def at(spec: tuple[int, ...]) -> np.ndarray:
        return np.mean([points[k] for k in spec], axis=0)
    return np.array([np.linalg.norm(at(a) - at(b)) for a, b in segments])


def source_lengths(rig: SourceRig, names: tuple[str, ...], rest: np.ndarray) -> np.ndarray:
    """Segment lengths (S,) of the source rest pose `rest` (J, 3)."""
    points = {t: rest[names.index(n)] for t, n in rig.points}
    points[0] = rest[names.index(rig.orient[0])]
    return _lengths(points, fit_segments(rig))


def target_lengths(target: TargetSkeleton, rig: SourceRig) -> np.ndarray:
    """Segment lengths (S,) of a shaped body's rest pose."""
    return _lengths({k: target.joints_rest[k] for k in range(22)}, fit_segments(rig))


def fit_betas(model: Any, clip: BvhClip, rig: SourceRig, iters: int = 6
              ) -> tuple[np.ndarray, float]:
    """
    β (16,) whose rest bone lengths best match `clip`'s skeleton; and the RMS residual (m).

    Minimizes sum((L_model(β) - L_source)^2) + reg * |β|^2 (reg in m^2 per unit β^2,
    `FIT_REG` of the rig's fit mode).
    """
    betas = np.zeros(NUM_BETAS)
    names = clip.skeleton.names
    reg = FIT_REG[rig.fit]
    for outer in range(2):  # the source rest pose depends (slightly) on the target's
        target = skeleton_from_model(model, betas)
        rest = source_rest_joints(Retargeter(target, rig), clip)
        L_src = source_lengths(rig, names, rest)
        for _ in range(iters):
            f0 = target_lengths(skeleton_from_model(model, betas), rig) - L_src
            Jac = np.empty((f0.size, NUM_BETAS))
            h = 0.05
            for i in range(NUM_BETAS):
                b = betas.copy()
                b[i] += h
                Jac[:, i] = (target_lengths(skeleton_from_model(model, b), rig) - L_src
                             - f0) / h
            A = Jac.T @ Jac + reg * np.eye(NUM_BETAS)
            step = np.linalg.solve(A, -(Jac.T @ f0 + reg * betas))
            betas = betas + step
            if np.linalg.norm(step) < 1e-4:
                break
    resid = target_lengths(skeleton_from_model(model, betas), rig) - L_src
    return betas, float(np.sqrt(np.mean(resid ** 2)))


def height_of(model: Any, betas: np.ndarray) -> float:
    """Standing height (m) of the model with shape `betas`."""
    return skeleton_from_model(model, betas).height


def height_gradient(model: Any, betas: np.ndarray | None = None, eps: float = 0.1
                    ) -> np.ndarray:
    """d(height)/d(β) (16,) by finite differences at `betas` (default: the mean shape)."""
    b0 = np.zeros(NUM_BETAS) if betas is None else betas
    h0 = height_of(model, b0)
    return np.array([(height_of(model, b0 + eps * e) - h0) / eps for e in np.eye(NUM_BETAS)])


def sample_betas(model: Any, rng: np.random.Generator,
                 height_range: tuple[float, float] = HEIGHT_RANGE,
                 max_abs: float = 3.0, grad: np.ndarray | None = None) -> np.ndarray:
    """
    Random β (16,) for a body of a height drawn uniformly from `height_range`.

    A random shape (N(0, 1), sd halved past the first 10 components, clipped to ±2) is moved
    along the height gradient `grad` (computed at the mean shape if not given; pass it to
    save 17 model evaluations per call) until the model has the drawn height.
    """
    h_goal = rng.uniform(*height_range)
    sd = np.where(np.arange(NUM_BETAS) < 10, 1.0, 0.5)
    betas = np.clip(rng.normal(0.0, sd), -2.0, 2.0)
    grad = height_gradient(model) if grad is None else grad
    g = grad / max(float(np.dot(grad, grad)), 1e-12)  # d(beta) per metre of height
    for _ in range(6):  # Newton steps along g (exact in one step for a linear height)
        h = height_of(model, betas)
        if abs(h - h_goal) < 2e-3:
            break
        betas = np.clip(betas + (h_goal - h) * g, -max_abs, max_abs)
    return betas


def leg_length(target: TargetSkeleton) -> float:
    """Standing leg length (m): the pelvis joint's height above the toe joints at rest."""
    J = target.joints_rest
    return float(J[0, 1] - 0.5 * (J[10, 1] + J[11, 1]))


def scale_trajectory(seq: PosedSequence, fitted: TargetSkeleton,
                     new: TargetSkeleton) -> PosedSequence:
    """
    The same motion on a body of another shape, without foot skating.

    With unchanged joint angles, a body whose legs are s times longer moves its pelvis s
    times as far relative to a planted foot: each step's pelvis displacement is a sum of leg
    bone vectors, all scaled by s. So the pelvis trajectory (in x, y and in its height above
    the floor, here about z = 0; the floor is re-estimated afterwards) is scaled by
    s = leg_length(new) / leg_length(fitted), which keeps planted feet planted exactly for a
    uniformly scaled leg and to first order otherwise.
    """
    s = leg_length(new) / leg_length(fitted)
    return replace(seq, p_world_root=seq.p_world_root * s)
