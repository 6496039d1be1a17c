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

"""The denoiser's configuration: a frozen dataclass with the official field names and defaults.

Keeping the official names means an official `model_config.yaml` maps onto this class field by
field, and ours can be read by the official code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, TypedDict, Unpack

CondParam = Literal["ours", "canonicalized", "absolute", "absrel", "absrel_global_deltas"]

#: Raw conditioning width per parameterization, before hand positions and Fourier encoding.
_RAW_COND_DIMS: dict[str, int] = {
    "canonicalized": 12,
    "absolute": 12,
    "absrel": 24,
    "absrel_global_deltas": 24,
}


@dataclass(frozen=True)
class DenoiserConfig:
    """Architecture of the EgoAllo denoiser (defaults = the released 50.4 M-parameter model)."""

    max_t: int = 1000
    fourier_enc_freqs: int = 3
    d_latent: int = 512
    d_feedforward: int = 2048
    d_noise_emb: int = 1024
    num_heads: int = 4
    encoder_layers: int = 6
    decoder_layers: int = 6
    dropout_p: float = 0.0
    activation: Literal["gelu", "relu"] = "gelu"
    positional_encoding: Literal["transformer", "rope"] = "rope"
    noise_conditioning: Literal["token", "film"] = "token"
    xattn_mode: Literal["kv_from_cond_q_from_x", "kv_from_x_q_from_cond"] = (
        "kv_from_cond_q_from_x")
    include_canonicalized_cpf_rotation_in_cond: bool = True
    include_hands: bool = True
    cond_param: CondParam = "ours"
    include_hand_positions_cond: bool = False

    def __post_init__(self) -> None:
        """Reject values the network cannot be built with, naming the field."""
        for name in ("max_t", "d_latent", "d_feedforward", "d_noise_emb", "num_heads",
                     "encoder_layers", "decoder_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.d_latent % self.num_heads != 0:
            raise ValueError(f"d_latent={self.d_latent} is not divisible by "
                             f"num_heads={self.num_heads}")
        if self.cond_param not in ("ours", *_RAW_COND_DIMS):
            raise ValueError(f"unknown cond_param {self.cond_param!r}")
        for name, allowed in (
            ("activation", ("gelu", "relu")),
            ("positional_encoding", ("transformer", "rope")),
            ("noise_conditioning", ("token", "film")),
            ("xattn_mode", ("kv_from_cond_q_from_x", "kv_from_x_q_from_cond")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")

    @property
    def d_cond_raw(self) -> int:
        """Conditioning width before the Fourier encoding."""
        if self.cond_param == "ours":
            d = 13 + (9 if self.include_canonicalized_cpf_rotation_in_cond else 0)
        else:
            d = _RAW_COND_DIMS[self.cond_param]
        return d + (6 if self.include_hand_positions_cond else 0)

    @property
    def d_cond(self) -> int:
        """Conditioning width after the Fourier encoding: D + 2·freqs·D (154 by default)."""
        return self.d_cond_raw * (1 + 2 * self.fourier_enc_freqs)

    @property
    def d_state(self) -> int:
        """Width of the packed state x: 496 with hands, 226 without."""
        return 16 + 21 * 9 + 21 + (30 * 9 if self.include_hands else 0)

    def replace(self, **changes: Unpack[ConfigChanges]) -> "DenoiserConfig":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


class ConfigChanges(TypedDict, total=False):
    """Fields of `DenoiserConfig`, any of them, for `DenoiserConfig.replace`."""

    max_t: int
    fourier_enc_freqs: int
    d_latent: int
    d_feedforward: int
    d_noise_emb: int
    num_heads: int
    encoder_layers: int
    decoder_layers: int
    dropout_p: float
    activation: Literal["gelu", "relu"]
    positional_encoding: Literal["transformer", "rope"]
    noise_conditioning: Literal["token", "film"]
    xattn_mode: Literal["kv_from_cond_q_from_x", "kv_from_x_q_from_cond"]
    include_canonicalized_cpf_rotation_in_cond: bool
    include_hands: bool
    cond_param: CondParam
    include_hand_positions_cond: bool


#: The released EgoAllo size (50,447,088 parameters): 0.28 s per 128-frame forward on 2 CPU cores.
OFFICIAL = DenoiserConfig()

#: Our default: small enough to train a useful prior on a 2-core CPU in a few hours and to
#: stream in real time there (see README, "Model size").
SMALL = DenoiserConfig(
    d_latent=256, d_feedforward=1024, d_noise_emb=512, num_heads=4,
    encoder_layers=3, decoder_layers=3,
)

#: For unit tests only.
TINY = DenoiserConfig(
    d_latent=32, d_feedforward=64, d_noise_emb=16, num_heads=2,
    encoder_layers=1, decoder_layers=1,
)

NAMED_CONFIGS: dict[str, DenoiserConfig] = {
    "official": OFFICIAL,
    "small": SMALL,
    #: The paper's sequence-canonicalization ablation at the default size.
    "small-canonicalized": SMALL.replace(cond_param="canonicalized"),
    "tiny": TINY,
}
