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

"""Aria RGB cameras: pinhole, the fisheye model, rectification, CPF extrinsic.

Why in io: the camera is part of what an Aria recording is (its calibration), and both the
Aria → bag conversion (`io.aria_bag`) and the hand pipeline (`hands/`, above io) rectify with it.

Why a numpy copy of the Aria model: projectaria-tools loads the calibration and is the
reference, but it projects one point per call and its ``distort_by_calibration`` takes about a
second per 1408×1408 frame on this CPU. :class:`AriaFisheyeCamera` evaluates the same
FisheyeRadTanThinPrism (Fisheye624) projection vectorized, so a :class:`Rectifier` builds its
``cv2.remap`` table once (tests check both against projectaria-tools on the real VRS).

Conventions: camera frames are optical (x right, y down, z forward), pixel centres at integer
coordinates (as projectaria-tools and OpenCV), poses wxyz_xyz with ``T_a_b`` mapping b to a.
The reference rectifies the RGB stream to a linear pinhole 1408×1408 with f = 450 px and the
principal point ((W − 1)/2, (H − 1)/2) = (703.5, 703.5) that projectaria-tools gives; the image
is not rotated upright.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from egoallo_ros.geometry.numpy_se3 import pose_from_matrix, se3_compose, se3_inverse
from egoallo_ros.io.aria import (
    camera_calibration,
    load_device_calibration,
    T_device_cpf_from_calibration,
)

#: The reference's rectified RGB camera.
RECTIFIED_SIZE = 1408
RECTIFIED_FOCAL = 450.0
RGB_LABEL = "camera-rgb"
#: A plausible pinhole's focal lengths, in multiples of its larger image side: fields of view
#: from about 0.06° to 178°.
FOCAL_RANGE = (0.01, 1000.0)
#: How far outside the image (a fraction of its width or height) the principal point may lie.
PRINCIPAL_MARGIN = 0.5
#: Tolerance on the fixed entries of K (K[1, 0] = K[2, 0] = K[2, 1] = 0, K[2, 2] = 1).
_K_TOLERANCE = 1e-6
#: Causes of `pinhole_problem`, in the order they are checked.
PINHOLE_PROBLEMS = ("non_finite", "size", "focal", "principal_point", "not_pinhole")


def pinhole_problem(K: np.ndarray, width: int, height: int) -> tuple[str, str] | None:
    """Why K (3, 3) and a width × height image are no plausible pinhole: (cause, text), or None.

    Why: a CameraInfo comes from anywhere (a bag, a hostile publisher); the hand pipeline
    inverts K, solves PnP with it and fits in torch, so K = 1e39 (finite in float64, inf in
    float32), a zero focal length or a principal point far off the image would silently break
    every detection. Every bound is relative to the (uint32) image size, so an accepted K is
    far inside the float32 range. `cause` is one of `PINHOLE_PROBLEMS`.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        return "non_finite", f"K is not 3x3 finite values: {K.tolist()}"
    if width <= 0 or height <= 0:
        return "size", f"image size {width}x{height} is not positive"
    side = float(max(width, height))
    lo, hi = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not lo <= f <= hi:
            return "focal", (f"focal length {name} = {f:g} px is implausible for a {width}x"
                             f"{height} image (plausible: {lo:g} to {hi:g} px)")
    for name, c, size in (("cx", K[0, 2], width), ("cy", K[1, 2], height)):
        if not -PRINCIPAL_MARGIN * size <= c <= (1.0 + PRINCIPAL_MARGIN) * size:
            return "principal_point", (f"principal point {name} = {c:g} px is far outside "
                                       f"the {width}x{height} image")
    fixed = np.array([K[1, 0], K[2, 0], K[2, 1], K[2, 2] - 1.0])
    if np.any(np.abs(fixed) > _K_TOLERANCE) or abs(K[0, 1]) > K[0, 0]:
        return "not_pinhole", ("K is not a pinhole matrix [[fx s cx] [0 fy cy] [0 0 1]]: "
                               f"{K.tolist()}")
    return None


