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

"""Writing rendered frames: contact sheet, MP4 (OpenCV), GIF and PNG (Pillow)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np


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
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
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
