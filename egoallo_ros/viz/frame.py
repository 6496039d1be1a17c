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

"""One rendered frame: its layers drawn back to front with the follow camera.

Sky, floor grid, point cloud, shadow, head path, mesh or skeleton, contacts, CPF frustum,
observed wrists, then the text overlay and the head-camera picture in picture.

Frames are drawn at `supersample` times the output size and shrunk with area filtering
(anti-aliasing). Everything is RGB uint8.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Sequence

import cv2
import numpy as np

from egoallo_ros.body.joints import FOOT_JOINTS_52, JOINT_NAMES, SMPLH_PARENT_INDICES
from egoallo_ros.geometry.numpy_se3 import quat_apply
from egoallo_ros.viz.camera import Camera, follow_cameras
from egoallo_ros.viz.clipping import (
    clip_polygon,
    clip_segments,
    draw_polyline,
    draw_segments,
    fixed_point,
    NEAR,
    SHIFT,
)
from egoallo_ros.viz.inputs import RenderInput
from egoallo_ros.viz.options import RenderOptions
from egoallo_ros.viz.skinning import MeshPoser

#: 52-joint parents (-1 for the pelvis), from the 51-joint table.
PARENTS_52: tuple[int, ...] = (-1,) + tuple(p + 1 for p in SMPLH_PARENT_INDICES)
CONTACT_THRESHOLD = 0.5

# Colours (RGB, 0-255).
SKY_TOP = np.array([214, 222, 232])
SKY_HORIZON = np.array([244, 246, 248])
FLOOR = (226, 224, 218)
GRID_MINOR = (200, 198, 192)
GRID_MAJOR = (172, 170, 164)
BODY = np.array([150, 176, 214])
CONTACT = np.array([40, 175, 80])
LEFT = (60, 110, 200)
RIGHT = (200, 70, 60)
CENTRE = (110, 110, 120)
PATH_PAST = (215, 120, 20)
PATH_FUTURE = (240, 200, 150)
FRUSTUM = (30, 60, 120)
WRIST_OBS = (200, 40, 170)
POINTS = (120, 124, 130)
TEXT = (40, 40, 40)

#: Head-camera images older than this are not shown.
IMAGE_MAX_AGE_S = 1.0


@dataclass
class FrameRenderer:
    """Draws frames of one RenderInput with per-frame follow cameras."""

    inp: RenderInput
    opts: RenderOptions = field(default_factory=RenderOptions)
    poser: MeshPoser | None = None

    def __post_init__(self) -> None:
        """Cameras for every frame; the mesh poser only when the mesh is drawn."""
        if self.opts.mode not in ("mesh", "skeleton"):
            raise ValueError(f"mode must be 'mesh' or 'skeleton', got {self.opts.mode!r}")
        if self.opts.mode == "mesh" and not self.inp.has_mesh:
            raise ValueError(f"{self.inp.source}: no root/rotations/betas to pose a mesh; "
                             "render --skeleton instead")
        self.cams = follow_cameras(self.inp, self.opts)
        if self.opts.mode == "mesh" and self.poser is None:
            self.poser = MeshPoser(self.opts.face_cell_m)
        self._sky = self._sky_gradient()
        self._images = list(self.inp.images)
        self._points = None
        if self.inp.points is not None and len(self.inp.points) and self.opts.show_points:
            pts = self.inp.points
            if len(pts) > 40000:
                pts = pts[np.random.default_rng(0).choice(len(pts), 40000, replace=False)]
            self._points = pts

    def _sky_gradient(self) -> np.ndarray:
        s = self.opts.supersample
        H, W = self.opts.height * s, self.opts.width * s
        t = np.linspace(0.0, 1.0, H)[:, None]
        rows = (SKY_TOP * (1 - t) + SKY_HORIZON * t).astype(np.uint8)
        return np.repeat(rows[:, None, :], W, axis=1)

    def render(self, frames: Sequence[int]) -> Iterator[np.ndarray]:
        """Yield (H, W, 3) uint8 RGB images for the given frame indices."""
        frames = list(frames)
        verts = None
        for k0 in range(0, len(frames), 32):
            chunk = frames[k0:k0 + 32]
            if self.poser is not None and self.opts.mode == "mesh":
                verts = self.poser.verts(self.inp, chunk)
            for k, t in enumerate(chunk):
                yield self.frame(t, None if verts is None else verts[k])

    def frame(self, t: int, verts: np.ndarray | None = None) -> np.ndarray:
        """One image (H, W, 3) of frame t; `verts` (V', 3) are posed here if not given."""
        inp, cam = self.inp, self.cams[t]
        if self.opts.mode == "mesh" and verts is None:
            verts = self._mesh_poser().verts(inp, [t])[0]
        img = self._sky.copy()
        centre = inp.joints_world[t, 0].copy()
        centre[2] = inp.floor_z
        self._floor(img, cam, centre)
        if self._points is not None:
            self._draw_points(img, cam, centre, self._points)
        self._shadow(img, cam, t, verts)
        self._path(img, cam, t)
        if self.opts.mode == "mesh":
            assert verts is not None  # given, or posed above
            self._mesh(img, cam, t, verts)
        else:
            self._skeleton(img, cam, t)
        self._contacts(img, cam, t)
        self._frustum(img, cam, t)
        self._wrists(img, cam, t)
        out = cv2.resize(img, (self.opts.width, self.opts.height), interpolation=cv2.INTER_AREA)
        self._overlay(out, t)
        return out

    def _mesh_poser(self) -> MeshPoser:
        """The poser of the mesh layers (`__post_init__` makes one in mesh mode)."""
        if self.poser is None:
            raise ValueError("drawing the mesh needs a MeshPoser (render in mesh mode)")
        return self.poser

    # Layers, back to front.

    def _floor(self, img: np.ndarray, cam: Camera, centre: np.ndarray) -> None:
        z = self.inp.floor_z
        R = 12.0
        quad = np.array([[-R, -R, 0], [R, -R, 0], [R, R, 0], [-R, R, 0]]) + [*centre[:2], z]
        poly = clip_polygon(cam.to_cam(quad))
        if len(poly) >= 3:
            cv2.fillPoly(img, [fixed_point(cam.project(poly))], FLOOR, cv2.LINE_AA, SHIFT)
        g0 = np.round(centre[:2])
        ext = 6.0
        ticks = np.arange(-ext, ext + 1e-9, 0.5)
        for major in (False, True):
            sel = ticks[np.isclose(ticks % 1.0, 0.0) == major]
            xs, ys = g0[0] + sel, g0[1] + sel
            a = np.concatenate([np.stack([xs, np.full_like(xs, g0[1] - ext)], 1),
                                np.stack([np.full_like(ys, g0[0] - ext), ys], 1)])
            b = np.concatenate([np.stack([xs, np.full_like(xs, g0[1] + ext)], 1),
                                np.stack([np.full_like(ys, g0[0] + ext), ys], 1)])
            zcol = np.full((len(a), 1), z)
            draw_segments(img, cam, np.hstack([a, zcol]), np.hstack([b, zcol]),
                          GRID_MAJOR if major else GRID_MINOR, 2 if major else 1)

    def _draw_points(self, img: np.ndarray, cam: Camera, centre: np.ndarray,
                     pts: np.ndarray) -> None:
        near = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) < 6.0
        pc = cam.to_cam(pts[near])
        pc = pc[pc[:, 2] > NEAR]
        uv = np.round(cam.project(pc)).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] >= 0) & (
            uv[:, 1] < cam.height - 1)
        uv = uv[ok]
        for du in (0, 1):
            for dv in (0, 1):
                img[uv[:, 1] + dv, uv[:, 0] + du] = POINTS

    def _shadow(self, img: np.ndarray, cam: Camera, t: int, verts: np.ndarray | None) -> None:
        """Darken the floor under the body (a vertical projection): a cheap depth cue."""
        z = self.inp.floor_z
        mask = np.zeros((img.shape[0], img.shape[1]), np.uint8)
        if verts is not None:
            flat = verts.copy()
            flat[:, 2] = z
            pc = cam.to_cam(flat)
            tri = pc[self._mesh_poser().mesh.faces]
            ok = (tri[..., 2] > NEAR).all(1)
            if ok.any():
                cv2.fillPoly(mask, list(fixed_point(cam.project(tri[ok]))), 255, cv2.LINE_8, SHIFT)
        else:
            J = self.inp.joints_world[t].copy()
            J[:, 2] = z
            for j, p in enumerate(PARENTS_52[:22]):
                if p >= 0:
                    seg_a, seg_b = clip_segments(cam.to_cam(J[[p]]), cam.to_cam(J[[j]]))
                    if len(seg_a):
                        r = self._px_radius(seg_a[0, 2], 0.05)
                        cv2.line(mask, tuple(fixed_point(cam.project(seg_a))[0]),
                                 tuple(fixed_point(cam.project(seg_b))[0]), 255, r, cv2.LINE_AA,
                                 SHIFT)
        x, y, w, h = cv2.boundingRect(mask)
        if w == 0 or h == 0:
            return
        sigma = 2.0 * self.opts.supersample
        pad = int(3 * sigma) + 1
        x0, y0 = max(0, x - pad), max(0, y - pad)
        x1, y1 = min(mask.shape[1], x + w + pad), min(mask.shape[0], y + h + pad)
        roi = cv2.GaussianBlur(mask[y0:y1, x0:x1], (0, 0), sigma)
        dark = 1.0 - 0.28 * (roi.astype(np.float32) / 255.0)
        img[y0:y1, x0:x1] = (img[y0:y1, x0:x1] * dark[..., None]).astype(np.uint8)

    def _path(self, img: np.ndarray, cam: Camera, t: int) -> None:
        s = self.opts.supersample
        p = self.inp.Ts_world_cpf[:, 4:]
        flat = p.copy()
        flat[:, 2] = self.inp.floor_z
        draw_polyline(img, cam, flat[: t + 1], (205, 190, 170), 1 * s)  # its trace on the floor
        draw_polyline(img, cam, p[t:], PATH_FUTURE, 1 * s)
        draw_polyline(img, cam, p[: t + 1], PATH_PAST, 2 * s)

    def _mesh(self, img: np.ndarray, cam: Camera, t: int, verts: np.ndarray) -> None:
        mesh = self._mesh_poser().mesh
        pc = cam.to_cam(verts)
        tri = pc[mesh.faces]  # (F, 3, 3)
        ok = (tri[..., 2] > NEAR).all(1)
        tri, fj = tri[ok], mesh.face_joint[ok]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        light = np.array([-0.35, -0.7, -0.62])
        light /= np.linalg.norm(light)
        shade = 0.38 + 0.62 * np.abs(n @ light)
        base = np.tile(BODY.astype(np.float64), (len(tri), 1))
        if self.inp.contacts is not None:
            c = np.zeros(52)
            c[1:22] = np.clip(self.inp.contacts[t], 0.0, 1.0)
            foot = np.isin(fj, FOOT_JOINTS_52)
            w = c[fj[foot]][:, None]
            base[foot] = (1 - w) * base[foot] + w * CONTACT
        colors = np.clip(base * shade[:, None], 0, 255).astype(np.int32).tolist()
        px = fixed_point(cam.project(tri))
        order = np.argsort(-tri[..., 2].mean(1))
        for i in order:
            cv2.fillConvexPoly(img, px[i], colors[i], cv2.LINE_8, SHIFT)

    def _px_radius(self, z: float, radius_m: float) -> int:
        return max(1, int(round(self.cams[0].focal * radius_m / max(z, NEAR))))

    def _skeleton(self, img: np.ndarray, cam: Camera, t: int) -> None:
        J = cam.to_cam(self.inp.joints_world[t])
        c = np.zeros(52)
        if self.inp.contacts is not None:
            c[1:22] = self.inp.contacts[t]
        items = []
        for j, p in enumerate(PARENTS_52):
            if p < 0:
                continue
            hand = j >= 22
            items.append(((J[j, 2] + J[p, 2]) / 2, "bone", j, p, 0.008 if hand else 0.028))
        for j in range(52):
            items.append((J[j, 2] - 1e-3, "joint", j, -1, 0.011 if j >= 22 else 0.04))
        for z, kind, j, p, r in sorted(items, key=lambda e: -e[0]):
            name = JOINT_NAMES[j]
            color: tuple[int, ...] = LEFT if name.startswith("left") else RIGHT if name.startswith(
                "right") else CENTRE
            if kind == "bone":
                a, b = clip_segments(J[[p]], J[[j]])
                if len(a):
                    w = 2 * self._px_radius(z, r)
                    cv2.line(img, tuple(fixed_point(cam.project(a))[0]),
                             tuple(fixed_point(cam.project(b))[0]), color, w, cv2.LINE_AA,
                             SHIFT)
            elif J[j, 2] > NEAR:
                if j in FOOT_JOINTS_52 and c[j] > CONTACT_THRESHOLD:
                    color = tuple(int(v) for v in CONTACT)
                shade = tuple(int(0.75 * v) for v in color)
                rad = self._px_radius(z, r)
                cv2.circle(img, tuple(fixed_point(cam.project(J[j]))), rad << SHIFT, color, -1,
                           cv2.LINE_AA, SHIFT)
                cv2.circle(img, tuple(fixed_point(cam.project(J[j]))), rad << SHIFT, shade,
                           max(1, self.opts.supersample), cv2.LINE_AA, SHIFT)

    def _contacts(self, img: np.ndarray, cam: Camera, t: int) -> None:
        """A ring on the floor under each foot joint in contact."""
        if self.inp.contacts is None:
            return
        s = self.opts.supersample
        for j in FOOT_JOINTS_52:
            if self.inp.contacts[t, j - 1] <= CONTACT_THRESHOLD:
                continue
            p = self.inp.joints_world[t, j].copy()
            p[2] = self.inp.floor_z
            ang = np.linspace(0, 2 * np.pi, 25)
            ring = p + 0.07 * np.stack([np.cos(ang), np.sin(ang), 0 * ang], 1)
            draw_polyline(img, cam, ring, tuple(int(v) for v in CONTACT), 2 * s)

    def _frustum(self, img: np.ndarray, cam: Camera, t: int) -> None:
        """The CPF as a small camera frustum (CPF axes: x left, y up, z forward)."""
        s = self.opts.supersample
        T = self.inp.Ts_world_cpf[t]
        d = 0.14
        hw = d * np.tan(np.radians(50.0))
        corners = np.array([[hw, hw, d], [-hw, hw, d], [-hw, -hw, d], [hw, -hw, d]])
        tip = np.array([[0.0, 1.6 * hw, d]])  # marks "up"
        w = quat_apply(T[:4], np.concatenate([corners, tip])) + T[4:]
        apex = np.repeat(T[None, 4:], 4, 0)
        draw_segments(img, cam, apex, w[:4], FRUSTUM, s)
        draw_segments(img, cam, w[:4], np.roll(w[:4], -1, 0), FRUSTUM, 2 * s)
        draw_segments(img, cam, w[[0, 1]], np.repeat(w[4:5], 2, 0), FRUSTUM, s)
        pc = cam.to_cam(T[4:])
        if pc[2] > NEAR:
            cv2.circle(img, tuple(fixed_point(cam.project(pc))), (3 * s) << SHIFT, FRUSTUM, -1,
                       cv2.LINE_AA, SHIFT)

    def _wrists(self, img: np.ndarray, cam: Camera, t: int) -> None:
        """Observed wrists (magenta) joined to the estimated wrists (their residual)."""
        obs = self.inp.wrist_obs
        if obs is None:
            return
        s = self.opts.supersample
        for side, j in ((0, 20), (1, 21)):
            o = obs[t, side]
            if not np.all(np.isfinite(o)):
                continue
            draw_segments(img, cam, o[None], self.inp.joints_world[t, j][None], WRIST_OBS, 1 * s)
            pc = cam.to_cam(o)
            if pc[2] > NEAR:
                r = self._px_radius(pc[2], 0.03)
                cv2.circle(img, tuple(fixed_point(cam.project(pc))), r << SHIFT, WRIST_OBS, 2 * s,
                           cv2.LINE_AA, SHIFT)

    def _overlay(self, out: np.ndarray, t: int) -> None:
        """Time, frame, contacts and the latest head-camera image (picture in picture)."""
        inp = self.inp
        secs = (int(inp.timestamps_ns[t]) - int(inp.timestamps_ns[0])) * 1e-9
        text = f"{secs:6.2f} s  frame {t + 1}/{inp.num_frames}"
        if self.opts.label:
            text = f"{self.opts.label}  {text}"
        scale = max(0.35, out.shape[0] / 900)
        cv2.putText(out, text, (8, int(22 * scale / 0.5)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    TEXT, 1, cv2.LINE_AA)
        if inp.contacts is not None:
            c = inp.contacts[t]
            feet = [("L", c[6] > CONTACT_THRESHOLD or c[9] > CONTACT_THRESHOLD),
                    ("R", c[7] > CONTACT_THRESHOLD or c[10] > CONTACT_THRESHOLD)]
            x = 8
            y = out.shape[0] - 10
            cv2.putText(out, "contact", (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT, 1,
                        cv2.LINE_AA)
            x += int(62 * scale / 0.5)
            for name, on in feet:
                color = tuple(int(v) for v in CONTACT) if on else (190, 190, 190)
                cv2.circle(out, (x + 6, y - 5), 6, color, -1, cv2.LINE_AA)
                cv2.putText(out, name, (x + 15, y), cv2.FONT_HERSHEY_SIMPLEX, scale, TEXT, 1,
                            cv2.LINE_AA)
                x += int(40 * scale / 0.5)
        if self.opts.show_image and self._images:
            self._picture_in_picture(out, int(inp.timestamps_ns[t]))

    def _picture_in_picture(self, out: np.ndarray, stamp: int) -> None:
        stamps = [s for s, _ in self._images]
        i = int(np.searchsorted(stamps, stamp, side="right")) - 1
        age = (stamp - stamps[i]) * 1e-9 if i >= 0 else np.inf
        if age > IMAGE_MAX_AGE_S:  # a stale view would mislead
            return
        jpeg = self._images[i][1]
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            return
        side = out.shape[0] // 3
        # Aria's RGB sensor is mounted sideways: a quarter turn clockwise makes it upright.
        bgr = cv2.rotate(bgr, cv2.ROTATE_90_CLOCKWISE)
        thumb = cv2.resize(bgr, (side, side), interpolation=cv2.INTER_AREA)[..., ::-1]
        x0 = out.shape[1] - side - 8
        out[8:8 + side, x0:x0 + side] = thumb
        cv2.rectangle(out, (x0 - 1, 7), (x0 + side, 8 + side), FRUSTUM, 1)
        cv2.putText(out, f"rgb ({age:.2f} s old)", (x0 + 4, 8 + side - 6),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
