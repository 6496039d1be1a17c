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

"""The EgoAllo denoiser: an encoder over head-motion conditioning, a decoder over the noisy state.

Module and parameter names follow the official state_dict exactly, so official checkpoints load
strictly. Two behaviours are reproduced on purpose: the noise token is prepended to both streams
(RoPE position 0), and self-attention ignores the key mask (only cross-attention uses it).
"""

from __future__ import annotations

import math

import torch
from torch import nn, Tensor
import torch.nn.functional as F

from egoallo_ros.model.conditioning import fourier_encode, make_cond_raw
from egoallo_ros.model.config import DenoiserConfig
from egoallo_ros.model.state import DenoiseState

#: Modalities of the packed state, in packing order, with their widths.
MODALITIES_WITH_HANDS: tuple[tuple[str, int], ...] = (
    ("betas", 16), ("body_rotmats", 189), ("contacts", 21), ("hand_rotmats", 270))


def _activation(name: str) -> nn.Module:
    return nn.GELU() if name == "gelu" else nn.ReLU()


class RotaryEmbedding(nn.Module):
    """Interleaved-pair rotary position embedding (θ = 10000), computed in fp32.

    `freqs` is a non-trainable parameter so that it appears in the state_dict as the official
    checkpoints expect (`rotary_emb.freqs`, 64 values for head dim 128).
    """

    def __init__(self, dim: int, theta: float = 10000.0) -> None:
        """Create frequencies θ^(−2i/dim) for i < dim/2."""
        super().__init__()
        freqs = 1.0 / theta ** (torch.arange(0, dim, 2).float() / dim)
        self.freqs = nn.Parameter(freqs, requires_grad=False)

    def angles(self, length: int, device: torch.device) -> tuple[Tensor, Tensor]:
        """cos and sin tables (length, dim) for positions 0 … length−1, pairs interleaved."""
        pos = torch.arange(length, device=device, dtype=torch.float32)
        ang = (pos[:, None] * self.freqs.float()[None, :]).repeat_interleave(2, dim=-1)
        return ang.cos(), ang.sin()

    @staticmethod
    def rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        """Rotate (…, L, dim) along L: x·cos + rotate_half(x)·sin with (x₀, x₁) → (−x₁, x₀)."""
        dtype = x.dtype
        xf = x.float()
        pairs = xf.unflatten(-1, (-1, 2))
        rotated = torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)
        return (xf * cos + rotated * sin).to(dtype)


