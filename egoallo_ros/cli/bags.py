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

"""`egoallo aria-to-bag`, `egoallo play` and `egoallo process-bag`: ROS 2 bags in and out.

Heavy imports (rosbags, projectaria_tools, torch, rclpy) happen inside the commands, so that
`egoallo --help` stays fast and `aria-to-bag`/`process-bag` never load rclpy or DDS.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the bag subcommands."""
    p = subparsers.add_parser(
        "aria-to-bag", help="write an Aria MPS trajectory (+ VRS calibration/RGB) as a ROS 2 bag")
    p.add_argument("--mps", required=True, help="MPS folder (holds closed_loop_trajectory.csv "
                   "and the point cloud, directly or under trajectory/ or slam/)")
    p.add_argument("--vrs", default=None, help="VRS recording: factory calibration (CPF, RGB "
                   "camera) and RGB frames")
    p.add_argument("--out", required=True, help="output bag: X.mcap / X.db3 (one file) or a "
                   "folder")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default=None,
                   help="storage for a folder bag (default mcap; a file's suffix decides)")
    p.add_argument("--rate", choices=("30", "full"), default="30",
                   help="pose rate: 30 (the reference's stride subsampling) or full (~1 kHz)")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="keep only the first S seconds of the trajectory")
    p.add_argument("--jpeg-quality", type=int, default=80, help="JPEG quality of RGB frames")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_aria_to_bag)

    p = subparsers.add_parser("play", help="play a bag onto DDS (raw bytes, /clock, latched QoS)")
    p.add_argument("bag", help="bag folder, .mcap or .db3")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor")
    p.add_argument("--loop", action="store_true", help="play again at the end")
    p.add_argument("--topics", nargs="+", default=None, help="play only these topics")
    p.add_argument("--start-offset", type=float, default=0.0, help="skip S seconds")
    p.add_argument("--clock", action="store_true", help="publish /clock")
    p.add_argument("--wait-timeout", type=float, default=10.0,
                   help="wait up to S seconds for subscribers on every topic (0: no wait)")
    p.set_defaults(func=_play)

    p = subparsers.add_parser(
        "process-bag", help="run the estimator on a bag without DDS; write inputs+outputs (MCAP)")
    p.add_argument("input", help="input bag (with /aria/cpf_pose or /aria/device_pose + "
                   "/tf_static, and /aria/floor_height)")
    p.add_argument("--out", required=True, help="output .mcap (or folder)")
    p.add_argument("--steps", type=int, default=10, help="sampler steps per window")
    p.add_argument("--seed", type=int, default=0, help="sampler seed")
    p.add_argument("--window", type=int, default=128, help="frames per sampled window")
    p.add_argument("--hop", type=int, default=16, help="new frames between windows")
    p.add_argument("--guidance", choices=("off", "post", "inner"), default="off",
                   help="LM guidance of each window's result (post) or every step (inner)")
    p.add_argument("--hand-source", choices=("images", "mps", "both"), default="images",
                   help="mps or both: the bag's Aria MPS wrists (/aria/mps/wrist_and_palm, "
                        "from aria-to-bag) guide the body (needs --guidance post|inner)")
    p.add_argument("--checkpoint", default=None, help="checkpoint dir (default: shipped)")
    p.add_argument("--body-model", default=None, help="SMPL-H-layout npz (default: shipped)")
    p.add_argument("--body-id", default="wearer", help="REP-155 body id")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_process_bag)


def _aria_to_bag(args: argparse.Namespace) -> int:
    from egoallo_ros.io.aria_bag import aria_to_bag

    report = aria_to_bag(args.mps, args.out, vrs=args.vrs, storage=args.storage,
                         rate=args.rate, max_seconds=args.max_seconds,
                         jpeg_quality=args.jpeg_quality, progress=not args.no_progress,
                         overwrite=args.overwrite)
    print(f"wrote {report.path}: {sum(report.counts.values())} messages, "
          f"{(report.end_ns - report.start_ns) * 1e-9:.2f} s, floor z {report.floor_z:.3f} m")
    for topic, n in sorted(report.counts.items()):
        print(f"  {topic}: {n}")
    return 0


def _play(args: argparse.Namespace) -> int:
    from rclpy.parameter import Parameter

    from egoallo_ros.nodes.bag_player import run_player

    overrides = [Parameter("bag", value=str(args.bag)), Parameter("rate", value=float(args.rate)),
                 Parameter("loop", value=bool(args.loop)),
                 Parameter("start_offset", value=float(args.start_offset)),
                 Parameter("clock", value=bool(args.clock)),
                 Parameter("wait_timeout_s", value=float(args.wait_timeout))]
    if args.topics:
        overrides.append(Parameter("topics", Parameter.Type.STRING_ARRAY, list(args.topics)))
    n = run_player(None, overrides)
    print(f"played {n} messages from {args.bag}", file=sys.stderr)
    return 0


def _process_bag(args: argparse.Namespace) -> int:
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.io.ros_convert import OutputNames
    from egoallo_ros.pipeline.estimate import load_default_denoiser
    from egoallo_ros.pipeline.process_bag import process_bag
    from egoallo_ros.pipeline.stream import StreamConfig

    config = StreamConfig(window=args.window, hop=args.hop, steps=args.steps, seed=args.seed,
                          guidance=args.guidance)
    report = process_bag(args.input, args.out, config, hand_source=args.hand_source,
                         denoiser=load_default_denoiser(args.checkpoint),
                         body_model=BodyModel.load(args.body_model),
                         names=OutputNames(body_id=args.body_id),
                         progress=not args.no_progress, overwrite=args.overwrite)
    print(f"wrote {report.path}: {report.frames} frames in {report.windows} windows, "
          f"{report.seconds:.1f} s")
    for topic, n in sorted(report.counts.items()):
        print(f"  {topic}: {n}")
    return 0
