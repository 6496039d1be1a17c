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

"""The motion prior's pieces: conditioning invariances, network layout, checkpoints, sampler."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import save_file
import torch

from egoallo_ros.diffusion.loss import noise_level_weights
from egoallo_ros.diffusion.sampler import blend_weights, sample, SamplerConfig, window_starts
from egoallo_ros.diffusion.schedule import NoiseSchedule, quadratic_ts
from egoallo_ros.geometry import (
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    se3_compose,
    se3_exp,
    yaw_quat,
)
from egoallo_ros.model.checkpoint import (
    config_from_yaml,
    config_to_yaml,
    load_denoiser,
    save_checkpoint,
)
from egoallo_ros.model.conditioning import fourier_encode, make_cond_raw, relative_cpf_motion
from egoallo_ros.model.config import ConfigChanges, DenoiserConfig, OFFICIAL, TINY
from egoallo_ros.model.network import EgoDenoiser
from egoallo_ros.model.state import DenoiseState


def _walk(n: int = 40, seed: int = 0) -> torch.Tensor:
    """A smooth, head-like CPF trajectory (n, 7): forward +Z of the CPF roughly horizontal."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 3, n)
    yaw = 0.3 * torch.sin(t) + 0.1 * torch.randn(n, generator=g).cumsum(0) * 0.05
    # CPF +Z forward: rotate the CPF so +Z points along world +X, +Y up, then yaw.
    # (0.5, 0.5, 0.5, 0.5) maps CPF +Z to world +X and CPF +Y to world +Z.
    base = quat_normalize(torch.tensor([0.5, 0.5, 0.5, 0.5]))
    q = quat_multiply(yaw_quat(yaw), base.expand(n, 4))
    p = torch.stack((t, 0.2 * torch.sin(2 * t), 1.6 + 0.02 * torch.sin(5 * t)), dim=-1)
    return torch.cat((q, p), dim=-1)


def _floor_plane_transform(yaw: float, x: float, y: float) -> torch.Tensor:
    return torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2), x, y, 0.0])


def _cond(param: str, Ts: torch.Tensor) -> torch.Tensor:
    return make_cond_raw(param, Ts[None, 1:], relative_cpf_motion(Ts)[None])[0]


@pytest.mark.parametrize("param,spatial,temporal", [
    ("ours", True, True),
    ("canonicalized", True, False),
    ("absolute", False, True),
    ("absrel", False, True),
    ("absrel_global_deltas", False, True),
])
def test_conditioning_invariances(param: str, spatial: bool, temporal: bool) -> None:
    Ts = _walk()
    T = _floor_plane_transform(1.1, 3.0, -2.0)
    moved = se3_compose(T.expand_as(Ts), Ts)
    c, c_moved = _cond(param, Ts), _cond(param, moved)
    assert torch.allclose(c, c_moved, atol=1e-5) == spatial
    # A window starting 5 frames later must see the same per-frame vectors on shared frames.
    c_late = _cond(param, Ts[5:])
    assert torch.allclose(c[5:], c_late, atol=1e-5) == temporal


def test_ours_depends_on_height() -> None:
    Ts = _walk()
    up = Ts.clone()
    up[:, 6] += 0.3
    assert not torch.allclose(_cond("ours", Ts), _cond("ours", up))


def test_fourier_layout() -> None:
    x = torch.tensor([[0.5, -1.0]])
    out = fourier_encode(x, 3)
    s = torch.tensor([0.5, 1.0, 2.0, -1.0, -2.0, -4.0])
    expected = torch.cat((x[0], torch.sin(s), torch.cos(s)))
    assert torch.allclose(out[0], expected)
    assert OFFICIAL.d_cond == 154


def test_config_changes_names_every_field() -> None:
    """`DenoiserConfig.replace`'s typed keywords are exactly the config's fields."""
    fields = {f.name for f in dataclasses.fields(DenoiserConfig)}
    assert set(ConfigChanges.__annotations__) == fields
    assert TINY.replace(cond_param="absrel").cond_param == "absrel"


