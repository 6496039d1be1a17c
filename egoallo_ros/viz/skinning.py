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

"""Skinning the decimated body mesh for frames of a render input (torch, no gradients)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from egoallo_ros.viz.inputs import RenderInput
from egoallo_ros.viz.mesh import decimate


class MeshPoser:
    """Skins the decimated shipped body model for chosen frames of a RenderInput."""

    def __init__(self, cell_m: float, model_path: str | Path | None = None) -> None:
        """Load the body model and decimate it once (about 0.2 s)."""
        from egoallo_ros.body.model import BodyModel

        self.model = BodyModel.load(model_path)
        self.mesh = decimate(self.model.v_template.numpy().astype(np.float64),
                             self.model.faces.numpy(), self.model.weights.numpy(), cell_m)

    def verts(self, inp: RenderInput, frames: Sequence[int], chunk: int = 32) -> np.ndarray:
        """World vertices (n, V', 3) of the decimated mesh at `frames`."""
        import torch

        betas, root, quats = inp.betas, inp.Ts_world_root, inp.local_quats
        if betas is None or root is None or quats is None:
            raise ValueError(f"{inp.source}: no root/rotations/betas to pose a mesh")
        idx = np.asarray(frames, dtype=np.int64)
        keep = torch.as_tensor(self.mesh.keep)
        out = []
        with torch.no_grad():
            for k in range(0, len(idx), chunk):
                sel = idx[k:k + chunk]

                def t(a: np.ndarray) -> torch.Tensor:
                    return torch.as_tensor(np.asarray(a)[sel], dtype=torch.float32)

                shaped = self.model.with_shape(t(betas))
                posed = shaped.with_pose(t(root), t(quats))
                out.append(posed.skin()[:, keep].double().numpy())
        return np.concatenate(out) if out else np.zeros((0, len(self.mesh.keep), 3))
