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

"""Property tests of the geometry core against its algebra and against scipy."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import torch

from egoallo_ros import geometry as g


@pytest.fixture(autouse=True)
def _float64() -> object:
    """Run these tests in float64 (restored afterwards) so tolerances can be tight."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


finite = st.floats(-1.0, 1.0, allow_nan=False, width=64)
vec3 = arrays(np.float64, (3,), elements=st.floats(-3.0, 3.0, allow_nan=False))
quat_raw = arrays(np.float64, (4,), elements=finite).filter(lambda q: np.linalg.norm(q) > 0.1)


def _q(a: np.ndarray) -> torch.Tensor:
    return g.quat_normalize(torch.as_tensor(a, dtype=torch.float64))


def _T(q: np.ndarray, t: np.ndarray) -> torch.Tensor:
    return torch.cat((_q(q), torch.as_tensor(t)))


def _same_rotation(q1: torch.Tensor, q2: torch.Tensor, atol: float = 1e-9) -> bool:
    return bool(torch.allclose(g.quat_to_matrix(q1), g.quat_to_matrix(q2), atol=atol))


@given(quat_raw, quat_raw)
def test_quat_multiply_matches_scipy(a: np.ndarray, b: np.ndarray) -> None:
    q1, q2 = _q(a), _q(b)
    ours = g.quat_to_matrix(g.quat_multiply(q1, q2)).numpy()
    r = Rotation.from_quat(g.wxyz_to_xyzw(q1.numpy())) * Rotation.from_quat(
        g.wxyz_to_xyzw(q2.numpy()))
    np.testing.assert_allclose(ours, r.as_matrix(), atol=1e-9)


@given(quat_raw)
def test_matrix_quat_round_trip(a: np.ndarray) -> None:
    q = _q(a)
    back = g.matrix_to_quat(g.quat_to_matrix(q))
    assert _same_rotation(q, back)
    assert back[0] >= 0


@pytest.mark.parametrize("angle", [np.pi, np.pi - 1e-7, np.pi - 1e-4, 1e-9, 0.0])
def test_matrix_to_quat_near_singular_angles(angle: float) -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = Rotation.from_rotvec(axis * angle).as_matrix()
        q = g.matrix_to_quat(torch.as_tensor(R))
        np.testing.assert_allclose(g.quat_to_matrix(q).numpy(), R, atol=1e-9)


@given(vec3)
def test_exp_log(omega: np.ndarray) -> None:
    w = torch.as_tensor(omega)
    theta = np.linalg.norm(omega)
    q = g.so3_exp(w)
    np.testing.assert_allclose(
        g.quat_to_matrix(q).numpy(), Rotation.from_rotvec(omega).as_matrix(), atol=1e-9)
    if theta < np.pi - 1e-6:
        np.testing.assert_allclose(g.so3_log(q).numpy(), omega, atol=1e-8)


@given(quat_raw)
def test_log_exp(a: np.ndarray) -> None:
    q = _q(a)
    assert _same_rotation(g.so3_exp(g.so3_log(q)), q)
    assert float(torch.linalg.norm(g.so3_log(q))) <= np.pi + 1e-9


@given(quat_raw, vec3, quat_raw, vec3, quat_raw, vec3)
@settings(max_examples=50)
def test_se3_associativity_and_inverse(qa, ta, qb, tb, qc, tc) -> None:
    A, B, C = _T(qa, ta), _T(qb, tb), _T(qc, tc)
    left = g.se3_compose(g.se3_compose(A, B), C)
    right = g.se3_compose(A, g.se3_compose(B, C))
    np.testing.assert_allclose(
        g.se3_to_matrix(left).numpy(), g.se3_to_matrix(right).numpy(), atol=1e-9)
    ident = g.se3_compose(A, g.se3_inverse(A))
    np.testing.assert_allclose(g.se3_to_matrix(ident).numpy(), np.eye(4), atol=1e-9)
    p = torch.as_tensor(tc)
    np.testing.assert_allclose(
        g.se3_apply(g.se3_compose(A, B), p).numpy(),
        g.se3_apply(A, g.se3_apply(B, p)).numpy(), atol=1e-9)
    M = g.se3_to_matrix(A).numpy()
    np.testing.assert_allclose(g.se3_apply(A, p).numpy(), M[:3, :3] @ tc + M[:3, 3], atol=1e-9)


