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

"""Image hand observations pull the estimated wrist to the detected one (detect → estimate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from egoallo_ros.cli.main import main
from egoallo_ros.geometry import se3_apply, se3_compose, se3_inverse
from egoallo_ros.io.demo_data import DEMO_BAG

LEFT_WRIST_52 = 20


def _wrist_errors(pred: Path, hands: Path) -> list[float]:
    """Distance (m) between the predicted and the observed left wrist at detected frames."""
    p, h = np.load(pred), np.load(hands)
    out = []
    for i, stamp in enumerate(h["stamps_ns"]):
        if not h["detected"][i, 0]:
            continue
        k = int(np.argmin(np.abs(p["timestamps_ns"] - stamp)))
        T_world_camera = se3_compose(torch.as_tensor(p["Ts_world_cpf"][k]).double(),
                                     se3_inverse(torch.as_tensor(h["T_camera_cpf"])))
        observed = se3_apply(T_world_camera, torch.as_tensor(h["T_camera_wrist"][i, 0, 4:]))
        predicted = p["joints_world"][0, k, LEFT_WRIST_52]
        out.append(float(np.linalg.norm(observed.numpy() - predicted)))
    return out


def test_hand_observations_guide_the_wrist(tmp_path: Path) -> None:
    pytest.importorskip("mediapipe")
    hands = tmp_path / "hands.npz"
    assert main(["detect-hands", str(DEMO_BAG), "--out", str(hands)]) == 0
    assert np.load(hands)["detected"][:, 0].any()
    common = [str(DEMO_BAG), "--steps", "5", "--guidance", "post"]  # the shipped prior
    assert main(["estimate", *common, "--out", str(tmp_path / "plain.npz")]) == 0
    assert main(["estimate", *common, "--hands", str(hands),
                 "--out", str(tmp_path / "hands.npz.pred.npz")]) == 0
    plain = _wrist_errors(tmp_path / "plain.npz", hands)
    guided = _wrist_errors(tmp_path / "hands.npz.pred.npz", hands)
    assert max(guided) < 0.15
    assert np.mean(guided) < 0.5 * np.mean(plain)
