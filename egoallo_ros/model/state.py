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

"""The denoised state (the reference's EgoDenoiseTraj) and its packing into one vector per frame.

Packed layout, per frame: [betas 16 | body rotmats 21·9 | contacts 21 | hand rotmats 30·9],
rotation matrices flattened row-major, no normalization (496 dims with hands, 226 without).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from egoallo_ros.geometry import project_to_so3

NUM_BETAS = 16
NUM_BODY_JOINTS = 21
NUM_HAND_JOINTS = 30


@dataclass(frozen=True)
class DenoiseState:
    """What the motion prior generates for each frame; leading dims are (samples, …)."""

    #: (..., T, 16) body shape coefficients.
    betas: Tensor
    #: (..., T, 21, 3, 3) local rotations of the 21 body joints.
    body_rotmats: Tensor
    #: (..., T, 21) raw predicted foot/joint contact values.
    contacts: Tensor
    #: (..., T, 30, 3, 3) local hand rotations, 15 left then 15 right; None without hands.
    hand_rotmats: Tensor | None

    def pack(self) -> Tensor:
        """The packed vector x (..., T, 496) (or 226 without hands)."""
        batch = self.betas.shape[:-1]
        parts = [
            self.betas,
            self.body_rotmats.reshape(batch + (NUM_BODY_JOINTS * 9,)),
            self.contacts,
        ]
        if self.hand_rotmats is not None:
            parts.append(self.hand_rotmats.reshape(batch + (NUM_HAND_JOINTS * 9,)))
        return torch.cat(parts, dim=-1)

    @staticmethod
    def unpack(x: Tensor, include_hands: bool = True,
               project_rotmats: bool = False) -> "DenoiseState":
        """Split a packed x (..., T, 496 or 226); optionally SVD-project body rotmats only.

        The reference projects only the body rotations after blending windows; hands stay raw.
        """
        expected = 16 + 189 + 21 + (270 if include_hands else 0)
        if x.shape[-1] != expected:
            raise ValueError(f"packed state has {x.shape[-1]} dims, expected {expected}")
        batch = x.shape[:-1]
        betas = x[..., :16]
        body = x[..., 16:205].reshape(batch + (NUM_BODY_JOINTS, 3, 3))
        contacts = x[..., 205:226]
        hands = x[..., 226:496].reshape(batch + (NUM_HAND_JOINTS, 3, 3)) if include_hands else None
        if project_rotmats:
            body = project_to_so3(body)
        return DenoiseState(betas, body, contacts, hands)

    def apply(self, fn: Callable[[Tensor], Tensor]) -> "DenoiseState":
        """Apply fn to every tensor field (e.g. slicing frames or moving devices)."""
        return DenoiseState(
            fn(self.betas), fn(self.body_rotmats), fn(self.contacts),
            None if self.hand_rotmats is None else fn(self.hand_rotmats),
        )
