"""The plain bf16 attention map (models/attention.py) and where Sync attention uses it."""

import math

import pytest
import torch

import amm_lightning.models.attention as attention
from amm_lightning.models.attention import plain_attention, prefers_plain_map
from amm_lightning.models.sync_attention import _sync_sdpa


def reference(q, k, v, key_mask, scale):
    """The formula in float64: softmax over the kept keys, a query with no key -> 0."""
    s = (q.double() @ k.double().transpose(-1, -2)) * scale
    keep = key_mask[:, None, None, :]
    p = torch.softmax(s.masked_fill(~keep, -math.inf), dim=-1).nan_to_num(0.0)
    return p @ v.double()


def inputs(dtype, B=2, H=2, Lq=48, Lk=80, d=8, dv=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(B, H, L, c, generator=g).to(dtype).requires_grad_()
               for L, c in ((Lq, d), (Lk, d), (Lk, dv)))
    mask = torch.ones(B, Lk, dtype=torch.bool)
    mask[1, Lk // 2:] = False  # a padded sample: its last keys are not real
    return q, k, v, mask


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.bfloat16, 4e-2)])
def test_plain_attention_matches_the_formula(dtype, tol):
    q, k, v, mask = inputs(dtype)
    scale = 1 / math.sqrt(q.shape[-1])
    out = plain_attention(q, k, v, mask, scale)
    assert out.dtype == dtype and out.shape == (2, 2, 48, 24)
    want = reference(q, k, v, mask, scale)
    assert (out.double() - want).abs().max() < tol
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    out.backward(g.to(dtype))
    leaves = [x.detach().double().requires_grad_() for x in (q, k, v)]
    reference(*leaves, mask, scale).backward(g.double())
    for x, ref in zip((q, k, v), leaves):
        err = (x.grad.double() - ref.grad).abs().max() / ref.grad.abs().max()
        assert err < tol, err
    # the masked keys get no gradient at all
    assert v.grad[1, :, 40:].abs().max() == 0 and k.grad[1, :, 40:].abs().max() == 0


def test_plain_attention_in_query_blocks_equals_one_block(monkeypatch):
    q, k, v, mask = inputs(torch.float32)
    whole = plain_attention(q, k, v, mask, 0.4)
    monkeypatch.setattr(attention, "PLAIN_BLOCK_ELEMS", 2 * 2 * 7 * 80)  # 7 queries a block: 7 blocks, the last of 6
    assert torch.allclose(plain_attention(q, k, v, mask, 0.4), whole, atol=1e-6)


def test_plain_attention_without_mask_and_with_a_query_that_has_no_key():
    q, k, v, mask = inputs(torch.bfloat16)
    scale = 0.3
    free = plain_attention(q, k, v, None, scale)
    assert (free.double() - reference(q, k, v, torch.ones_like(mask), scale)).abs().max() < 4e-2
    mask[0] = False  # sample 0 has no real key: its queries get 0, never NaN (as from the fused kernel)
    out = plain_attention(q, k, v, mask, scale)
    assert torch.equal(out[0], torch.zeros_like(out[0]))
    out.float().square().sum().backward()
    assert all(torch.isfinite(x.grad).all() for x in (q, k, v))


def test_prefers_plain_map_only_for_small_bf16_maps_on_a_bf16_cpu(monkeypatch):
    q32 = torch.zeros(2, 8, 512, 32)
    q16 = q32.to(torch.bfloat16)
    monkeypatch.setattr(attention, "_cpu_has_bf16", lambda: True)
    assert prefers_plain_map(q16, 512)
    assert not prefers_plain_map(q32, 512)  # fp32: the fused kernel is faster
    with torch.no_grad():
        assert prefers_plain_map(q16, 512)  # the forward alone is faster too
    assert not prefers_plain_map(q16, attention.PLAIN_MAP_MAX_ELEMS // (2 * 8 * 512) + 1)  # too large a map
    monkeypatch.setattr(attention, "_cpu_has_bf16", lambda: False)
    assert not prefers_plain_map(q16, 512)  # bf16 products emulated: not measured, keep the fused kernel


@pytest.mark.parametrize("with_vertex_stream", [True, False])
def test_sync_attention_plain_and_fused_paths_agree(monkeypatch, with_vertex_stream):
    """_sync_sdpa gives the same streams (within bf16 rounding) from either kernel, padded keys included."""
    g = torch.Generator().manual_seed(3)
    B, Lq, Lk, C, K, heads = 2, 40, 56, 32, 2, 4
    q, k, v_vert = (torch.randn(B, L, C, generator=g).bfloat16() for L in (Lq, Lk, Lk))
    v_traj = torch.randn(B, K, Lk, C, generator=g).bfloat16()
    mask = torch.ones(B, Lk, dtype=torch.bool)
    mask[0, 30:] = False
    outs = {}
    for plain in (True, False):
        monkeypatch.setattr("amm_lightning.models.sync_attention.prefers_plain_map", lambda *a, p=plain: p)
        outs[plain] = _sync_sdpa(q, k, v_vert if with_vertex_stream else None, v_traj, heads, mask, 1 << 26)
    for a, b in zip(outs[True], outs[False]):
        if a is None:
            assert b is None and not with_vertex_stream
            continue
        assert a.shape == b.shape and a.dtype == torch.bfloat16
        assert (a.float() - b.float()).abs().max() < 4e-2
