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

"""The follow camera: a pinhole that looks at the time-smoothed pelvis from a fixed azimuth.

By default a front-left three-quarter view of the mean facing direction, so the floor grid shows
how far the person walks while the body stays centred.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egoallo_ros.geometry.numpy_se3 import quat_apply
from egoallo_ros.viz.inputs import RenderInput
from egoallo_ros.viz.options import RenderOptions


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: `R_cam_world` rows are right, down, forward; pixels of the render."""

    R_cam_world: np.ndarray
    eye: np.ndarray
    focal: float
    width: int
    height: int

    def to_cam(self, p: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera coordinates (..., 3), z forward."""
        return (np.asarray(p) - self.eye) @ self.R_cam_world.T

    def project(self, pc: np.ndarray) -> np.ndarray:
        """Camera points (..., 3) with z > 0 -> pixels (..., 2)."""
        z = np.maximum(pc[..., 2:3], 1e-6)
        return self.focal * pc[..., :2] / z + np.array([self.width, self.height]) / 2.0


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World -> camera rotation (3, 3) looking from `eye` at `target` with world +Z up."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, np.array([0.0, 0.0, 1.0]))
    r = r / max(np.linalg.norm(r), 1e-9)
    return np.stack([r, np.cross(f, r), f])


def smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge padding; x (T, D)."""
    if sigma <= 0 or x.shape[0] < 2:
        return x.copy()
    r = int(3 * sigma)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(x, ((r, r), (0, 0)), mode="edge")
    return np.stack([np.convolve(pad[:, d], k, mode="valid") for d in range(x.shape[1])], 1)


def auto_azimuth(inp: RenderInput) -> float:
    """Camera azimuth (deg): 65° to the person's left of their mean facing direction."""
    fwd = quat_apply(inp.Ts_world_cpf[:, :4], np.array([0.0, 0.0, 1.0]))[:, :2]
    mean = fwd.sum(0)
    facing = np.degrees(np.arctan2(mean[1], mean[0])) if np.linalg.norm(mean) > 1e-6 else 0.0
    return float(facing + 65.0)


def follow_cameras(inp: RenderInput, opts: RenderOptions) -> list[Camera]:
    """
    One camera per frame (T), following the person at a fixed azimuth.

    It looks at the smoothed pelvis (x, y) at the middle of the body's height, so a standing
    body fills the frame from feet to head and a crouching (or implausible) one stays in view.
    """
    s = opts.supersample
    W, H = opts.width * s, opts.height * s
    focal = 0.5 * H / np.tan(np.radians(opts.fov_deg) / 2.0)
    body_z = inp.joints_world[:, :22, 2]
    mid_z = 0.5 * (body_z.max(1) + body_z.min(1))  # centre of the body's vertical extent
    centre = smooth(np.concatenate([inp.joints_world[:, 0, :2], mid_z[:, None]], 1),
                    opts.smooth_frames)
    az = np.radians(opts.azimuth_deg if opts.azimuth_deg is not None else auto_azimuth(inp))
    el = np.radians(opts.elevation_deg)
    offset = opts.distance_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                         np.sin(el)])
    cams = []
    for target in centre:
        eye = target + offset
        cams.append(Camera(look_at(eye, target), eye, focal, W, H))
    return cams
