"""The pooled text read-out (models/text_readout.py): a ridge fit of the SGTT's pooled MLP over the
training captions, checked against exact answers, the caption bank that training fills, and the read-out's
calibration (prompts moved out to the captions' radius, the null never)."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from amm_lightning.models.sgtt import SGTT
from amm_lightning.models.text_readout import (MAX_POOL_GAIN, calibrate_pooled, check_ridge, linearise_pooled_text,
                                                pooled_shell, ridge_readout, set_pool_calibration)
from amm_lightning.modules.caption_bank import CaptionBank, read_record


def _linear(d_in: int, d_out: int, seed: int = 0) -> nn.Linear:
    torch.manual_seed(seed)
    lin = nn.Linear(d_in, d_out)
    with torch.no_grad():
        lin.weight.normal_()
        lin.bias.normal_()
    return lin


def test_a_linear_head_is_recovered_where_the_captions_vary():
    head = _linear(6, 4)
    pooled = torch.randn(200, 6, dtype=torch.float64).float() * 3.0
    lin, r2 = ridge_readout(head, pooled, 1e-9)
    torch.testing.assert_close(lin.weight, head.weight, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(lin.bias, head.bias, rtol=1e-4, atol=1e-4)
    assert r2 > 0.999999


def test_the_slope_along_a_direction_shrinks_by_its_variance():
    """Captions at +-a along e0 (variance a^2 per caption): the fitted slope is w a^2 / (a^2 + ridge),
    and along a direction no caption varies in the read-out answers with the mean output."""
    head = _linear(3, 2, seed=1)
    a, ridge = 0.5, 0.1
    base = torch.tensor([0.3, -0.2, 0.7])
    pooled = torch.stack([base + torch.tensor([a, 0.0, 0.0]), base - torch.tensor([a, 0.0, 0.0])] * 10)
    lin, _ = ridge_readout(head, pooled, ridge)
    shrink = a * a / (a * a + ridge)
    torch.testing.assert_close(lin.weight[:, 0], head.weight[:, 0] * shrink, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(lin.weight[:, 1:], torch.zeros(2, 2), rtol=0, atol=1e-6)
    mean_out = head(pooled).mean(0)
    off = base + torch.tensor([0.0, 5.0, -3.0])  # moved only where the captions never varied
    torch.testing.assert_close(lin(off), mean_out, rtol=1e-5, atol=1e-5)


def test_an_sgtt_gets_a_linear_head_that_rebuilds_from_its_config():
    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_pooled=True)
    pooled = torch.randn(40, net.text_dim)
    with torch.no_grad():
        mlp_out = net.pool_embed(pooled)
    r2 = linearise_pooled_text(net, pooled, 0.1)
    assert isinstance(net.pool_embed, nn.Linear) and net.config()["pool_head"] == "linear"
    assert 0.0 < r2 <= 1.0
    again = SGTT(**{k: v for k, v in net.config().items()})
    again.load_state_dict(net.state_dict())  # strict: the config describes the weights
    torch.testing.assert_close(again.pool_embed(pooled), net.pool_embed(pooled))
    with torch.no_grad():
        assert float((net.pool_embed(pooled) - mlp_out).pow(2).mean()) < float(mlp_out.var()) * (1 - r2 + 1e-3)
    z = torch.randn(2, 1, 8, 32)
    v = net(z, torch.rand(2), torch.randn(2, 8, 32), torch.randn(2, 5, net.text_dim))
    assert v.shape == z.shape and torch.isfinite(v).all()


def test_refusals():
    with pytest.raises(ValueError, match="pool_head"):
        SGTT.from_preset("tiny", text_pooled=True, pool_head="mlp3")
    with pytest.raises(ValueError, match="text_pooled"):
        linearise_pooled_text(SGTT.from_preset("tiny"), torch.randn(4, 384), 0.1)
    net = SGTT.from_preset("tiny", text_pooled=True)
    with pytest.raises(ValueError, match=r"\(K, 384\)"):
        linearise_pooled_text(net, torch.randn(4, 12), 0.1)
    for bad in (0, -1.0, float("nan"), True, "0.1", 1e9):
        with pytest.raises(ValueError, match="text_readout_ridge"):
            check_ridge(bad)
    assert check_ridge(None) is None and check_ridge(1) == 1.0


def test_the_bank_keeps_distinct_captions_and_round_trips():
    bank = CaptionBank(max_size=3)
    rows = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    assert bank.missing(["a", "b", "a"]) == [0, 1, 2]
    bank.add(["a", "b", "a", "c"], rows)
    assert len(bank) == 3
    torch.testing.assert_close(bank.pooled(), rows[[0, 1, 3]])
    bank.add(["d"], rows[:1])  # full: nothing more
    assert len(bank) == 3
    assert bank.missing(["d", "a"]) == []  # full: nothing worth pooling
    half = CaptionBank(max_size=8)
    half.add(["a"], rows[:1])
    assert half.missing(["a", "b"]) == [1]
    nan = torch.full((1, 3), float("nan"))
    other = CaptionBank(max_size=8)
    other.add(["x"], nan)  # a non-finite state is not kept
    assert len(other) == 0
    other.load_state(bank.state(0.1))
    torch.testing.assert_close(other.pooled(), bank.pooled())
    ridge, caps, pooled = read_record(bank.state(0.1), "ckpt")
    assert ridge == 0.1 and caps == ["a", "b", "c"] and pooled.shape == (3, 3)


@pytest.mark.parametrize("record, match", [
    ("nope", "must be a dict"),
    ({"ridge": 0, "captions": ["a"], "pooled": torch.zeros(1, 3)}, "ridge"),
    ({"captions": ["a"], "pooled": torch.zeros(1, 3)}, "ridge is missing"),
    ({"ridge": 0.1, "captions": [1], "pooled": torch.zeros(1, 3)}, "list of strings"),
    ({"ridge": 0.1, "captions": ["a", "b"], "pooled": torch.zeros(1, 3)}, "K=2"),
    ({"ridge": 0.1, "captions": ["a"], "pooled": torch.full((1, 3), float("inf"))}, "NaN or infinite"),
    ({"ridge": 0.1, "captions": ["a"], "pooled": torch.zeros(1, 3, dtype=torch.int64)}, "float tensor"),
])
def test_a_bad_checkpoint_record_is_refused_by_name(record, match):
    with pytest.raises(ValueError, match=match) as e:
        read_record(record, "runs/x/last.ckpt")
    assert "runs/x/last.ckpt" in str(e.value)
    with pytest.raises(ValueError):
        CaptionBank(max_size=1)


# ----------------------------------------------------------------------------- the calibration

def test_the_shell_is_the_captions_mean_and_mean_distance():
    c = torch.tensor([1.0, -2.0, 0.5])
    offsets = torch.tensor([[2.0, 0, 0], [-2.0, 0, 0], [0, 4.0, 0], [0, -4.0, 0]])
    center, radius = pooled_shell(c + offsets)
    torch.testing.assert_close(center, c)
    assert radius == pytest.approx(3.0)
    with pytest.raises(ValueError, match="K >= 2"):
        pooled_shell(c[None])


def test_weak_prompts_move_out_to_the_radius_and_the_null_never_moves():
    c, r = torch.tensor([1.0, 1.0]), torch.tensor(2.0)
    e = torch.tensor([[2.0, 1.0],    # 1 from c: moved out to 2, same direction
                      [1.0, 4.0],    # 3 from c: already beyond, unchanged
                      [1.1, 1.0],    # 0.1 from c: gain capped at MAX_POOL_GAIN
                      [1.0, 1.0],    # at c: no direction, unchanged (and no NaN)
                      [2.0, 1.0]])   # a weak null row: not flagged, unchanged
    rows = torch.tensor([True, True, True, True, False])
    out = calibrate_pooled(e, c, r, rows)
    want = torch.tensor([[3.0, 1.0], [1.0, 4.0], [1.0 + 0.1 * MAX_POOL_GAIN, 1.0], [1.0, 1.0], [2.0, 1.0]])
    torch.testing.assert_close(out, want)
    assert calibrate_pooled(e.bfloat16(), c, r, rows).dtype == torch.bfloat16


def _randomised(net: nn.Module) -> nn.Module:
    # a fresh SGTT predicts 0 (zero-init); random weights make the text's effect visible
    torch.manual_seed(3)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.05)
    return net


def test_an_sgtt_calibrates_only_the_flagged_rows():
    torch.manual_seed(0)
    net = _randomised(SGTT.from_preset("tiny", text_pooled=True, pool_head="linear"))
    pooled = torch.randn(30, net.text_dim) * 2.0
    radius = set_pool_calibration(net, pooled)
    with torch.no_grad():
        e = net.pool_embed(pooled)
    assert radius == pytest.approx(float((e - e.mean(0)).norm(dim=-1).mean()), rel=1e-5)
    again = SGTT(**net.config())  # the config says pool_calibration, the state dict holds the buffers
    again.load_state_dict(net.state_dict())
    torch.testing.assert_close(again.pool_center, e.mean(0), rtol=1e-5, atol=1e-5)

    z, t, shape = torch.randn(2, 1, 8, 32), torch.rand(2), torch.randn(2, 8, 32)
    text = torch.randn(1, 5, net.text_dim).expand(2, -1, -1)  # one prompt, twice
    with torch.no_grad():
        plain = net(z, t, shape, text)
        cal = net(z, t, shape, text, calibrate_text=torch.tensor([True, False]))
        pooled_text = net.pool_embed(net.pool_text(text, net.text_norm(text), torch.ones(2, 5, dtype=torch.bool)))
    torch.testing.assert_close(cal[1], plain[1])  # the unflagged (null) row as without the calibration
    weak = float((pooled_text[0] - net.pool_center).norm()) < radius
    assert weak and not torch.allclose(cal[0], plain[0])
    # bf16 autocast and a padded text batch (row 1 has two real tokens): finite, the null row still as is
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        half = net(z, t, shape, text, text_mask=mask, calibrate_text=torch.tensor([True, False]))
        half_plain = net(z, t, shape, text, text_mask=mask)
    assert torch.isfinite(half).all()
    torch.testing.assert_close(half[1], half_plain[1])


def test_calibration_refusals():
    with pytest.raises(ValueError, match="pool_calibration needs"):
        SGTT.from_preset("tiny", pool_calibration=True)
    net = SGTT.from_preset("tiny", text_pooled=True)
    z = torch.randn(2, 1, 8, 32)
    with pytest.raises(ValueError, match="calibrate_text needs pool_calibration"):
        net(z, torch.rand(2), torch.randn(2, 8, 32), torch.randn(2, 5, 384), calibrate_text=torch.ones(2).bool())
    with pytest.raises(ValueError, match="text_pooled"):
        set_pool_calibration(SGTT.from_preset("tiny"), torch.randn(4, 384))
