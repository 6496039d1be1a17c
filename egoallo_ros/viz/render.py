"""
Offscreen renders of an estimate: skinned mesh or skeleton, floor, head path, CPF frustum.

Why a small OpenCV rasterizer and not matplotlib 3-D: matplotlib sorts a whole Poly3DCollection
badly and takes seconds per frame, while a painter's-algorithm fill of a decimated mesh (about
5,000 triangles) takes tens of milliseconds, so full-rate videos stay cheap on a CPU. Frames are
drawn at `supersample` times the output size and shrunk with area filtering (anti-aliasing).

The camera follows the person: it looks at the time-smoothed pelvis from a fixed world azimuth
(by default a front-left three-quarter view of the mean facing direction), so the floor grid
shows how far they walk while the body stays centred. Everything is RGB uint8 until written.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
import sys
from typing import Iterator, Sequence

import cv2
import numpy as np

from egoallo_ros.body.joints import FOOT_JOINTS_52, JOINT_NAMES, SMPLH_PARENT_INDICES
from egoallo_ros.geometry.numpy_se3 import quat_apply
from egoallo_ros.viz.inputs import load_input, RenderInput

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

_SHIFT = 4  # fixed-point bits for subpixel cv2 drawing
_NEAR = 0.05  # m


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


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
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
    centre = _smooth(np.concatenate([inp.joints_world[:, 0, :2], mid_z[:, None]], 1),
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


# --- clipping and drawing helpers -------------------------------------------------------------


def _clip_segments(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip camera-space segments (N, 3) to z >= near; returns the visible parts."""
    za, zb = a[:, 2], b[:, 2]
    keep = (za >= _NEAR) | (zb >= _NEAR)
    a, b, za, zb = a[keep], b[keep], za[keep], zb[keep]
    t = np.clip((_NEAR - za) / np.where(np.abs(zb - za) < 1e-12, 1e-12, zb - za), 0.0, 1.0)
    a2 = np.where((za < _NEAR)[:, None], a + t[:, None] * (b - a), a)
    b2 = np.where((zb < _NEAR)[:, None], a + t[:, None] * (b - a), b)
    return a2, b2


