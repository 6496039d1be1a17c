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

"""The URDF and the joint-state angles reproduce the body model's forward kinematics."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from test_ros_conformance import urdf_fk
import torch

from egoallo_ros.body.joints import JOINT_NAMES
from egoallo_ros.body.model import BodyModel
from egoallo_ros.body.urdf import dof_names, link_name, urdf_for_shape, xyz_angles
from egoallo_ros.geometry import se3_to_matrix, so3_exp


@pytest.mark.parametrize("seed", [0, 1])
def test_urdf_fk_equals_body_model(seed: int) -> None:
    body_model = BodyModel.load()
    g = torch.Generator().manual_seed(seed)
    betas = torch.randn(16, generator=g)
    local = so3_exp(0.5 * torch.randn(51, 3, generator=g, dtype=torch.float32))
    T_world_root = torch.tensor([1.0, 0, 0, 0, 0, 0, 0])
    posed = body_model.with_shape(betas).with_pose(T_world_root, local)
    urdf = urdf_for_shape(body_model, betas.numpy(), "wearer")
    names = dof_names("wearer")
    values = xyz_angles(local.numpy()).reshape(-1)
    root, fk = urdf_fk(urdf, dict(zip(names, values)))
    assert root == "body_wearer"
    revolute = [j for j in ET.fromstring(urdf).findall("joint") if j.get("type") == "revolute"]
    assert {j.get("name") for j in revolute} == set(names) and len(names) == 153
    for j in revolute:
        limit = j.find("limit")
        assert float(limit.get("lower")) < 0 < float(limit.get("upper"))
    expected = se3_to_matrix(posed.Ts_world_joint).double().numpy()
    # body_wearer has REP-103 axes: SMPL's up (+y) is its +z, SMPL's forward (+z) its +x.
    T_body_pelvis = fk["pelvis_wearer"]
    np.testing.assert_allclose(T_body_pelvis[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(T_body_pelvis[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(T_body_pelvis[:3, 3], 0, atol=1e-9)
    for j in range(1, 52):
        got = np.linalg.inv(T_body_pelvis) @ fk[link_name(j, "wearer")]
        np.testing.assert_allclose(got[:3, 3], expected[j - 1, :3, 3], atol=1e-5,
                                   err_msg=JOINT_NAMES[j])
        np.testing.assert_allclose(got[:3, :3], expected[j - 1, :3, :3], atol=1e-5,
                                   err_msg=JOINT_NAMES[j])
