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

"""Hostile files for the `egoallo` command: every error is one line and exit 2, no traceback.

Each case builds a real broken input (a truncated safetensors file, NaN weights, `num_heads: 0`,
zero-byte and missing files, a one-pose bag) and runs the real `egoallo` entry point on it.
"""

from __future__ import annotations

from pathlib import Path
import re
from typing import Callable

import numpy as np
import pytest
import torch

from egoallo_ros.cli.main import main
from egoallo_ros.io import bags
from egoallo_ros.io import ros_convert as rc
from egoallo_ros.model.checkpoint import save_checkpoint
from egoallo_ros.model.config import TINY
from egoallo_ros.model.network import EgoDenoiser


def _checkpoint(root: Path) -> Path:
    """A real tiny checkpoint; returns its checkpoints_<step> folder."""
    torch.manual_seed(0)
    return save_checkpoint(root / "ckpt", 1, EgoDenoiser(TINY))


def _bag(path: Path, n: int) -> Path:
    """A bag of n CPF poses at 30 Hz walking along x, with a latched floor."""
    with bags.BagWriter(path) as w:
        w.write(bags.FLOOR_HEIGHT, 10**9, rc.float64(0.0), latched=True)
        for k in range(n):
            s = 10**9 + round(k * 1e9 / 30)
            w.write(bags.CPF_POSE, s, rc.pose_stamped(s, "world", np.array(
                [1.0, 0, 0, 0, 0.02 * k, 0.0, 1.6])))
    return path


def _truncated(tmp: Path) -> list[str]:
    weights = _checkpoint(tmp) / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    return ["--checkpoint", str(weights.parent)]


def _nan_weights(tmp: Path) -> list[str]:
    model = EgoDenoiser(TINY)
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] = float("nan")
    return ["--checkpoint", str(save_checkpoint(tmp / "nan", 1, model))]


def _zero_heads(tmp: Path) -> list[str]:
    ckpt = _checkpoint(tmp)
    config = ckpt.parent / "model_config.yaml"
    text, n = re.subn(r"num_heads: *\d+", "num_heads: 0", config.read_text())
    assert n == 1
    config.write_text(text)
    return ["--checkpoint", str(ckpt)]


def _empty_body_model(tmp: Path) -> list[str]:
    (tmp / "body.npz").write_bytes(b"")
    return ["--checkpoint", str(_checkpoint(tmp)), "--body-model", str(tmp / "body.npz")]


CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    "missing_checkpoint": (lambda tmp: ["--checkpoint", str(tmp / "nowhere")], "nowhere"),
    "truncated_safetensors": (_truncated, "model.safetensors|Safetensor"),
    "nan_weights": (_nan_weights, "NaN or Inf"),
    "num_heads_0": (_zero_heads, "num_heads must be at least 1"),
    "zero_byte_body_model": (_empty_body_model, "body.npz|EOF|empty"),
    "missing_body_model": (lambda tmp: ["--checkpoint", str(_checkpoint(tmp)), "--body-model",
                                        str(tmp / "missing.npz")], "missing.npz"),
}


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    return code, err


def _assert_one_line(code: int, err: str, match: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.search(match, lines[0]), lines[0]


@pytest.mark.parametrize("case", list(CASES))
def test_process_bag_bad_model_files_are_one_line(case: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Broken checkpoints and body models: one line naming the problem, exit 2."""
    make, match = CASES[case]
    extra = make(tmp_path)
    bag = _bag(tmp_path / "in.mcap", 30)
    code, err = _run(["process-bag", str(bag), "--out", str(tmp_path / "out.mcap"),
                      "--no-progress", *extra], capsys)
    _assert_one_line(code, err, match)


def test_process_bag_on_a_one_pose_bag_fails(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """One pose gives no frame: a clear error and exit 2, not 0 frames and exit 0."""
    bag = _bag(tmp_path / "one.mcap", 1)
    code, err = _run(["process-bag", str(bag), "--out", str(tmp_path / "out.mcap"),
                      "--no-progress", "--checkpoint", str(_checkpoint(tmp_path))], capsys)
    _assert_one_line(code, err, r"one\.mcap: 1 CPF pose.*at least 2")
    assert not (tmp_path / "out.mcap").exists()


def test_estimate_on_a_zero_byte_npz_fails(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A zero-byte trajectory npz is one line, exit 2."""
    (tmp_path / "traj.npz").write_bytes(b"")
    code, err = _run(["estimate", str(tmp_path / "traj.npz"), "--out",
                      str(tmp_path / "out.npz")], capsys)
    _assert_one_line(code, err, r"traj\.npz|EOF|empty")