class TransformerBlock(nn.Module):
    """Post-LayerNorm block: self-attention, optional cross-attention, MLP."""

    def __init__(self, config: DenoiserConfig, use_cross_attention: bool) -> None:
        """Build the block's layers under their official names."""
        super().__init__()
        d, h = config.d_latent, config.num_heads
        self.config = config
        self.num_heads = h
        self.sattn_qkv_proj = nn.Linear(d, 3 * d, bias=False)
        self.sattn_out_proj = nn.Linear(d, d, bias=False)
        self.layernorm1 = nn.LayerNorm(d)
        self.layernorm2 = nn.LayerNorm(d)
        self.rotary_emb = (
            RotaryEmbedding(d // h) if config.positional_encoding == "rope" else None)
        self.use_cross_attention = use_cross_attention
        if use_cross_attention:
            self.xattn_kv_proj = nn.Linear(d, 2 * d, bias=False)
            self.xattn_q_proj = nn.Linear(d, d, bias=False)
            self.xattn_layernorm = nn.LayerNorm(d)
            self.xattn_out_proj = nn.Linear(d, d, bias=False)
        self.mlp0 = nn.Linear(d, config.d_feedforward)
        self.mlp_act = _activation(config.activation)
        self.mlp1 = nn.Linear(config.d_feedforward, d)
        #: Its p is the attention's dropout too (one probability, as the config's).
        self.mlp_dropout = nn.Dropout(config.dropout_p)
        if config.noise_conditioning == "film":
            self.norm_no_learnable = nn.LayerNorm(config.d_feedforward, elementwise_affine=False)
            self.mlp_film_cond_proj = nn.Linear(config.d_noise_emb, 2 * config.d_feedforward,
                                                bias=False)
            nn.init.zeros_(self.mlp_film_cond_proj.weight)

    def _heads(self, x: Tensor) -> Tensor:
        """(B, L, d) → (B, h, L, dh)."""
        return x.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)

    def _attend(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None,
                rope: tuple[Tensor, Tensor] | None) -> Tensor:
        q, k, v = self._heads(q), self._heads(k), self._heads(v)
        if rope is not None:
            cos, sin = rope
            q = RotaryEmbedding.rotate(q, cos[: q.shape[-2]], sin[: q.shape[-2]])
            k = RotaryEmbedding.rotate(k, cos[: k.shape[-2]], sin[: k.shape[-2]])
        p = self.mlp_dropout.p if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return out.transpose(1, 2).flatten(-2)

    def forward(self, x: Tensor, attn_mask: Tensor | None, noise_emb: Tensor,
                cond: Tensor | None) -> Tensor:
        """x (B, L, d); attn_mask (B, 1, L, L) bool or None; noise_emb (B, d_noise_emb)."""
        rope = (None if self.rotary_emb is None
                else self.rotary_emb.angles(x.shape[1], x.device))
        q, k, v = self.sattn_qkv_proj(x).chunk(3, dim=-1)
        # Official behaviour: the self-attention mask is computed but not applied.
        x = self.layernorm1(x + self.sattn_out_proj(self._attend(q, k, v, None, rope)))
        if self.use_cross_attention:
            assert cond is not None
            if self.config.xattn_mode == "kv_from_cond_q_from_x":
                k, v = self.xattn_kv_proj(cond).chunk(2, dim=-1)
                q = self.xattn_q_proj(x)
            else:
                k, v = self.xattn_kv_proj(x).chunk(2, dim=-1)
                q = self.xattn_q_proj(cond)
            x = self.xattn_layernorm(
                x + self.xattn_out_proj(self._attend(q, k, v, attn_mask, rope)))
        h = self.mlp_act(self.mlp0(x))
        if self.config.noise_conditioning == "film":
            scale, shift = self.mlp_film_cond_proj(noise_emb)[:, None, :].chunk(2, dim=-1)
            h = self.norm_no_learnable(h) * (1.0 + scale) + shift
        x = self.layernorm2(x + self.mlp1(self.mlp_dropout(h)))
        return x


def _sinusoidal_table(length: int, d: int, device: torch.device) -> Tensor:
    """Standard transformer positional table (length, d): sin on even dims, cos on odd dims."""
    pos = torch.arange(length, device=device, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, device=device).float() * (-math.log(10000.0) / d))
    table = torch.zeros(length, d, device=device)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div)
    return table


