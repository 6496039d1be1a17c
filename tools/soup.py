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

"""The element-wise mean of several checkpoints of one network: a model soup.

Fine-tuning cycles from the same weights end in nearby points of the same basin; their mean
has scored at least as well as either end (docs/motion_prior.md), so a cycle's end averaged
with the shipped weights is a candidate of its own, judged by the same rule.

    .venv/bin/python tools/soup.py --out runs/soup CKPT CKPT [CKPT ...]

Each CKPT is a `checkpoints_<step>` folder or an experiment dir (its latest step). All must
share one model_config.yaml and the same tensors; the mean is taken in float32 and written
as float32 to OUT/checkpoints_<mean step>/ beside a copy of the config.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import shutil
import sys

from safetensors.torch import load_file, save_file
import torch

from egoallo_ros.model.checkpoint import CONFIG_FILE, resolve_checkpoint_dir, WEIGHTS_FILE


def soup(checkpoints: list[Path], out: Path) -> Path:
    """Write the mean of `checkpoints`' weights under `out`; return its checkpoint folder."""
    dirs = [resolve_checkpoint_dir(c) for c in checkpoints]
    configs = {(d.parent / CONFIG_FILE).read_text() for d in dirs}
    if len(configs) != 1:
        raise ValueError("the checkpoints have different model configs")
    total: dict[str, torch.Tensor] = {}
    for d in dirs:
        weights = load_file(str(d / WEIGHTS_FILE))
        if total and (weights.keys() != total.keys() or any(
                weights[k].shape != total[k].shape for k in total)):
            raise ValueError(f"{d}: other tensors than {dirs[0]}")
        for k, v in weights.items():
            total[k] = total.get(k, 0.0) + v.to(torch.float32)
    step = round(sum(int(d.name.split("_")[-1]) for d in dirs) / len(dirs))
    target = out / f"checkpoints_{step}"
    target.mkdir(parents=True, exist_ok=False)
    save_file({k: (v / len(dirs)).contiguous() for k, v in total.items()},
              str(target / WEIGHTS_FILE))
    shutil.copyfile(dirs[0].parent / CONFIG_FILE, out / CONFIG_FILE)
    return target


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args()
    if len(args.checkpoints) < 2:
        parser.error("a soup needs at least two checkpoints")
    try:
        print(soup(args.checkpoints, args.out))
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        print(f"soup: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
