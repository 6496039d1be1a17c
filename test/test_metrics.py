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

"""Evaluation metrics on constructed cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egoallo_ros.pipeline.metrics import (
    acceleration_mm,
    body_metrics,
    foot_skate,
    ground_contact,
    pa_mpjpe_mm,
    pa_mpjpe_official_mm,
    umeyama,
)


def _joints(T: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    j = rng.normal(scale=0.3, size=(T, 52, 3))
    j[..., 2] += 1.0
    return j


def test_identical_is_zero() -> None:
    j = _joints()
    m = body_metrics(j, j)
    for key in ("mpjpe_mm", "pa_mpjpe_mm", "pa_mpjpe_official_mm", "t_head_m"):
        assert m[key] == pytest.approx(0.0, abs=1e-6)


def test_known_offset() -> None:
    j = _joints()
    shifted = j + np.array([0.03, -0.04, 0.0])  # 5 cm everywhere
    m = body_metrics(shifted, j)
    assert m["mpjpe_mm"] == pytest.approx(50.0)
    assert m["t_head_m"] == pytest.approx(0.05)
    assert m["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)  # a translation is aligned away


def test_similarity_is_aligned_away_and_variants_differ() -> None:
    j = _joints()
    R = Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix()
    moved = 1.1 * j @ R.T + np.array([0.5, 0.0, -0.2])
    assert pa_mpjpe_mm(moved, j) == pytest.approx(0.0, abs=1e-6)
    noisy = j + np.random.default_rng(1).normal(scale=0.02, size=j.shape)
    conventional, official = pa_mpjpe_mm(noisy, j), pa_mpjpe_official_mm(noisy, j)
    assert conventional > 1.0 and official > 1.0 and conventional != pytest.approx(official)


def test_umeyama_recovers_similarity() -> None:
    X = np.random.default_rng(2).normal(size=(30, 3))
    R = Rotation.from_rotvec([0.3, 0.5, -0.2]).as_matrix()
    s, R_hat, t = umeyama(X, 0.8 * X @ R.T + np.array([1.0, 2.0, 3.0]))
    assert s == pytest.approx(0.8)
    np.testing.assert_allclose(R_hat, R, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, 2.0, 3.0], atol=1e-9)


def test_ground_contact_and_skate() -> None:
    j = _joints()
    j[:, [7, 8, 10, 11], 2] = 0.5
    assert ground_contact(j) == 0.0
    j[5, 10, 2] = 0.01
    assert ground_contact(j) == 1.0
    still = np.zeros((10, 52, 3))
    still[..., 2] = 1.0
    still[:, [7, 8, 10, 11], 2] = 0.0
    assert foot_skate(still) == 0.0
    sliding = still.copy()
    sliding[:, 7, 0] = np.arange(10) * 0.01  # one ankle slides 1 cm per frame on the floor
    assert foot_skate(sliding) == pytest.approx(9 * 0.01)
    # At 6 cm an ankle (contact height 8 cm) still counts, with weight 2 − 2^0.75; a toe (4 cm)
    # does not.
    raised = sliding.copy()
    raised[:, 7, 2] = 0.06
    assert foot_skate(raised) == pytest.approx(9 * 0.01 * (2 - 2 ** 0.75))
    toe = still.copy()
    toe[:, 10, 0] = np.arange(10) * 0.01
    toe[:, 10, 2] = 0.06
    assert foot_skate(toe) == 0.0


def test_acceleration_is_the_second_difference() -> None:
    rest = _joints(T=1)[0]
    t = np.arange(12.0)[:, None, None]
    uniform = rest + t * np.array([0.01, -0.02, 0.005])
    assert acceleration_mm(uniform) == pytest.approx(0.0, abs=1e-9)
    # x = a t² / 2 on the 22 points only (the hands may do anything): |Δ²x| = a everywhere.
    accelerating = uniform.copy()
    accelerating[:, :22, 0] += 0.5 * 0.004 * t[:, :, 0] ** 2
    accelerating[:, 22:] = _joints(T=12, seed=1)[:, 22:]
    assert acceleration_mm(accelerating) == pytest.approx(4.0)
    with pytest.raises(ValueError, match="3 frames"):
        acceleration_mm(uniform[:2])
