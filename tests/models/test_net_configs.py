"""Typed network configs (issue 20): DyMeshVAEConfig / SGTTConfig hold presets, checks and the
bundle JSON; the networks take a config or the old keywords and build the same thing."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from amm_lightning import bundles as B
from amm_lightning.models.dymesh_vae import PRESETS, DyMeshVAEConfig, DyMeshVAEFlex
from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS, SGTTConfig


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("kw", [dict(preset="tiny"), dict(preset="tiny", width=48, num_heads=2, dec_blocks=3),
                                dict(preset="tiny", chunking="holistic", neighbourhood="one_ring", tdgw=False)])
def test_vae_config_and_keywords_build_the_same_network(kw):
    torch.manual_seed(0)
    old = DyMeshVAEFlex(**kw)
    torch.manual_seed(0)
    new = DyMeshVAEFlex(DyMeshVAEConfig(**kw))
    assert _same_state(old, new) and old.config == new.config
    # the positional preset of the old signature
    torch.manual_seed(0)
    assert _same_state(DyMeshVAEFlex(kw["preset"], **{k: v for k, v in kw.items() if k != "preset"}), old)
    # the JSON round trip rebuilds the architecture
    again = DyMeshVAEFlex(DyMeshVAEConfig.from_dict(json.loads(json.dumps(new.cfg.to_dict()))))
    assert again.load_state_dict(new.state_dict(), strict=True) is not None
    assert again.cfg == new.cfg


def test_vae_config_fills_the_preset_and_keeps_the_summary():
    cfg = DyMeshVAEConfig(preset="small", width=64)
    assert (cfg.width, cfg.num_heads, cfg.dec_blocks) == (64, PRESETS["small"]["num_heads"],
                                                          PRESETS["small"]["dec_blocks"])
    net = DyMeshVAEFlex(cfg)
    assert net.config == cfg.summary() and net.config["width"] == 64 and net.width == 64
    assert list(net.config)[:6] == ["preset", *PRESETS["small"]]  # the key order bundles/logs saw


@pytest.mark.parametrize("kw, msg", [
    (dict(preset="huge"), "preset must be one of"),
    (dict(preset="tiny", width=30, num_heads=4), "not divisible by num_heads"),
    (dict(gamma=0.0), "gamma must be > 0"),
    (dict(chunking="sliding"), "chunking must be"),
    (dict(min_tokens=-1), "min_tokens"),
    (dict(zero_init="xavier"), "zero_init must be"),
    (dict(traj_freq=0.0), "traj_freq must be a finite number > 0"),
    (dict(traj_freq=float("nan")), "traj_freq must be a finite number > 0"),
])
def test_vae_config_checks_without_building(kw, msg):
    with pytest.raises(ValueError, match=msg):
        DyMeshVAEConfig(**kw)
    with pytest.raises(ValueError, match=msg):  # the network's keywords reach the same checks
        DyMeshVAEFlex(**kw)


def test_config_and_keywords_together_are_refused():
    with pytest.raises(TypeError, match="not both"):
        DyMeshVAEFlex(DyMeshVAEConfig(preset="tiny"), width=48)
    with pytest.raises(TypeError, match="not both"):
        SGTT(SGTTConfig(), width=64)
    with pytest.raises(TypeError, match="bogus"):
        DyMeshVAEFlex(preset="tiny", bogus=1)


def test_sgtt_config_and_keywords_build_the_same_network():
    kw = dict(SGTT_PRESETS["tiny"], text_dim=16, shape_guidance="input")
    torch.manual_seed(0)
    old = SGTT(**kw)
    torch.manual_seed(0)
    new = SGTT(SGTTConfig(**kw))
    torch.manual_seed(0)
    preset = SGTT.from_preset("tiny", text_dim=16, shape_guidance="input")
    assert _same_state(old, new) and _same_state(old, preset)
    assert new.config() == new.cfg.to_dict() == SGTTConfig.from_dict(json.loads(json.dumps(old.config()))).to_dict()
    assert new.cfg.shape_dim == new.cfg.latent_dim and isinstance(SGTTConfig(mlp_ratio=2).mlp_ratio, float)
    with pytest.raises(ValueError, match="even size"):
        SGTTConfig(width=64, heads=3)


@pytest.mark.parametrize("name, config_cls", [("DyMeshVAEFlex", DyMeshVAEConfig), ("SGTT", SGTTConfig)])
def test_bundle_keywords_are_the_config_fields(name, config_cls):
    spec = B.NETWORK_REGISTRY[name]
    assert set(spec.kwarg_kinds) == {f.name for f in dataclasses.fields(config_cls)}
    assert not spec.required
    # the constructor's own `config` parameter is no bundle keyword: a bundle names fields only
    with pytest.raises(B.BundleError, match="no keyword 'config'"):
        B.check_network_kwargs(name, {"config": "tiny"}, "t")
    # every field of a default config passes the bundle check as it is
    assert B.check_network_kwargs(name, config_cls().to_dict(), "t") == config_cls().to_dict()


def test_bundle_field_kinds_follow_the_annotations():
    kinds = B.NETWORK_REGISTRY["DyMeshVAEFlex"].kwarg_kinds
    assert kinds["width"] == {"int", "null"} and kinds["grad_checkpoint"] == {"bool", "str"}
    assert kinds["gamma"] == {"float"} and kinds["preset"] == {"str"}
    with pytest.raises(B.BundleError, match="'chunking' must be str"):
        B.check_network_kwargs("DyMeshVAEFlex", {"chunking": 3}, "t")
    with pytest.raises(B.BundleError, match="'depth' must be int"):
        B.check_network_kwargs("SGTT", {"depth": 2.5}, "t")


def test_traj_freq_scales_the_trajectory_bands():
    from amm_lightning.models.embedding import FourierEmbed

    x = torch.tensor([[1.0, -0.5]])
    f = FourierEmbed(2, 2, base=0.25)(x)  # [x, sin(pi/4 x), sin(pi/2 x), cos(pi/4 x), cos(pi/2 x)] per channel
    angles = [math.pi / 4, math.pi / 2, -math.pi / 8, -math.pi / 4]  # channel-major: x0 at f, 2f; x1 at f, 2f
    want = torch.tensor([[1.0, -0.5, *map(math.sin, angles), *map(math.cos, angles)]])
    torch.testing.assert_close(f, want)
    torch.testing.assert_close(FourierEmbed(2, 2)(x), FourierEmbed(2, 2, base=1.0)(x))  # the paper's bands
    net = DyMeshVAEFlex(preset="tiny", traj_bands=2, traj_freq=0.25)
    torch.testing.assert_close(net.traj_embed.fourier.freqs, torch.tensor([0.25, 0.5]) * math.pi)
