"""Warmup + cosine schedule values and the EMA shadow (maths, swap, state round trip)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from amm_lightning.modules.ema import EMA
from amm_lightning.modules.optim import warmup_cosine, warmup_cosine_factor


def test_warmup_cosine_factor_values():
    f = lambda s: warmup_cosine_factor(s, warmup_steps=10, total_steps=110, min_lr_ratio=0.1)  # noqa: E731
    assert f(0) == pytest.approx(0.1)  # (0 + 1) / 10
    assert f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0)  # cosine starts at the peak
    assert f(60) == pytest.approx(0.1 + 0.9 * 0.5)  # half way through the decay
    assert f(110) == pytest.approx(0.1) and f(500) == pytest.approx(0.1)
    assert all(f(s) >= f(s + 1) for s in range(10, 120))


def test_warmup_cosine_lambda_lr_steps_lr():
    p = nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=2e-4)
    sched = warmup_cosine(opt, warmup_steps=4, total_steps=20)
    lrs = []
    for _ in range(20):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(0.5e-4) and lrs[3] == pytest.approx(2e-4)
    assert lrs[-1] == pytest.approx(2e-4 * 0.5 * (1 + math.cos(math.pi * 15 / 16)))
    with pytest.raises(ValueError):
        warmup_cosine(opt, total_steps=None)


def test_warmup_cosine_restarts_per_cycle():
    p = nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=1.0)
    sched = warmup_cosine(opt, warmup_steps=2, total_steps=30, cycle_steps=10)
    lrs = []
    for _ in range(30):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[:10] == pytest.approx(lrs[10:20]) and lrs[10:20] == pytest.approx(lrs[20:])
    assert lrs[0] == pytest.approx(0.5) and lrs[2] == pytest.approx(1.0)


def test_ema_update_matches_formula_and_swap_restores():
    net = nn.Linear(3, 2)
    ema = EMA(decay=0.9)
    ema.init_from(net)
    w0 = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update(net, step=1)
    assert torch.allclose(ema.shadow["weight"], 0.9 * w0 + 0.1 * (w0 + 1.0))
    live = net.weight.detach().clone()
    with ema.swap_into(net):
        assert torch.allclose(net.weight, ema.shadow["weight"])
    assert torch.equal(net.weight, live)
    sd = ema.averaged_state_dict(net)
    assert set(sd) == set(net.state_dict()) and torch.allclose(sd["weight"], ema.shadow["weight"])


def test_ema_start_step_copies_weights_and_state_round_trip():
    net = nn.Linear(2, 2)
    ema = EMA(decay=0.99, start_step=5)
    ema.update(net, step=0)  # first call initialises
    with torch.no_grad():
        net.bias.fill_(3.0)
    ema.update(net, step=1)  # before start_step: follows the weights
    assert torch.allclose(ema.shadow["bias"], torch.full((2,), 3.0))
    other = EMA(decay=0.99, start_step=5)
    other.load_state_dict(ema.state_dict())
    assert torch.equal(other.shadow["bias"], ema.shadow["bias"]) and other.num_updates == ema.num_updates
    with pytest.raises(ValueError):
        EMA(decay=1.0)


def test_ema_fused_update_matches_per_parameter_lerp_with_mixed_dtypes():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 3), nn.LayerNorm(3), nn.Linear(3, 2)).to(torch.bfloat16)
    ema = EMA(decay=0.75)
    ema.init_from(net)
    expected = {n: s.clone() for n, s in ema.shadow.items()}
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p))
    ema.update(net, step=3)
    for name, p in net.named_parameters():
        expected[name].lerp_(p.detach().float(), 0.25)
        assert ema.shadow[name].dtype == torch.float32
        torch.testing.assert_close(ema.shadow[name], expected[name], rtol=0, atol=0)
