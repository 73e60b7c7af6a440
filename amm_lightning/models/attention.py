"""Shared attention pieces: MLP, multi-value SDPA with query blocking, a plain bf16 map for small ones."""

from __future__ import annotations

import functools

import torch
import torch.nn as nn
import torch.nn.functional as F


class _GeluLinear(torch.autograd.Function):
    """linear(gelu(a), w, b) that saves only the pre-activation ``a`` for backward and
    recomputes gelu there (elementwise, cheap): one (tokens x hidden) tensor less per MLP
    is kept, the largest activation of every block (4x the width)."""

    @staticmethod
    def forward(ctx, a, w, b):
        ctx.save_for_backward(a, w)
        return F.linear(F.gelu(a, approximate="tanh"), w, b)

    @staticmethod
    def backward(ctx, dy):
        a, w = ctx.saved_tensors
        dw = db = None
        dy2 = dy.reshape(-1, dy.shape[-1])  # (tokens, out)
        if ctx.needs_input_grad[1]:
            h = F.gelu(a, approximate="tanh")
            dw = dy2.t() @ h.reshape(-1, h.shape[-1])  # (out, hidden)
            del h
        if ctx.needs_input_grad[2]:
            db = dy2.sum(0)
        da = torch.ops.aten.gelu_backward(dy @ w, a, approximate="tanh") if ctx.needs_input_grad[0] else None
        return da, dw, db


class _LayerNormLinear(torch.autograd.Function):
    """linear(layer_norm(x)) that saves x and the per-token mean / rstd (not the normalised
    copy) and rebuilds the normalisation in backward: one (tokens x width) activation less
    per norm -> linear, for one elementwise pass."""

    @staticmethod
    def forward(ctx, x, g, beta, w, b, eps):
        y, mean, rstd = torch.native_layer_norm(x, x.shape[-1:], g, beta, eps)  # mean/rstd (..., 1)
        ctx.save_for_backward(x, g, beta, w, mean, rstd)
        return F.linear(y, w, b)

    @staticmethod
    def backward(ctx, dy):
        x, g, beta, w, mean, rstd = ctx.saved_tensors
        C = x.shape[-1]
        x2 = x.reshape(-1, C)
        dy2 = dy.reshape(-1, dy.shape[-1])  # (tokens, out)
        rstd = rstd.reshape(-1, 1)
        xhat = (x2 - mean.reshape(-1, 1)) * rstd  # (tokens, C)
        need = ctx.needs_input_grad
        dw = dy2.t() @ torch.addcmul(beta, xhat, g) if need[3] else None
        db = dy2.sum(0) if need[4] else None
        dln = dy2 @ w  # (tokens, C) gradient at the norm output
        dg = (dln * xhat).sum(0) if need[1] else None
        dbeta = dln.sum(0) if need[2] else None
        dx = None
        if need[0]:
            dxh = dln * g
            dx = rstd * (dxh - dxh.mean(-1, keepdim=True) - xhat * (dxh * xhat).mean(-1, keepdim=True))
            dx = dx.view_as(x)
        return dx, dg, dbeta, dw, db, None