@given(arrays(np.float64, (6,), elements=st.floats(-2.0, 2.0, allow_nan=False)))
def test_se3_exp_log(xi: np.ndarray) -> None:
    x = torch.as_tensor(xi)
    T = g.se3_exp(x)
    M = g.se3_to_matrix(T)
    np.testing.assert_allclose(
        g.se3_to_matrix(g.se3_from_matrix(M)).numpy(), M.numpy(), atol=1e-9)
    if np.linalg.norm(xi[3:]) < np.pi - 1e-3:
        np.testing.assert_allclose(g.se3_log(T).numpy(), xi, atol=1e-7)


def test_se3_exp_is_matrix_exponential() -> None:
    xi = torch.tensor([0.3, -0.2, 0.5, 0.4, -0.7, 0.2])
    v, w = xi[:3], xi[3:]
    twist = torch.zeros(4, 4)
    twist[:3, :3] = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    twist[:3, 3] = v
    np.testing.assert_allclose(
        g.se3_to_matrix(g.se3_exp(xi)).numpy(), torch.linalg.matrix_exp(twist).numpy(),
        atol=1e-9)


def test_batched_broadcasting() -> None:
    T = g.se3_exp(torch.randn(5, 1, 6) * 0.5)
    p = torch.randn(1, 7, 3)
    assert g.se3_apply(T, p).shape == (5, 7, 3)
    assert g.se3_compose(T, g.identity_se3(1, 7, dtype=torch.float64)).shape == (5, 7, 7)


def test_project_to_so3() -> None:
    R = g.quat_to_matrix(g.quat_normalize(torch.randn(10, 4)))
    noisy = R + 0.01 * torch.randn(10, 3, 3)
    P = g.project_to_so3(noisy)
    eye = torch.eye(3).expand(10, 3, 3)
    np.testing.assert_allclose((P @ P.transpose(-1, -2)).numpy(), eye.numpy(), atol=1e-9)
    assert torch.allclose(torch.linalg.det(P), torch.ones(10))
    assert float((P - R).abs().max()) < 0.05
    reflected = -R
    assert torch.allclose(torch.linalg.det(g.project_to_so3(reflected)), torch.ones(10))


def test_slerp() -> None:
    q0 = g.so3_exp(torch.tensor([0.0, 0.0, 0.2]))
    q1 = g.so3_exp(torch.tensor([0.0, 0.0, 1.0]))
    mid = g.slerp(q0, q1, 0.5)
    np.testing.assert_allclose(g.so3_log(mid).numpy(), [0, 0, 0.6], atol=1e-9)
    assert _same_rotation(g.slerp(q0, -q1, 1.0), q1)  # short path, sign-agnostic
    assert _same_rotation(g.slerp(q0, q0, 0.3), q0)


def test_forward_yaw_and_rot_z() -> None:
    psi = torch.tensor([0.3, -2.0, 3.0])
    R = g.rot_z(psi) @ g.quat_to_matrix(g.so3_exp(torch.tensor([0.0, -np.pi / 2, 0.0])))
    # The frame's +Z axis was rotated onto -X, then yawed by ψ.
    expected = torch.atan2(torch.sin(psi + np.pi), torch.cos(psi + np.pi))
    np.testing.assert_allclose(g.forward_yaw(R).numpy(), expected.numpy(), atol=1e-9)
    assert _same_rotation(g.yaw_quat(psi), g.matrix_to_quat(g.rot_z(psi)))


def test_ros_quaternion_boundary() -> None:
    q_wxyz = np.array([0.9, 0.1, -0.2, 0.3])
    q_xyzw = g.wxyz_to_xyzw(q_wxyz)
    np.testing.assert_array_equal(q_xyzw, [0.1, -0.2, 0.3, 0.9])
    np.testing.assert_array_equal(g.xyzw_to_wxyz(q_xyzw), q_wxyz)
    T = g.pose_to_wxyz_xyz((1.0, 2.0, 3.0), (0.1, -0.2, 0.3, 0.9))
    np.testing.assert_array_equal(T, [0.9, 0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    assert g.wxyz_xyz_to_pose(T) == ((1.0, 2.0, 3.0), (0.1, -0.2, 0.3, 0.9))
    # scipy uses x, y, z, w like ROS.
    r = Rotation.from_quat(q_xyzw / np.linalg.norm(q_xyzw))
    np.testing.assert_allclose(
        g.quat_to_matrix(torch.as_tensor(q_wxyz)).numpy(), r.as_matrix(), atol=1e-9)
