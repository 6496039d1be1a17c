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

"""
Offscreen renders of an estimate: skinned mesh or skeleton, floor, head path, CPF frustum.

Why a small OpenCV rasterizer and not matplotlib 3-D: matplotlib sorts a whole Poly3DCollection
badly and takes seconds per frame, while a painter's-algorithm fill of a decimated mesh (about
5,000 triangles) takes tens of milliseconds, so full-rate videos stay cheap on a CPU. Frames are
drawn at `supersample` times the output size and shrunk with area filtering (anti-aliasing).

One concern per module: `options` (RenderOptions), `camera` (the follow camera), `clipping`
(near plane, clipped drawing), `mesh` (decimation), `skinning` (MeshPoser), `frame` (the layers
of one frame), `writers` (contact sheet, MP4, GIF, PNG); this module renders an input to a file.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
import sys

import numpy as np

from egoallo_ros.viz.frame import FrameRenderer
from egoallo_ros.viz.inputs import load_input, RenderInput
from egoallo_ros.viz.options import RenderOptions
from egoallo_ros.viz.writers import contact_sheet, write_gif, write_mp4, write_png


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