def norm_linear(norm: nn.LayerNorm, lin: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """lin(norm(x)) with the memory-lean backward when it applies (training, fp32)."""
    if (torch.is_grad_enabled() and x.dtype == lin.weight.dtype and norm.elementwise_affine and norm.bias is not None
            and lin.bias is not None and not torch.is_autocast_enabled(x.device.type)):
        return _LayerNormLinear.apply(x, norm.weight, norm.bias, lin.weight, lin.bias, norm.eps)
    return lin(norm(x))


class MLP(nn.Module):
    def __init__(self, width: int, ratio: float = 4.0):
        super().__init__()
        hidden = int(width * ratio)
        self.fc1, self.act, self.fc2 = nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor, norm: nn.LayerNorm | None = None) -> torch.Tensor:
        """mlp(x), or mlp(norm(x)) with the norm folded into fc1's lean backward."""
        h = self.fc1(x) if norm is None else norm_linear(norm, self.fc1, x)  # (..., hidden)
        if torch.is_grad_enabled() and not torch.is_autocast_enabled(h.device.type) and h.dtype == self.fc2.weight.dtype:
            return _GeluLinear.apply(h, self.fc2.weight, self.fc2.bias)
        return self.fc2(self.act(h))


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    # (..., L, H*d) -> (..., H, L, d)
    *lead, L, C = x.shape
    return x.view(*lead, L, heads, C // heads).transpose(-3, -2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    # (..., H, L, d) -> (..., L, H*d)
    *lead, H, L, d = x.shape
    return x.transpose(-3, -2).reshape(*lead, L, H * d)


def sdpa_blocked(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None,
                 max_elems: int = 1 << 26, scale: float | None = None) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + mask) v, queries processed in blocks so that one block's
    score map has at most ``max_elems`` entries (memory O(block x keys)).

    q (B, H, Lq, d), k (B, H, Lk, d), v (B, H, Lk, dv) (dv may differ from d: several value
    streams concatenated share one attention map), mask broadcastable to (B, H, Lq, Lk)
    (bool: True = attend, or additive float) with a size-1 query dim or a full one.
    ``scale`` defaults to 1/sqrt(q.shape[-1])."""
    B, H, Lq, _ = q.shape
    Lk = k.shape[-2]
    if mask is not None and mask.dtype != torch.bool:
        mask = mask.to(q.dtype)
    per_query = max(1, B * H * Lk)
    block = max(1, max_elems // per_query)
    if block >= Lq:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)
    outs = []
    for s in range(0, Lq, block):
        m = mask
        if m is not None and m.shape[-2] != 1:
            m = m[..., s:s + block, :]
        outs.append(F.scaled_dot_product_attention(q[:, :, s:s + block], k, v, attn_mask=m, scale=scale))
    return torch.cat(outs, dim=2)


# In bf16 on a CPU with native bf16 products, a score map (B x H x Lq x Lk) of at most PLAIN_MAP_MAX_ELEMS
# entries runs as GEMMs + softmax, PLAIN_BLOCK_ELEMS entries of queries at a time. It needs no zero-padded
# q and k for a wider v (the fused CPU kernel does), and its only pass over the map is the softmax. One call,
# 8 heads of 32, bf16, fused -> plain (bench/attention_bench.py; docs/SPEED.md, sixteenth session): forward +
# backward, encoder 512 tokens x 4,096 vertices x 2 211 -> 86 ms, decoder 512 x 512 28 -> 8 ms, 4,096 x 512
# with one value stream 102 -> 56 ms; forward only 89 -> 57, 10 -> 4.4, 38 -> 26 ms. Not in fp32 (there the
# fused kernel wins at the 16-frame encoder's map: 244 against 375 ms), nor above the cap (a plain backward
# keeps the whole bf16 map, 2 bytes an entry; larger maps were not measured).
PLAIN_MAP_MAX_ELEMS = 1 << 26
PLAIN_BLOCK_ELEMS = 1 << 23


def prefers_plain_map(q: torch.Tensor, num_keys: int) -> bool:
    """True where ``plain_attention`` beats the fused kernel for q (B, H, Lq, d) over ``num_keys`` keys (see
    PLAIN_MAP_MAX_ELEMS): bf16 on a CPU that multiplies bf16 natively, a map of at most 2^26 entries."""
    if q.device.type != "cpu" or q.dtype != torch.bfloat16:
        return False
    B, H, Lq, _ = q.shape
    return B * H * Lq * num_keys <= PLAIN_MAP_MAX_ELEMS and _cpu_has_bf16()


@functools.cache
def _cpu_has_bf16() -> bool:  # asked once: prefers_plain_map runs on every attention call
    check = getattr(torch.cpu, "_is_avx512_bf16_supported", None)
    return bool(check()) if check is not None else False


def plain_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor | None,
                    scale: float) -> torch.Tensor:
    """softmax(q k^T * scale) v as two GEMMs and a softmax per block of queries (autograd keeps the map).

    q (B, H, Lq, d), k (B, H, Lk, d), v (B, H, Lk, dv) with any dv (no zero-padding of q and k, as the fused
    kernel needs), key_mask (B, Lk) True = attend or None. A query whose keys are all masked gets 0, as from
    the fused kernel (never NaN)."""
    B, H, Lq, _ = q.shape
    Lk = k.shape[2]
    q = q * scale  # scaled here, not in the map: no pass over it forward or backward
    kt = k.transpose(-1, -2)  # (B, H, d, Lk)
    bias = None
    if key_mask is not None:  # added in place (no backward pass either); finite: no inf - inf
        bias = torch.zeros(B, 1, 1, Lk, dtype=q.dtype, device=q.device)
        bias.masked_fill_(~key_mask[:, None, None, :], torch.finfo(q.dtype).min)
    rows = max(1, PLAIN_BLOCK_ELEMS // max(1, B * H * Lk))
    outs = []
    for r in range(0, Lq, rows):
        s = torch.matmul(q[:, :, r:r + rows], kt)  # (B, H, rows, Lk)
        if bias is not None:
            s.add_(bias)
        outs.append(torch.matmul(torch.softmax(s, dim=-1), v))  # (B, H, rows, dv)
    out = outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)
    if key_mask is not None:
        has_key = key_mask.any(-1)  # (B,)
        if not bool(has_key.all()):  # a sample with no key at all: 0, not the mean of its values
            out = out * has_key.to(out.dtype)[:, None, None, None]
    return out
