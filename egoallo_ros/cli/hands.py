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

"""`egoallo detect-hands`: MediaPipe hands + body-model hand fits for a VRS, an image or a bag.

Writes one npz with per frame and side (0 = left, 1 = right): ``stamps_ns`` (N,), ``detected``
(N, 2), ``score`` (N, 2), ``keypoints_px`` (N, 2, 21, 2), ``keypoints_cam`` (N, 2, 21, 3),
``T_camera_wrist`` (N, 2, 7), ``hand_quats`` (N, 2, 15, 4), ``fit_keypoints`` (N, 2, 21, 3),
``reproj_px`` (N, 2), plus ``K`` (3, 3) and, when known, ``T_camera_cpf`` (7,). Keypoints are
in MANO order, in the rectified pinhole camera. `egoallo_ros.hands.observations` reads it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time
from typing import Iterator

import numpy as np

from egoallo_ros.io.camera import PinholeCamera, RECTIFIED_FOCAL

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `detect-hands`."""
    p = subparsers.add_parser(
        "detect-hands", help="detect and fit hands in egocentric RGB frames",
        description=__doc__.splitlines()[0])
    p.add_argument("input", type=Path,
                   help="an Aria .vrs, an image file (a rectified pinhole), or a ROS 2 bag with "
                        "/aria/camera_rgb/image/compressed")
    p.add_argument("--out", type=Path, required=True, help="output .npz")
    p.add_argument("--png", type=Path, default=None,
                   help="folder for the frames with keypoints drawn (green: detection, "
                        "red: fitted model)")
    p.add_argument("--focal", type=float, default=RECTIFIED_FOCAL,
                   help="focal length in pixels for a plain image (principal point at the "
                        "centre); default %(default)s")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--min-score", type=float, default=0.5, help="MediaPipe detection threshold")
    p.set_defaults(func=run)


def _frames_vrs(path: Path) -> tuple[Iterator[tuple[int, np.ndarray]], PinholeCamera,
                                     np.ndarray]:
    from projectaria_tools.core import data_provider

    from egoallo_ros.io.camera import AriaRgbRig

    rig = AriaRgbRig.from_vrs(path)
    rect = rig.rectifier()
    provider = data_provider.create_vrs_data_provider(str(path))
    sid = provider.get_stream_id_from_label("camera-rgb")

    def gen() -> Iterator[tuple[int, np.ndarray]]:
        for i in range(provider.get_num_data(sid)):
            image, record = provider.get_image_data_by_index(sid, i)
            yield int(record.capture_timestamp_ns), rect(image.to_numpy_array())

    return gen(), rig.pinhole, rig.T_camera_cpf


def _frames_image(path: Path, focal: float) -> tuple[Iterator[tuple[int, np.ndarray]],
                                                     PinholeCamera, None]:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: cannot read as an image")
    h, w = bgr.shape[:2]
    cam = PinholeCamera(np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]]),
                        w, h)
    return iter([(0, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))]), cam, None


def _frames_bag(path: Path) -> tuple[Iterator[tuple[int, np.ndarray]], PinholeCamera,
                                     np.ndarray | None]:
    """Images, the CameraInfo pinhole and T_camera_cpf from /tf_static (the ROS path)."""
    import cv2

    from egoallo_ros.io import bags
    from egoallo_ros.io.ros_convert import stamp_ns
    from egoallo_ros.io.tf_tree import StaticTfTree

    cam = None
    statics = StaticTfTree()
    with bags.open_bag(path) as reader:
        for conn, _, raw in bags.iter_messages(reader, [bags.RGB_INFO, bags.TF_STATIC]):
            msg = bags.deserialize(raw, conn.msgtype, path)
            if conn.topic == bags.RGB_INFO and cam is None:
                cam = PinholeCamera.from_camera_info(msg)
            elif conn.topic == bags.TF_STATIC:
                statics.add_transforms(msg.transforms)
    if cam is None:
        raise ValueError(f"{path}: no {bags.RGB_INFO} messages")
    T_cc = statics.lookup(bags.RGB_FRAME, bags.CPF_FRAME)

    def gen() -> Iterator[tuple[int, np.ndarray]]:
        with bags.open_bag(path) as reader:
            for conn, _, raw in bags.iter_messages(reader, [bags.RGB_IMAGE]):
                msg = bags.deserialize(raw, conn.msgtype, path)
                bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise ValueError(f"{path}: cannot decode an image on {bags.RGB_IMAGE}")
                yield stamp_ns(msg.header.stamp), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    return gen(), cam, T_cc


