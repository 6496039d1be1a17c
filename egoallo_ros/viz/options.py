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

"""How rendered frames look: one options record for the camera, the layers and the size."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RenderOptions:
    """How frames look. Sizes are output pixels; `face_cell_m` sets the mesh decimation."""

    mode: str = "mesh"  # "mesh" or "skeleton"
    width: int = 640
    height: int = 480
    supersample: int = 2
    azimuth_deg: float | None = None  # camera direction from the person; None = auto
    elevation_deg: float = 16.0
    distance_m: float = 3.8
    fov_deg: float = 42.0
    face_cell_m: float = 0.028
    smooth_frames: float = 12.0  # Gaussian sigma of the camera target, in frames
    show_points: bool = True
    show_image: bool = True
    label: str = ""