def _clip_polygon(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-space polygon (N, 3) against z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        cur, nxt = poly[i], poly[(i + 1) % n]
        cin, nin = cur[2] >= _NEAR, nxt[2] >= _NEAR
        if cin:
            out.append(cur)
        if cin != nin:
            t = (_NEAR - cur[2]) / (nxt[2] - cur[2])
            out.append(cur + t * (nxt - cur))
    return np.array(out).reshape(-1, 3)


def _fx(px: np.ndarray) -> np.ndarray:
    """Pixels -> cv2 fixed-point int32 (clamped so huge off-screen values do not overflow)."""
    return np.round(np.clip(px, -1e5, 1e5) * (1 << _SHIFT)).astype(np.int32)


def _lines(img: np.ndarray, cam: Camera, a: np.ndarray, b: np.ndarray, color: tuple,
           thickness: int) -> None:
    """Draw world segments a[i]-b[i] (N, 3), clipped to the near plane."""
    ca, cb = _clip_segments(cam.to_cam(a), cam.to_cam(b))
    if not len(ca):
        return
    pa, pb = _fx(cam.project(ca)), _fx(cam.project(cb))
    for p, q in zip(pa, pb):
        cv2.line(img, tuple(p), tuple(q), color, thickness, cv2.LINE_AA, _SHIFT)


def _polyline(img: np.ndarray, cam: Camera, pts: np.ndarray, color: tuple,
              thickness: int) -> None:
    """Draw a world polyline (N, 3)."""
    if len(pts) >= 2:
        _lines(img, cam, pts[:-1], pts[1:], color, thickness)


# --- mesh ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DecimatedMesh:
    """
    A vertex-clustered body mesh.

    keep (V',) original vertex ids; faces (F', 3) indices into `keep`; face_joint (F',) the
    52-joint index that dominates each face's skinning (to colour the feet by contact).
    """

    keep: np.ndarray
    faces: np.ndarray
    face_joint: np.ndarray


def decimate(verts: np.ndarray, faces: np.ndarray, weights: np.ndarray,
             cell_m: float) -> DecimatedMesh:
    """
    Vertex clustering on the rest mesh: one representative vertex per `cell_m` cube.

    verts (V, 3), faces (F, 3), weights (V, 52). The representative is an original vertex
    (the one nearest its cell's centroid), so the decimated mesh skins with the model's own
    weights; faces that collapse are dropped, duplicates kept once.
    """
    if cell_m <= 0:
        return DecimatedMesh(np.arange(len(verts)), faces.copy(), weights.argmax(1)[faces[:, 0]])
    keys = np.floor(verts / cell_m).astype(np.int64)
    _, cluster = np.unique(keys, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    n = int(cluster.max()) + 1
    centroid = np.zeros((n, 3))
    np.add.at(centroid, cluster, verts)
    centroid /= np.bincount(cluster, minlength=n)[:, None]
    dist = np.linalg.norm(verts - centroid[cluster], axis=1)
    order = np.lexsort((dist, cluster))  # by cluster, nearest first
    first = np.ones(len(order), dtype=bool)
    first[1:] = cluster[order][1:] != cluster[order][:-1]
    rep = order[first]  # rep[c] = representative vertex of cluster c
    f = cluster[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f, src = f[ok], faces[ok]
    _, uniq = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    uniq.sort()
    f, src = f[uniq], src[uniq]
    face_joint = weights[src].sum(1).argmax(1)
    return DecimatedMesh(rep, f, face_joint)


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

        assert inp.has_mesh, "mesh inputs missing"
        idx = np.asarray(frames, dtype=np.int64)
        keep = torch.as_tensor(self.mesh.keep)
        out = []
        with torch.no_grad():
            for k in range(0, len(idx), chunk):
                sel = idx[k:k + chunk]

                def t(a: np.ndarray) -> torch.Tensor:
                    return torch.as_tensor(np.asarray(a)[sel], dtype=torch.float32)

                shaped = self.model.with_shape(t(inp.betas))
                posed = shaped.with_pose(t(inp.Ts_world_root), t(inp.local_quats))
                out.append(posed.skin()[:, keep].double().numpy())
        return np.concatenate(out) if out else np.zeros((0, len(self.mesh.keep), 3))


# --- the frame renderer ---------------------------------------------------------------------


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
            verts = self.poser.verts(inp, [t])[0]
        img = self._sky.copy()
        centre = inp.joints_world[t, 0].copy()
        centre[2] = inp.floor_z
        self._floor(img, cam, centre)
        if self._points is not None:
            self._draw_points(img, cam, centre)
        self._shadow(img, cam, t, verts)
        self._path(img, cam, t)
        if self.opts.mode == "mesh":
            self._mesh(img, cam, t, verts)
        else:
            self._skeleton(img, cam, t)
        self._contacts(img, cam, t)
        self._frustum(img, cam, t)
        self._wrists(img, cam, t)
        out = cv2.resize(img, (self.opts.width, self.opts.height), interpolation=cv2.INTER_AREA)
        self._overlay(out, t)
        return out

    # Layers, back to front.

    def _floor(self, img: np.ndarray, cam: Camera, centre: np.ndarray) -> None:
        z = self.inp.floor_z
        R = 12.0
        quad = np.array([[-R, -R, 0], [R, -R, 0], [R, R, 0], [-R, R, 0]]) + [*centre[:2], z]
        poly = _clip_polygon(cam.to_cam(quad))
        if len(poly) >= 3:
            cv2.fillPoly(img, [_fx(cam.project(poly))], FLOOR, cv2.LINE_AA, _SHIFT)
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
            _lines(img, cam, np.hstack([a, zcol]), np.hstack([b, zcol]),
                   GRID_MAJOR if major else GRID_MINOR, 2 if major else 1)

    def _draw_points(self, img: np.ndarray, cam: Camera, centre: np.ndarray) -> None:
        pts = self._points
        near = np.linalg.norm(pts[:, :2] - centre[:2], axis=1) < 6.0
        pc = cam.to_cam(pts[near])
        pc = pc[pc[:, 2] > _NEAR]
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
        mask = np.zeros(img.shape[:2], np.uint8)
        if verts is not None:
            flat = verts.copy()
            flat[:, 2] = z
            pc = cam.to_cam(flat)
            tri = pc[self.poser.mesh.faces]
            ok = (tri[..., 2] > _NEAR).all(1)
            if ok.any():
                cv2.fillPoly(mask, list(_fx(cam.project(tri[ok]))), 255, cv2.LINE_8, _SHIFT)
        else:
            J = self.inp.joints_world[t].copy()
            J[:, 2] = z
            for j, p in enumerate(PARENTS_52[:22]):
                if p >= 0:
                    seg_a, seg_b = _clip_segments(cam.to_cam(J[[p]]), cam.to_cam(J[[j]]))
                    if len(seg_a):
                        r = self._px_radius(seg_a[0, 2], 0.05)
                        cv2.line(mask, tuple(_fx(cam.project(seg_a))[0]),
                                 tuple(_fx(cam.project(seg_b))[0]), 255, r, cv2.LINE_AA,
                                 _SHIFT)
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
        _polyline(img, cam, flat[: t + 1], (205, 190, 170), 1 * s)  # its trace on the floor
        _polyline(img, cam, p[t:], PATH_FUTURE, 1 * s)
        _polyline(img, cam, p[: t + 1], PATH_PAST, 2 * s)

    def _mesh(self, img: np.ndarray, cam: Camera, t: int, verts: np.ndarray) -> None:
        mesh = self.poser.mesh
        pc = cam.to_cam(verts)
        tri = pc[mesh.faces]  # (F, 3, 3)
        ok = (tri[..., 2] > _NEAR).all(1)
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
        px = _fx(cam.project(tri))
        order = np.argsort(-tri[..., 2].mean(1))
        for i in order:
            cv2.fillConvexPoly(img, px[i], colors[i], cv2.LINE_8, _SHIFT)

    def _px_radius(self, z: float, radius_m: float) -> int:
        return max(1, int(round(self.cams[0].focal * radius_m / max(z, _NEAR))))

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
            color = LEFT if name.startswith("left") else RIGHT if name.startswith(
                "right") else CENTRE
            if kind == "bone":
                a, b = _clip_segments(J[[p]], J[[j]])
                if len(a):
                    w = 2 * self._px_radius(z, r)
                    cv2.line(img, tuple(_fx(cam.project(a))[0]), tuple(_fx(cam.project(b))[0]),
                             color, w, cv2.LINE_AA, _SHIFT)
            elif J[j, 2] > _NEAR:
                if j in FOOT_JOINTS_52 and c[j] > CONTACT_THRESHOLD:
                    color = tuple(int(v) for v in CONTACT)
                shade = tuple(int(0.75 * v) for v in color)
                rad = self._px_radius(z, r)
                cv2.circle(img, tuple(_fx(cam.project(J[j]))), rad << _SHIFT, color, -1,
                           cv2.LINE_AA, _SHIFT)
                cv2.circle(img, tuple(_fx(cam.project(J[j]))), rad << _SHIFT, shade,
                           max(1, self.opts.supersample), cv2.LINE_AA, _SHIFT)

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
            _polyline(img, cam, ring, tuple(int(v) for v in CONTACT), 2 * s)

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
        _lines(img, cam, apex, w[:4], FRUSTUM, s)
        _lines(img, cam, w[:4], np.roll(w[:4], -1, 0), FRUSTUM, 2 * s)
        _lines(img, cam, w[[0, 1]], np.repeat(w[4:5], 2, 0), FRUSTUM, s)
        pc = cam.to_cam(T[4:])
        if pc[2] > _NEAR:
            cv2.circle(img, tuple(_fx(cam.project(pc))), (3 * s) << _SHIFT, FRUSTUM, -1,
                       cv2.LINE_AA, _SHIFT)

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
            _lines(img, cam, o[None], self.inp.joints_world[t, j][None], WRIST_OBS, 1 * s)
            pc = cam.to_cam(o)
            if pc[2] > _NEAR:
                r = self._px_radius(pc[2], 0.03)
                cv2.circle(img, tuple(_fx(cam.project(pc))), r << _SHIFT, WRIST_OBS, 2 * s,
                           cv2.LINE_AA, _SHIFT)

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


# --- outputs --------------------------------------------------------------------------------


def contact_sheet(images: Sequence[np.ndarray], cols: int = 4, pad: int = 4) -> np.ndarray:
    """Tile equally sized (H, W, 3) images into a grid, row major, on white."""
    n = len(images)
    cols = max(1, min(cols, n))
    rows = -(-n // cols)
    H, W = images[0].shape[:2]
    sheet = np.full((rows * H + (rows + 1) * pad, cols * W + (cols + 1) * pad, 3), 255,
                    np.uint8)
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        y, x = pad + r * (H + pad), pad + c * (W + pad)
        sheet[y:y + H, x:x + W] = im
    return sheet


def write_mp4(images: Iterator[np.ndarray], path: Path, fps: float) -> int:
    """Write RGB frames with OpenCV's mp4v encoder; returns the frame count."""
    writer = None
    n = 0
    try:
        for im in images:
            if writer is None:
                h, w = im.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():
                    raise ValueError(f"{path}: OpenCV cannot open an mp4v writer here")
            writer.write(np.ascontiguousarray(im[..., ::-1]))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n


def write_gif(images: Iterator[np.ndarray], path: Path, fps: float) -> int:
    """Write RGB frames as a looping GIF with Pillow (one adaptive palette per frame)."""
    from PIL import Image

    frames = [Image.fromarray(im).quantize(colors=256, method=Image.Quantize.MEDIANCUT)
              for im in images]
    if not frames:
        raise ValueError("no frames to write")
    frames[0].save(path, save_all=True, append_images=frames[1:], loop=0,
                   duration=max(20, int(round(1000.0 / fps))), disposal=1)
    return len(frames)


def write_png(image: np.ndarray, path: Path) -> None:
    """Write one RGB image as PNG."""
    from PIL import Image

    Image.fromarray(image).save(path)


@dataclass(frozen=True)
class RenderReport:
    """What `render` wrote."""

    path: Path
    frames: int
    fps: float
    mode: str
    size: tuple[int, int]


def sheet_frames(T: int, tiles: int) -> list[int]:
    """`tiles` frame indices spread evenly over T frames, first and last included."""
    tiles = max(1, min(tiles, T))
    return sorted({int(round(x)) for x in np.linspace(0, T - 1, tiles)})


def render(inp: str | Path | RenderInput, out: str | Path, sample: int = 0,
           fps: float | None = None, every: int | None = None, mode: str | None = None,
           opts: RenderOptions = RenderOptions(), tiles: int = 8, cols: int = 4,
           ) -> RenderReport:
    """
    Render an input (path or RenderInput) to .mp4, .gif or a .png contact sheet.

    mode None draws the mesh when the input can pose it, else the skeleton. Videos use every
    `every`-th frame (default 1) at `fps` (default: the input rate / every). A PNG shows `tiles`
    evenly spaced frames, or every `every`-th frame when `every` is given (at most 48).
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".gif", ".png"):
        raise ValueError(f"{out}: output must end in .mp4, .gif or .png")
    if every is not None and every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    data = inp if isinstance(inp, RenderInput) else load_input(inp, sample)
    if mode is None:
        mode = "mesh" if data.has_mesh else "skeleton"
    opts = replace(opts, mode=mode)
    renderer = FrameRenderer(data, opts)
    out.parent.mkdir(parents=True, exist_ok=True)
    T = data.num_frames
    if suffix == ".png":
        if every is not None:
            frames = list(range(0, T, every))
            if len(frames) > 48:
                print(f"render: {len(frames)} frames is too many tiles, keeping 48",
                      file=sys.stderr)
                frames = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, 48)]
        else:
            frames = sheet_frames(T, tiles)
        images = list(renderer.render(frames))
        sheet = images[0] if len(images) == 1 else contact_sheet(images, cols)
        write_png(sheet, out)
        return RenderReport(out, len(frames), 0.0, mode, (sheet.shape[1], sheet.shape[0]))
    step = every or 1
    frames = list(range(0, T, step))
    rate = fps if fps is not None else data.fps() / step
    if rate <= 0:
        raise ValueError(f"--fps must be > 0, got {rate}")
    writer = write_mp4 if suffix == ".mp4" else write_gif
    n = writer(renderer.render(frames), out, rate)
    return RenderReport(out, n, rate, mode, (opts.width, opts.height))
