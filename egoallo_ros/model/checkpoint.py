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

"""Checkpoints in the official layout: model_config.yaml + checkpoints_<step>/model.safetensors.

The YAML is a PyYAML dump tagged `!!python/object:egoallo.network.EgoDenoiserConfig`. It is read
with a *safe* loader that knows only that one tag (mapped onto `DenoiserConfig`); nothing is
ever unpickled. Weights load strictly: a missing, unexpected or mis-shaped key is an error.
A dump made after the official model was built also holds its cached property `d_cond`: it is
accepted when it equals the width the other fields imply, and a clear error otherwise.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import re

from safetensors import safe_open
from safetensors.torch import save_file
import torch
import yaml

from egoallo_ros.model.config import DenoiserConfig
from egoallo_ros.model.network import EgoDenoiser

OFFICIAL_CONFIG_TAG = "tag:yaml.org,2002:python/object:egoallo.network.EgoDenoiserConfig"
CONFIG_FILE = "model_config.yaml"
WEIGHTS_FILE = "model.safetensors"
_STEP_DIR = re.compile(r"^checkpoints_(\d+)$")
#: Cached properties the official code may have dumped beside the fields.
DERIVED_FIELDS = ("d_cond",)


class _ConfigLoader(yaml.SafeLoader):
    """SafeLoader plus the official config tag; any other python/* tag is still refused."""


def _construct_config(loader: yaml.SafeLoader, node: yaml.Node) -> dict:
    return loader.construct_mapping(node, deep=True)


_ConfigLoader.add_constructor(OFFICIAL_CONFIG_TAG, _construct_config)


def config_from_yaml(text: str, source: str = "<string>") -> DenoiserConfig:
    """Parse a model_config.yaml (official tag or a plain mapping) into a DenoiserConfig."""
    try:
        fields = yaml.load(text, Loader=_ConfigLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise ValueError(f"{source}: not a readable model config: {exc}") from exc
    if not isinstance(fields, dict):
        raise ValueError(f"{source}: expected a mapping of config fields, got {type(fields)}")
    known = {f.name for f in dataclasses.fields(DenoiserConfig)}
    derived = {k: fields.pop(k) for k in list(fields) if k in DERIVED_FIELDS}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"{source}: unknown config fields {unknown}")
    try:
        config = DenoiserConfig(**fields)
    except (TypeError, ValueError) as exc:  # a field given as a mapping, or out of range
        raise ValueError(f"{source}: {exc}") from exc
    for name, value in derived.items():
        implied = getattr(config, name)
        if value != implied:
            raise ValueError(f"{source}: {name}: {value!r} disagrees with the {implied} that "
                             "the other fields imply")
    return config


def config_to_yaml(config: DenoiserConfig) -> str:
    """Dump a config with the official tag, so official tooling reads our checkpoints too."""
    body = yaml.safe_dump(dataclasses.asdict(config), sort_keys=True)
    return "!!python/object:egoallo.network.EgoDenoiserConfig\n" + body


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """The `checkpoints_<step>` folder for a given folder or experiment dir (latest step)."""
    path = Path(path)
    if (path / WEIGHTS_FILE).is_file():
        return path
    steps = sorted(
        (int(m.group(1)), p) for p in path.glob("checkpoints_*")
        if (m := _STEP_DIR.match(p.name)) and (p / WEIGHTS_FILE).is_file()
    )
    if not steps:
        raise FileNotFoundError(f"no {WEIGHTS_FILE} in {path} or in any {path}/checkpoints_*/")
    return steps[-1][1]


def load_denoiser(path: str | Path, device: torch.device | str = "cpu") -> EgoDenoiser:
    """Load a denoiser strictly from a checkpoint folder (or the experiment dir above it)."""
    ckpt_dir = resolve_checkpoint_dir(path)
    config_path = ckpt_dir.parent / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path} is missing (it sits next to {ckpt_dir.name}/)")
    try:
        text = config_path.read_text()
    except UnicodeDecodeError as exc:
        raise ValueError(f"{config_path}: not UTF-8 text ({exc})") from None
    config = config_from_yaml(text, str(config_path))
    model = EgoDenoiser(config)
    weights = ckpt_dir / WEIGHTS_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"{weights} is missing")
    state: dict[str, torch.Tensor] = {}
    try:
        with safe_open(str(weights), framework="pt") as f:
            for key in f.keys():
                state[key] = f.get_tensor(key).float()
    except Exception as exc:  # noqa: B902 - safetensors' own error type is not exported
        raise ValueError(f"{weights}: not a readable safetensors file ({exc})") from None
    non_finite = sorted(k for k, v in state.items() if not torch.isfinite(v).all())
    if non_finite:
        raise ValueError(f"{weights}: {len(non_finite)} tensor(s) hold NaN or Inf, e.g. "
                         f"{non_finite[0]}")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    bad_shapes = sorted(k for k in set(state) & set(expected)
                        if tuple(state[k].shape) != tuple(expected[k].shape))
    if missing or unexpected or bad_shapes:
        details = []
        if missing:
            details.append(f"missing {missing[:5]}{'…' if len(missing) > 5 else ''}")
        if unexpected:
            details.append(f"unexpected {unexpected[:5]}{'…' if len(unexpected) > 5 else ''}")
        if bad_shapes:
            k = bad_shapes[0]
            details.append(f"{len(bad_shapes)} mis-shaped, e.g. {k}: file "
                           f"{tuple(state[k].shape)} vs model {tuple(expected[k].shape)}")
        raise ValueError(f"{weights} does not match {config_path}: " + "; ".join(details))
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def save_checkpoint(experiment_dir: str | Path, step: int, model: EgoDenoiser,
                    dtype: torch.dtype = torch.float32) -> Path:
    """Write `model_config.yaml` and `checkpoints_<step>/model.safetensors`; returns the folder.

    `dtype=torch.float16` halves the file for shipping; loading casts back to float32. The RoPE
    frequencies stay float32: rounding them would shift every attention angle.
    """
    experiment_dir = Path(experiment_dir)
    ckpt_dir = experiment_dir / f"checkpoints_{step}"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    (experiment_dir / CONFIG_FILE).write_text(config_to_yaml(model.config))
    state = {
        k: v.detach().to("cpu", torch.float32 if k.endswith("rotary_emb.freqs") else dtype)
        .contiguous()
        for k, v in model.state_dict().items()
    }
    tmp = ckpt_dir / (WEIGHTS_FILE + ".tmp")
    save_file(state, str(tmp))
    tmp.replace(ckpt_dir / WEIGHTS_FILE)
    return ckpt_dir
