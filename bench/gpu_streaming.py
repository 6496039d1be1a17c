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

"""Streaming latency of the official-size denoiser on one CUDA GPU (bf16 autocast), one run.

A thin script over `egoallo_ros.bench.gpu` (what is measured is described there), on the demo
bag's CPF poses by default. Needs a CUDA build of torch in the venv (the CPU wheel reports no
GPU); exits 2 with a message when CUDA is not available (`--device cpu` runs it anyway).

    .venv/bin/python bench/gpu_streaming.py --json out/gpu_streaming.json
    .venv/bin/python bench/gpu_streaming.py --checkpoint path/to/official_run --json out/g.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.bench.gpu import device_streaming_report, format_device_report  # noqa: E402
from egoallo_ros.bench.report import write_json  # noqa: E402
from egoallo_ros.io.demo_data import DEMO_CPF  # noqa: E402
from egoallo_ros.model.config import NAMED_CONFIGS  # noqa: E402
from egoallo_ros.model.network import EgoDenoiser  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Measure and print; write --json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="denoiser checkpoint folder "
                    "(default: random weights of --config; timings do not depend on them)")
    ap.add_argument("--config", default="official", choices=sorted(NAMED_CONFIGS))
    ap.add_argument("--bag", default=str(DEMO_CPF),
                    help="CPF poses: a bag or trajectory npz (default: the demo bag's)")
    ap.add_argument("--hop", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--device", default="cuda", help="where the network runs (cuda, cpu)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        print(f"gpu_streaming: CUDA is not available (torch {torch.__version__}, "
              f"built with CUDA {torch.version.cuda}); this benchmark needs an NVIDIA GPU and "
              "a CUDA build of torch", file=sys.stderr)
        return 2
    from egoallo_ros.body.model import BodyModel
    from egoallo_ros.io.inputs import load_trajectory

    if args.checkpoint:
        from egoallo_ros.model.checkpoint import load_denoiser

        base = load_denoiser(args.checkpoint).eval()
        source = f"checkpoint {args.checkpoint}"
    else:
        torch.manual_seed(0)
        base = EgoDenoiser(NAMED_CONFIGS[args.config]).eval()
        source = f"random weights ({args.config})"
    report = device_streaming_report(base, source, load_trajectory(args.bag), BodyModel.load(),
                                     device=args.device, hop=args.hop, repeats=args.repeats)
    print(format_device_report(report))
    if args.json:
        print(f"wrote {write_json(report, args.json)}")
    else:
        print(json.dumps({k: report[k] for k in ("streaming_rtf", "latency_p50_s",
                                                 "latency_p95_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
