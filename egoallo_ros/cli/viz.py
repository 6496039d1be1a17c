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

"""Visualization subcommands: `render` (an estimate or a processed bag to MP4, GIF or PNG)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"size {text!r} is too small")
    return w, h


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `render` to the `egoallo` parser."""
    p = subparsers.add_parser(
        "render", help="offscreen render of an estimate (.npz) or a processed bag",
        description="Render the skinned mesh (or skeleton), floor grid, head path, CPF frustum, "
                    "foot contacts and hand observations to .mp4 / .gif, or a .png contact "
                    "sheet of evenly spaced frames. No display needed.")
    p.add_argument("input", type=Path,
                   help="npz from `egoallo estimate` (or `cpf-from-bvh`), or a bag written by "
                        "`egoallo process-bag`")
    p.add_argument("--out", type=Path, required=True, help="output .mp4, .gif or .png")
    p.add_argument("--sample", type=int, default=0, help="which sample of an S-sample estimate")
    p.add_argument("--fps", type=float, default=None,
                   help="video frame rate (default: the input rate / --every)")
    p.add_argument("--every", type=int, default=None,
                   help="use every N-th frame (videos: default 1; PNG: tiles every N frames)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--mesh", dest="mode", action="store_const", const="mesh",
                      help="draw the skinned mesh (default when the input can pose it)")
    mode.add_argument("--skeleton", dest="mode", action="store_const", const="skeleton",
                      help="draw the joints and bones")
    p.add_argument("--size", type=_size, default=(640, 480), metavar="WxH",
                   help="frame (tile) size in pixels (default 640x480)")
    p.add_argument("--tiles", type=int, default=8, help="PNG: number of frames (default 8)")
    p.add_argument("--cols", type=int, default=4, help="PNG: tiles per row (default 4)")
    p.add_argument("--azimuth", type=float, default=None,
                   help="camera direction from the person in degrees (world, from +X; "
                        "default: a three-quarter view of the mean facing direction)")
    p.add_argument("--elevation", type=float, default=16.0, help="camera elevation (deg)")
    p.add_argument("--distance", type=float, default=3.8, help="camera distance (m)")
    p.add_argument("--no-points", action="store_true", help="hide the scene point cloud")
    p.add_argument("--no-image", action="store_true", help="hide the head-camera inset")
    p.set_defaults(func=_render, mode=None)


def _render(args: argparse.Namespace) -> int:
    import torch

    from egoallo_ros.viz.options import RenderOptions
    from egoallo_ros.viz.render import render

    torch.set_num_threads(1)
    if args.tiles < 1 or args.cols < 1:
        raise ValueError("--tiles and --cols must be >= 1")
    opts = RenderOptions(width=args.size[0], height=args.size[1], azimuth_deg=args.azimuth,
                         elevation_deg=args.elevation, distance_m=args.distance,
                         show_points=not args.no_points, show_image=not args.no_image,
                         label=f"sample {args.sample}" if args.sample else "")
    report = render(args.input, args.out, sample=args.sample, fps=args.fps, every=args.every,
                    mode=args.mode, opts=opts, tiles=args.tiles, cols=args.cols)
    rate = f" at {report.fps:.1f} fps" if report.fps else ""
    print(f"wrote {report.path}: {report.frames} frame(s){rate}, {report.mode}, "
          f"{report.size[0]}x{report.size[1]}")
    return 0