def test_official_layout_and_parameter_count() -> None:
    model = EgoDenoiser(OFFICIAL)
    assert sum(p.numel() for p in model.parameters()) == 50_447_088
    sd = model.state_dict()
    shapes = {k: tuple(v.shape) for k, v in sd.items()}
    assert shapes["encoders.body_rotmats.0.weight"] == (512, 189)
    assert shapes["decoders.hand_rotmats.5.weight"] == (270, 512)
    assert shapes["decoders.contacts.1.weight"] == (512,)
    assert shapes["latent_from_cond.weight"] == (512, 154)
    assert shapes["noise_emb.weight"] == (1000, 1024)
    assert shapes["noise_emb_token_proj.weight"] == (512, 1024)
    assert "noise_emb_token_proj.bias" not in shapes
    assert shapes["encoder_layers.5.sattn_qkv_proj.weight"] == (1536, 512)
    assert shapes["decoder_layers.5.xattn_kv_proj.weight"] == (1024, 512)
    assert "encoder_layers.0.xattn_q_proj.weight" not in shapes
    freqs = sd["decoder_layers.3.rotary_emb.freqs"]
    assert freqs.shape == (64,)
    assert torch.allclose(freqs, 10000.0 ** (-2 * torch.arange(64) / 128.0))
    assert len(sd) == 222


OFFICIAL_YAML = """!!python/object:egoallo.network.EgoDenoiserConfig
max_t: 1000
fourier_enc_freqs: 3
d_latent: {d_latent}
d_feedforward: {d_ff}
d_noise_emb: {d_noise}
num_heads: {heads}
encoder_layers: 1
decoder_layers: 1
dropout_p: 0.0
activation: gelu
positional_encoding: rope
noise_conditioning: token
xattn_mode: kv_from_cond_q_from_x
include_canonicalized_cpf_rotation_in_cond: true
include_hands: true
cond_param: ours
include_hand_positions_cond: false
"""


def _write_official_layout(root: Path, cfg: DenoiserConfig, drop_key: str | None = None) -> Path:
    """A checkpoint as the official code writes it, with random weights."""
    (root / "model_config.yaml").write_text(OFFICIAL_YAML.format(
        d_latent=cfg.d_latent, d_ff=cfg.d_feedforward, d_noise=cfg.d_noise_emb,
        heads=cfg.num_heads))
    ckpt = root / "checkpoints_3000000"
    ckpt.mkdir()
    torch.manual_seed(0)
    state = {k: torch.randn_like(v) if not k.endswith("freqs") else v
             for k, v in EgoDenoiser(cfg).state_dict().items()}
    if drop_key:
        state.pop(drop_key)
    save_file(state, str(ckpt / "model.safetensors"))
    return ckpt


def test_load_official_layout_strictly(tmp_path: Path) -> None:
    ckpt = _write_official_layout(tmp_path, TINY)
    model = load_denoiser(tmp_path)
    assert model.config == TINY
    x = torch.randn(2, 10, 496)
    Ts = _walk(11)
    out = model(x, torch.tensor([1, 1000]), Ts[None, 1:].expand(2, -1, -1),
                relative_cpf_motion(Ts)[None].expand(2, -1, -1))
    assert out.shape == (2, 10, 496)
    assert load_denoiser(ckpt).state_dict().keys() == model.state_dict().keys()


def test_set_dropout_drops_only_in_training() -> None:
    torch.manual_seed(0)
    model = EgoDenoiser(TINY)
    x = torch.randn(2, 10, 496)
    Ts = _walk(11)
    args = (x, torch.tensor([1, 500]), Ts[None, 1:].expand(2, -1, -1),
            relative_cpf_motion(Ts)[None].expand(2, -1, -1))
    model.train()
    assert torch.equal(model(*args), model(*args))  # TINY trains without dropout
    model.eval()
    before = model(*args)
    model.set_dropout(0.3)
    assert model.config.dropout_p == TINY.dropout_p  # the weights' config is kept
    torch.testing.assert_close(model(*args), before, rtol=0, atol=0)
    model.train()
    assert not torch.allclose(model(*args), model(*args))
    with pytest.raises(ValueError, match="dropout"):
        model.set_dropout(1.0)


def test_load_rejects_missing_key(tmp_path: Path) -> None:
    _write_official_layout(tmp_path, TINY, drop_key="decoder_layers.0.rotary_emb.freqs")
    with pytest.raises(ValueError, match="missing.*rotary_emb.freqs"):
        load_denoiser(tmp_path)


def test_yaml_loader_is_safe() -> None:
    with pytest.raises(ValueError, match="not a readable"):
        config_from_yaml("!!python/object/apply:os.system ['true']\n")
    with pytest.raises(ValueError, match="unknown config fields"):
        config_from_yaml("d_latent: 64\nnot_a_field: 1\n")
    assert config_from_yaml("d_latent: 64\nnum_heads: 4\n").d_latent == 64