@dataclass(frozen=True)
class PinholeCamera:
    """A linear pinhole: K (3, 3) float64, image width × height in pixels."""

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        problem = pinhole_problem(K, self.width, self.height)
        if problem is not None:
            raise ValueError(f"invalid pinhole camera: {problem[1]}")
        object.__setattr__(self, "K", K)

    @classmethod
    def from_camera_info(cls, info: Any) -> PinholeCamera:
        """From a ``sensor_msgs/CameraInfo``-like object (``k`` 9 values, ``width``, ``height``).

        Distortion (``d``) is not modelled: the topic must carry a rectified image.
        """
        d = np.asarray(getattr(info, "d", []), dtype=np.float64).reshape(-1)
        if d.size and np.any(np.abs(d) > 1e-9):
            raise ValueError("CameraInfo has non-zero distortion; rectify the image first")
        return cls(np.asarray(info.k, dtype=np.float64).reshape(3, 3), int(info.width),
                   int(info.height))

    @classmethod
    def linear(cls, width: int = RECTIFIED_SIZE, height: int = RECTIFIED_SIZE,
               focal: float = RECTIFIED_FOCAL) -> PinholeCamera:
        """projectaria-tools' ``get_linear_camera_calibration``: centre ((W−1)/2, (H−1)/2)."""
        K = np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0],
                      [0.0, 0.0, 1.0]])
        return cls(K, int(width), int(height))

    @property
    def focal(self) -> float:
        """Mean focal length in pixels."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) to pixels (..., 2) (no check that z > 0)."""
        p = np.asarray(points, dtype=np.float64)
        xy = p[..., :2] / p[..., 2:3]
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def normalize(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) to normalized image coordinates (x/z, y/z) (..., 2)."""
        uv = np.asarray(pixels, dtype=np.float64) - self.K[:2, 2]
        return uv @ np.linalg.inv(self.K[:2, :2]).T

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) to rays (..., 3) with z = 1."""
        xy = self.normalize(pixels)
        return np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)


@dataclass(frozen=True)
class AriaFisheyeCamera:
    """Aria FisheyeRadTanThinPrism (Fisheye624) camera, vectorized in numpy.

    params (15,): f, cx, cy, k0..k5 (radial, odd powers of θ), p0, p1 (tangential),
    s0..s3 (thin prism); width × height; valid_radius: pixels farther than this from the
    principal point are outside the lens' image circle (projectaria-tools masks them too);
    T_device_camera (7,); label; calib: the projectaria ``CameraCalibration`` it came from
    (None when built from raw parameters).
    """

    params: np.ndarray
    width: int
    height: int
    T_device_camera: np.ndarray
    valid_radius: float = float("inf")
    label: str = RGB_LABEL
    calib: Any = None

    @classmethod
    def from_calibration(cls, cam: Any) -> AriaFisheyeCamera:
        """From a projectaria-tools ``CameraCalibration`` (FISHEYE624 only)."""
        name = str(cam.get_model_name())
        if "FISHEYE624" not in name:
            raise ValueError(f"{cam.get_label()}: camera model {name} is not "
                             "FisheyeRadTanThinPrism (FISHEYE624)")
        w, h = (int(v) for v in cam.get_image_size())
        radius = cam.get_valid_radius()
        return cls(np.asarray(cam.get_projection_params(), dtype=np.float64).copy(), w, h,
                   pose_from_matrix(np.asarray(cam.get_transform_device_camera().to_matrix())),
                   float(radius) if radius is not None else float("inf"),
                   str(cam.get_label()), cam)

    @classmethod
    def from_vrs(cls, vrs: Path | str, label: str = RGB_LABEL) -> AriaFisheyeCamera:
        """The factory calibration of ``label`` stored in an Aria VRS recording."""
        return cls.from_calibration(camera_calibration(load_device_calibration(vrs), label))

    @classmethod
    def from_online_calibration(cls, path: Path | str, label: str = RGB_LABEL,
                                timestamp_ns: int | None = None,
                                image_size: int | None = RECTIFIED_SIZE) -> AriaFisheyeCamera:
        """From MPS ``online_calibration.jsonl``: the record nearest ``timestamp_ns``.

        None takes the first record. Online RGB records are for the full 2880×2880 sensor;
        ``image_size`` rescales the model to the streamed resolution (1408 for the usual Aria
        profiles; None keeps it).
        """
        from projectaria_tools.core import mps

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"online calibration not found: {path}")
        records = mps.read_online_calibration(str(path))
        if not records:
            raise ValueError(f"{path}: no online calibration records")
        stamps = np.array([int(r.tracking_timestamp.total_seconds() * 1e6) * 1000
                           for r in records], dtype=np.int64)
        i = 0 if timestamp_ns is None else int(np.argmin(np.abs(stamps - int(timestamp_ns))))
        cam = records[i].get_camera_calib(label)
        if cam is None:
            raise ValueError(f"{path}: record {i} has no camera {label!r}")
        if image_size is not None and int(cam.get_image_size()[0]) != image_size:
            w, h = (int(v) for v in cam.get_image_size())
            scale = image_size / w
            cam = cam.rescale(np.array([image_size, int(round(h * scale))]), scale)
        return cls.from_calibration(cam)

    @property
    def focal(self) -> float:
        """The single focal length in pixels."""
        return float(self.params[0])

    @property
    def principal_point(self) -> np.ndarray:
        """(cx, cy) in pixels."""
        return self.params[1:3].copy()

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) to pixels (..., 2) and a valid mask (...,).

        Valid: in front of the camera (z > 0), inside the image and the valid radius.
        """
        p = np.asarray(points, dtype=np.float64)
        f, cx, cy = self.params[:3]
        k = self.params[3:9]
        p0, p1 = self.params[9:11]
        s = self.params[11:15]
        z = p[..., 2]
        safe_z = np.where(np.abs(z) < 1e-12, 1e-12, z)
        a, b = p[..., 0] / safe_z, p[..., 1] / safe_z
        r = np.hypot(a, b)
        th = np.arctan(r)
        th2 = th * th
        poly = 1.0 + th2 * (k[0] + th2 * (k[1] + th2 * (k[2] + th2 * (k[3] + th2 * (
            k[4] + th2 * k[5])))))
        scale = np.where(r < 1e-9, 1.0, th * poly / np.where(r < 1e-9, 1.0, r))
        x, y = scale * a, scale * b
        r2 = x * x + y * y
        r4 = r2 * r2
        t = 2.0 * (x * p0 + y * p1)
        xd = x + t * x + r2 * p0 + s[0] * r2 + s[1] * r4
        yd = y + t * y + r2 * p1 + s[2] * r2 + s[3] * r4
        uv = np.stack([f * xd + cx, f * yd + cy], axis=-1)
        valid = (z > 0) & np.all(uv >= -0.5, axis=-1)
        valid &= (uv[..., 0] <= self.width - 0.5) & (uv[..., 1] <= self.height - 0.5)
        valid &= np.hypot(uv[..., 0] - cx, uv[..., 1] - cy) <= self.valid_radius
        return uv, valid

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) to rays (N, 3) with z = 1, through projectaria-tools (one per call)."""
        if self.calib is None:
            raise ValueError("unproject needs the projectaria-tools calibration")
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        rays = np.stack([np.asarray(self.calib.unproject_no_checks(q), dtype=np.float64)
                         for q in px]) if len(px) else np.zeros((0, 3))
        return rays / rays[:, 2:3]