class EgoDenoiser(nn.Module):
    """Predicts x₀ (B, T, 496) from x_t, the noise level t and the head-motion conditioning."""

    def __init__(self, config: DenoiserConfig) -> None:
        """Build every module under its official state_dict name."""
        super().__init__()
        self.config = config
        d = config.d_latent
        modalities = MODALITIES_WITH_HANDS if config.include_hands else MODALITIES_WITH_HANDS[:3]
        self.modalities = modalities
        act = config.activation
        self.encoders = nn.ModuleDict({
            name: nn.Sequential(nn.Linear(k, d), _activation(act), nn.Linear(d, d),
                                _activation(act), nn.Linear(d, d))
            for name, k in modalities
        })
        self.decoders = nn.ModuleDict({
            name: nn.Sequential(nn.Linear(d, d), nn.LayerNorm(d), _activation(act),
                                nn.Linear(d, d), _activation(act), nn.Linear(d, k))
            for name, k in modalities
        })
        self.latent_from_cond = nn.Linear(config.d_cond, d)
        self.noise_emb = nn.Embedding(config.max_t, config.d_noise_emb)
        if config.noise_conditioning == "token":
            self.noise_emb_token_proj = nn.Linear(config.d_noise_emb, d, bias=False)
        self.encoder_layers = nn.ModuleList(
            TransformerBlock(config, use_cross_attention=False)
            for _ in range(config.encoder_layers))
        self.decoder_layers = nn.ModuleList(
            TransformerBlock(config, use_cross_attention=True)
            for _ in range(config.decoder_layers))

    def set_dropout(self, p: float) -> None:
        """Dropout probability of every block in training mode (the config's until set).

        A training choice, not part of the weights: e.g. fine-tuning weights trained without
        it. `config` keeps the value they were built with; evaluation never drops.
        """
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {p}")
        for block in (*self.encoder_layers, *self.decoder_layers):
            assert isinstance(block, TransformerBlock)
            block.mlp_dropout.p = p

    def make_cond(self, T_world_cpf: Tensor, T_cpf_tm1_cpf_t: Tensor,
                  hand_positions_wrt_cpf: Tensor | None = None) -> Tensor:
        """Fourier-encoded conditioning (B, T, d_cond)."""
        cfg = self.config
        raw = make_cond_raw(
            cfg.cond_param, T_world_cpf, T_cpf_tm1_cpf_t,
            cfg.include_canonicalized_cpf_rotation_in_cond,
            hand_positions_wrt_cpf if cfg.include_hand_positions_cond else None,
        )
        return fourier_encode(raw, cfg.fourier_enc_freqs)

    def forward(
        self,
        x_t_packed: Tensor,
        t: Tensor,
        T_world_cpf: Tensor,
        T_cpf_tm1_cpf_t: Tensor,
        hand_positions_wrt_cpf: Tensor | None = None,
        mask: Tensor | None = None,
        cond_dropout_keep_mask: Tensor | None = None,
        project_output_rotmats: bool = False,
    ) -> Tensor:
        """x̂₀ (B, T, D) from x_t (B, T, D), integer t ∈ [1, max_t] (B,), poses (B, T, 7)."""
        B, T, _ = x_t_packed.shape
        cfg = self.config
        # 1. Modality encoders, summed into one token per frame.
        token = None
        offset = 0
        for name, k in self.modalities:
            enc = self.encoders[name](x_t_packed[..., offset:offset + k])
            token = enc if token is None else token + enc
            offset += k
        assert token is not None
        # 2–4. Noise embedding (row t−1) and conditioning.
        noise_emb = self.noise_emb(t.long() - 1)
        cond = self.make_cond(T_world_cpf, T_cpf_tm1_cpf_t, hand_positions_wrt_cpf)
        if cond_dropout_keep_mask is not None:
            cond = cond * cond_dropout_keep_mask[:, None, None].to(cond.dtype)
        enc_x = self.latent_from_cond(cond)
        dec_x = token
        if cfg.positional_encoding == "transformer":
            table = _sinusoidal_table(T, cfg.d_latent, x_t_packed.device).to(enc_x.dtype)
            enc_x = enc_x + table
            dec_x = dec_x + table
        # 5. The noise token goes first in both streams.
        if cfg.noise_conditioning == "token":
            noise_token = self.noise_emb_token_proj(noise_emb)[:, None, :]
            enc_x = torch.cat((noise_token, enc_x), dim=1)
            dec_x = torch.cat((noise_token, dec_x), dim=1)
        L = enc_x.shape[1]
        # 6. Key mask, broadcast over queries.
        attn_mask = None
        if mask is not None:
            if cfg.noise_conditioning == "token":
                mask = torch.cat((mask.new_ones(B, 1), mask), dim=1)
            attn_mask = mask[:, None, None, :].expand(B, 1, L, L)
        # 7. Encoder, then decoder with cross-attention to the encoder's output.
        for layer in self.encoder_layers:
            enc_x = layer(enc_x, attn_mask, noise_emb, None)
        for layer in self.decoder_layers:
            dec_x = layer(dec_x, attn_mask, noise_emb, enc_x)
        # 8–9. Drop the noise token; modality decoders.
        if cfg.noise_conditioning == "token":
            dec_x = dec_x[:, 1:, :]
        out = torch.cat([self.decoders[name](dec_x) for name, _ in self.modalities], dim=-1)
        if project_output_rotmats:
            state = DenoiseState.unpack(out, cfg.include_hands)
            U, _, Vh = torch.linalg.svd(state.body_rotmats)
            body = U @ Vh
            hands = None
            if state.hand_rotmats is not None:
                U, _, Vh = torch.linalg.svd(state.hand_rotmats)
                hands = U @ Vh
            out = DenoiseState(state.betas, body, state.contacts, hands).pack()
        return out