def test_official_dump_with_cached_d_cond_loads(tmp_path: Path) -> None:
    # The official training code dumps the config after building the model, so the cached
    # property d_cond sits beside the fields; the value must agree with the fields.
    official = config_to_yaml(OFFICIAL) + "d_cond: 154\n"
    assert config_from_yaml(official) == OFFICIAL
    absrel = config_to_yaml(TINY.replace(cond_param="absrel")) + "d_cond: 168\n"
    assert config_from_yaml(absrel).d_cond == 168
    with pytest.raises(ValueError, match="d_cond: 155 disagrees with the 154"):
        config_from_yaml(config_to_yaml(OFFICIAL) + "d_cond: 155\n")
    _write_official_layout(tmp_path, TINY)
    (tmp_path / "model_config.yaml").write_text(config_to_yaml(TINY) + f"d_cond: {TINY.d_cond}\n")
    assert load_denoiser(tmp_path).config == TINY


def test_save_load_round_trip_fp16(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = EgoDenoiser(TINY)
    save_checkpoint(tmp_path, 7, model, dtype=torch.float16)
    back = load_denoiser(tmp_path)
    for (k, a), b in zip(model.state_dict().items(), back.state_dict().values()):
        tol = 0 if k.endswith("freqs") else 2e-3 * (1 + float(a.abs().max()))
        assert float((a - b).abs().max()) <= tol, k


def test_schedule_reference_values() -> None:
    s = NoiseSchedule.cosine()
    assert float(s.betas[1]) == pytest.approx(4.13e-5, rel=1e-2)
    assert float(s.betas[1000]) == pytest.approx(0.999)
    assert float(s.alpha_bar[1000]) == pytest.approx(2.43e-9, rel=1e-2)
    ts = quadratic_ts()
    assert ts[:3] == [1000, 841, 784] and ts[-3:] == [4, 1, 0] and len(ts) == 31
    w = noise_level_weights(s)
    assert float(w[1]) == pytest.approx(1.0)
    assert float(w[10]) == pytest.approx(0.075, abs=2e-3)
    assert float(w[100]) == pytest.approx(0.0114, abs=5e-4)


def test_windows_and_blend_weights() -> None:
    assert window_starts(128, 128, 32) == [0, 96]
    assert window_starts(300, 128, 32) == [0, 96, 192, 288]
    c = blend_weights(128, 32)
    assert float(c[0]) == pytest.approx(1 / 32) and float(c[31]) == 1.0
    assert float(c[127]) == pytest.approx(1 / 32)


def test_state_packing_round_trip() -> None:
    x = torch.randn(3, 5, 496)
    st = DenoiseState.unpack(x)
    assert torch.equal(st.pack(), x)
    proj = DenoiseState.unpack(x, project_rotmats=True)
    R = proj.body_rotmats
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5)
    assert torch.equal(proj.hand_rotmats, st.hand_rotmats)  # hands are not projected


def test_sampler_deterministic_and_shaped() -> None:
    torch.manual_seed(0)
    model = EgoDenoiser(TINY).eval()
    Ts = _walk(150)
    cfg = SamplerConfig(steps=5)
    a = sample(model, Ts, 0.0, 2, cfg, torch.Generator().manual_seed(3))
    b = sample(model, Ts, 0.0, 2, cfg, torch.Generator().manual_seed(3))
    c = sample(model, Ts, 0.0, 2, cfg, torch.Generator().manual_seed(4))
    assert a.body_rotmats.shape == (2, 149, 21, 3, 3)
    assert torch.equal(a.pack(), b.pack())
    assert not torch.equal(a.pack(), c.pack())
    R = a.body_rotmats
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-4)


def test_sampler_prefix_pins_first_frame() -> None:
    torch.manual_seed(0)
    model = EgoDenoiser(TINY).eval()
    Ts = _walk(40)
    prefix = DenoiseState.unpack(torch.randn(1, 8, 496), project_rotmats=True).pack()
    out = sample(model, Ts, 0.0, 1, SamplerConfig(steps=4), torch.Generator().manual_seed(0),
                 x_0_prefix=prefix)
    assert torch.allclose(out.pack()[:, 0, :16], prefix[:, 0, :16], atol=1e-5)
    assert torch.allclose(out.body_rotmats[:, 0], DenoiseState.unpack(prefix).body_rotmats[:, 0],
                          atol=1e-4)


def test_random_se3_helper_is_sane() -> None:
    # Guard the helper trajectory itself: CPF forward axis is horizontal-ish.
    Ts = _walk()
    f = quat_to_matrix(Ts[:, :4])[:, :, 2]
    assert float(f[:, 2].abs().max()) < 0.2
    assert np.isfinite(se3_exp(torch.zeros(6)).numpy()).all()
