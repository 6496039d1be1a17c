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

"""Near-plane clipping in camera space, and the cv2 drawing of clipped world geometry.

Why clip: a segment or polygon crossing the camera plane projects to nonsense (or to infinity);
cv2 draws in fixed point (`SHIFT` fractional bits) for subpixel anti-aliased lines.
"""

from __future__ import annotations

import cv2
import numpy as np

from egoallo_ros.viz.camera import Camera

#: Fixed-point bits for subpixel cv2 drawing.
SHIFT = 4
#: Near plane (m): geometry closer to the camera than this is clipped.
NEAR = 0.05


def clip_segments(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip camera-space segments (N, 3) to z >= near; returns the visible parts."""
    za, zb = a[:, 2], b[:, 2]
    keep = (za >= NEAR) | (zb >= NEAR)
    a, b, za, zb = a[keep], b[keep], za[keep], zb[keep]
    t = np.clip((NEAR - za) / np.where(np.abs(zb - za) < 1e-12, 1e-12, zb - za), 0.0, 1.0)
    a2 = np.where((za < NEAR)[:, None], a + t[:, None] * (b - a), a)
    b2 = np.where((zb < NEAR)[:, None], a + t[:, None] * (b - a), b)
    return a2, b2


def clip_polygon(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-space polygon (N, 3) against z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        cur, nxt = poly[i], poly[(i + 1) % n]
        cin, nin = cur[2] >= NEAR, nxt[2] >= NEAR
        if cin:
            out.append(cur)
        if cin != nin:
            t = (NEAR - cur[2]) / (nxt[2] - cur[2])
            out.append(cur + t * (nxt - cur))
    return np.array(out).reshape(-1, 3)


def fixed_point(px: np.ndarray) -> np.ndarray:
    """Pixels -> cv2 fixed-point int32 (clamped so huge off-screen values do not overflow)."""
    return np.round(np.clip(px, -1e5, 1e5) * (1 << SHIFT)).astype(np.int32)


def draw_segments(img: np.ndarray, cam: Camera, a: np.ndarray, b: np.ndarray, color: tuple,
                  thickness: int) -> None:
    """Draw world segments a[i]-b[i] (N, 3), clipped to the near plane."""
    ca, cb = clip_segments(cam.to_cam(a), cam.to_cam(b))
    if not len(ca):
        return
    pa, pb = fixed_point(cam.project(ca)), fixed_point(cam.project(cb))
    for p, q in zip(pa, pb):
        cv2.line(img, tuple(p), tuple(q), color, thickness, cv2.LINE_AA, SHIFT)


def draw_polyline(img: np.ndarray, cam: Camera, pts: np.ndarray, color: tuple,
                  thickness: int) -> None:
    """Draw a world polyline (N, 3)."""
    if len(pts) >= 2:
        draw_segments(img, cam, pts[:-1], pts[1:], color, thickness)