@dataclass
class Rectifier:
    """Resample a fisheye image to a linear pinhole (``cv2.remap`` with a table built once).

    Rotation-free, like the reference's ``distort_by_calibration(image, pinhole, fisheye)``:
    the pinhole shares the fisheye camera's frame, so ``T_camera_cpf`` is unchanged.
    """

    source: AriaFisheyeCamera
    target: PinholeCamera

    def __post_init__(self) -> None:
        w, h = self.target.width, self.target.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = self.target.unproject(np.stack([u, v], axis=-1))
        uv, valid = self.source.project(rays)
        uv[~valid] = -1e4  # remap's constant border paints these black
        self.map_x = np.ascontiguousarray(uv[..., 0], dtype=np.float32)
        self.map_y = np.ascontiguousarray(uv[..., 1], dtype=np.float32)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """Fisheye image (H, W[, C]) of the source size to the pinhole image (h, w[, C])."""
        import cv2

        if image.shape[:2] != (self.source.height, self.source.width):
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, the camera "
                             f"{self.source.width}x{self.source.height}")
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def T_camera_cpf(T_device_camera: np.ndarray, T_device_cpf: np.ndarray) -> np.ndarray:
    """``T_camera_cpf = T_device_camera⁻¹ · T_device_cpf`` (7,): CPF points into the camera."""
    return se3_compose(se3_inverse(np.asarray(T_device_camera, dtype=np.float64)),
                       np.asarray(T_device_cpf, dtype=np.float64))


@dataclass(frozen=True)
class AriaRgbRig:
    """What the hand pipeline needs from an Aria recording.

    The RGB fisheye, its rectified pinhole, and the RGB camera ← CPF extrinsic (7,).
    """

    fisheye: AriaFisheyeCamera
    pinhole: PinholeCamera
    T_camera_cpf: np.ndarray

    @classmethod
    def from_vrs(cls, vrs: Path | str, size: int = RECTIFIED_SIZE,
                 focal: float = RECTIFIED_FOCAL) -> AriaRgbRig:
        """Factory calibration of a VRS (the CPF needs it: online calibration has no CPF)."""
        calib = load_device_calibration(vrs)
        fisheye = AriaFisheyeCamera.from_calibration(camera_calibration(calib, RGB_LABEL))
        T_cc = T_camera_cpf(fisheye.T_device_camera, T_device_cpf_from_calibration(calib))
        return cls(fisheye, PinholeCamera.linear(size, size, focal), T_cc)

    def rectifier(self) -> Rectifier:
        """The fisheye → pinhole resampler (builds its table: about 0.3 s)."""
        return Rectifier(self.fisheye, self.pinhole)
