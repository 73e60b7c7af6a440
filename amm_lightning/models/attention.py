"""Shared attention pieces: MLP, multi-value SDPA with query blocking."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class MLP(nn.Module):
    def __init__(self, width: int, ratio: float = 4.0):
        super().__init__()
        hidden = int(width * ratio)
        self.fc1, self.act, self.fc2 = nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    # (..., L, H*d) -> (..., H, L, d)
    *lead, L, C = x.shape
    return x.view(*lead, L, heads, C // heads).transpose(-3, -2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    # (..., H, L, d) -> (..., L, H*d)
    *lead, H, L, d = x.shape
    return x.transpose(-3, -2).reshape(*lead, L, H * d)


def sdpa_blocked(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None,
                 max_elems: int = 1 << 26) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + mask) v, queries processed in blocks so that one block's
    score map has at most ``max_elems`` entries (memory O(block x keys)).

    q (B, H, Lq, d), k (B, H, Lk, d), v (B, H, Lk, dv) (dv may differ from d: several value
    streams concatenated share one attention map), mask broadcastable to (B, H, Lq, Lk)
    (bool: True = attend, or additive float) with a size-1 query dim or a full one."""
    B, H, Lq, _ = q.shape
    Lk = k.shape[-2]
    if mask is not None and mask.dtype != torch.bool:
        mask = mask.to(q.dtype)
    per_query = max(1, B * H * Lk)
    block = max(1, max_elems // per_query)
    if block >= Lq:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    outs = []
    for s in range(0, Lq, block):
        m = mask
        if m is not None and m.shape[-2] != 1:
            m = m[..., s:s + block, :]
        outs.append(F.scaled_dot_product_attention(q[:, :, s:s + block], k, v, attn_mask=m))
    return torch.cat(outs, dim=2)