def open_input(path: Path, focal: float = RECTIFIED_FOCAL,
               ) -> tuple[Iterator[tuple[int, np.ndarray]], PinholeCamera, np.ndarray | None]:
    """(stamp_ns, rectified RGB) frames, the pinhole camera and T_camera_cpf (or None)."""
    if not path.exists():
        raise FileNotFoundError(f"input not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".vrs":
        return _frames_vrs(path)
    if suffix in IMAGE_SUFFIXES:
        return _frames_image(path, focal)
    return _frames_bag(path)


def draw(rgb: np.ndarray, hands: list, camera: PinholeCamera) -> np.ndarray:
    """BGR copy of the frame with detected (green) and fitted (red) keypoints and bones."""
    import cv2

    from egoallo_ros.hands.fitting import MANO_BONES

    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    for h in hands:
        for pts, color in ((h.keypoints_px, (0, 220, 0)),
                           (camera.project(h.fit_keypoints), (0, 0, 255))):
            p = np.round(pts).astype(int)
            for a, b in MANO_BONES:
                cv2.line(img, tuple(p[a]), tuple(p[b]), color, 2, cv2.LINE_AA)
            for q in p:
                cv2.circle(img, tuple(q), 4, color, -1, cv2.LINE_AA)
        org = tuple(np.round(h.keypoints_px[0]).astype(int) + np.array([10, 30]))
        cv2.putText(img, f"{h.side} {h.score:.2f} {h.reproj_px:.1f}px", org,
                    cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def run(args: argparse.Namespace) -> int:
    """Detect, fit, write the npz (and PNGs)."""
    import torch

    from egoallo_ros.hands.detector import HandPipeline, MediaPipeHandDetector

    torch.set_num_threads(1)
    try:
        detector = MediaPipeHandDetector(static_image_mode=True,
                                         min_detection_confidence=args.min_score)
    except ImportError as exc:
        print(f"egoallo detect-hands: error: {exc}", file=sys.stderr)
        return 3
    pipe = HandPipeline(detector)
    frames, camera, T_cc = open_input(args.input, args.focal)
    rows = []
    if args.png is not None:
        args.png.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for i, (stamp, rgb) in enumerate(frames):
        if args.max_frames is not None and i >= args.max_frames:
            break
        if rgb.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"frame {i} is {rgb.shape[1]}x{rgb.shape[0]}, the camera "
                             f"{camera.width}x{camera.height}")
        hands = pipe(rgb, camera.K)
        rows.append((stamp, hands))
        sides = ", ".join(f"{h.side} {h.score:.2f} ({h.reproj_px:.1f} px)" for h in hands)
        print(f"frame {i} t={stamp} ns: {sides or 'no hands'}")
        if args.png is not None:
            import cv2

            cv2.imwrite(str(args.png / f"{i:06d}.png"), draw(rgb, hands, camera))
    detector.close()
    write_npz(args.out, rows, camera, T_cc)
    n = sum(len(h) for _, h in rows)
    print(f"{len(rows)} frames, {n} hands in {time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def write_npz(path: Path, rows: list, camera: PinholeCamera, T_cc: np.ndarray | None) -> None:
    """Stack per-frame observations into the npz layout of the module docstring."""
    N = len(rows)
    z = {
        "stamps_ns": np.array([s for s, _ in rows], dtype=np.int64),
        "detected": np.zeros((N, 2), bool), "score": np.zeros((N, 2)),
        "keypoints_px": np.zeros((N, 2, 21, 2)), "keypoints_cam": np.zeros((N, 2, 21, 3)),
        "T_camera_wrist": np.tile(np.array([1.0, 0, 0, 0, 0, 0, 0]), (N, 2, 1)),
        "hand_quats": np.tile(np.array([1.0, 0, 0, 0]), (N, 2, 15, 1)),
        "fit_keypoints": np.zeros((N, 2, 21, 3)), "reproj_px": np.full((N, 2), np.nan),
        "K": camera.K, "image_size": np.array([camera.width, camera.height]),
    }
    if T_cc is not None:
        z["T_camera_cpf"] = np.asarray(T_cc, dtype=np.float64)
    for i, (_, hands) in enumerate(rows):
        for h in hands:
            s = 0 if h.side == "left" else 1
            z["detected"][i, s] = True
            z["score"][i, s] = h.score
            z["keypoints_px"][i, s] = h.keypoints_px
            z["keypoints_cam"][i, s] = h.keypoints
            z["T_camera_wrist"][i, s] = h.T_camera_wrist
            z["hand_quats"][i, s] = h.hand_quats
            z["fit_keypoints"][i, s] = h.fit_keypoints
            z["reproj_px"][i, s] = h.reproj_px
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, allow_pickle=False, **z)  # numbers only: never a pickle in the file
