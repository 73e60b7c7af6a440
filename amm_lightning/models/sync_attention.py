"""Sync Attention (paper Eq. enc_ca_vt and the decoder): one attention MAP computed from
vertex features only, applied unchanged to the vertex stream and to every chunk's
trajectory stream. The streams' values are concatenated along the channel axis of a
single attention call (SDPA's fused kernel; on a CPU with native bf16, a small bf16 map as
plain GEMMs: models/attention.py), so the map is computed once and trajectory features
never touch it.

Shapes: vertex stream (B, L, C); trajectory stream (B, K, L, C) with K chunks.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import MLP, merge_heads, norm_linear, plain_attention, prefers_plain_map, sdpa_blocked, split_heads


def _sync_sdpa(q, k, v_vert, v_traj, heads: int, key_mask: torch.Tensor | None, max_elems: int):
    """q (B, Lq, C), k/v_vert (B, Lk, C), v_traj (B, K, Lk, C) ->
    (out_vert (B, Lq, C) or None, out_traj (B, K, Lq, C))."""
    B, K, Lk, C = v_traj.shape
    d = C // heads
    qh, kh = split_heads(q, heads), split_heads(k, heads)  # (B, H, L, d)
    vs = [v_traj.permute(0, 2, 1, 3).reshape(B, Lk, K * C)]  # (B, Lk, K*C) chunk-major channels
    if v_vert is not None:
        vs.insert(0, v_vert)
    v = torch.cat(vs, dim=-1)  # (B, Lk, (1|0 + K) * C)
    S = v.shape[-1] // C
    vh = v.view(B, Lk, S, heads, d).permute(0, 3, 1, 2, 4).reshape(B, heads, Lk, S * d)
    if prefers_plain_map(qh, Lk):  # a small bf16 map on a CPU: GEMMs + softmax beat the fused kernel
        o = plain_attention(qh, kh, vh, key_mask, 1.0 / math.sqrt(d))  # (B, H, Lq, S*d)
    else:
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, Lk) True = attend
        if S > 1:
            # the fused (flash) CPU kernel needs one head dim for q, k and v; zero-padding q and
            # k to S*d leaves q.k unchanged (scale kept at 1/sqrt(d)) and is 2-3x faster and
            # far smaller in memory than the unfused path a wider v falls back to
            qh, kh = F.pad(qh, (0, (S - 1) * d)), F.pad(kh, (0, (S - 1) * d))
        o = sdpa_blocked(qh, kh, vh, mask, max_elems, scale=1.0 / math.sqrt(d))  # (B, H, Lq, S*d)
    Lq = o.shape[2]
    o = o.view(B, heads, Lq, S, d).permute(0, 3, 2, 1, 4).reshape(B, S, Lq, C)  # (B, S, Lq, C)
    if v_vert is not None:
        return o[:, 0], o[:, 1:]
    return None, o


class SyncCrossAttention(nn.Module):
    """Encoder: queries = FPS tokens (B, n, C), keys = all vertex features (B, N, C);
    the map is applied to the vertex values and to each chunk's trajectory values.
    Residuals: the token's own vertex / trajectory features (Eq. enc_ca_vt)."""

    def __init__(self, width: int, num_heads: int = 8, mlp_ratio: float = 4.0, max_elems: int = 1 << 26):
        super().__init__()
        self.heads, self.max_elems = num_heads, max_elems
        self.norm_q, self.norm_kv, self.norm_t = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.q, self.kv, self.v_t = nn.Linear(width, width), nn.Linear(width, 2 * width), nn.Linear(width, width)
        self.proj, self.proj_t = nn.Linear(width, width), nn.Linear(width, width)
        self.norm_m, self.norm_mt = nn.LayerNorm(width), nn.LayerNorm(width)
        self.mlp, self.mlp_t = MLP(width, mlp_ratio), MLP(width, mlp_ratio)

    def forward(self, tok, vert, tok_traj, traj, key_mask):
        # tok (B, n, C), vert (B, N, C), tok_traj (B, K, n, C), traj (B, K, N, C), key_mask (B, N)
        k, v = norm_linear(self.norm_kv, self.kv, vert).chunk(2, dim=-1)
        o_v, o_t = _sync_sdpa(norm_linear(self.norm_q, self.q, tok), k, v, norm_linear(self.norm_t, self.v_t, traj),
                              self.heads, key_mask, self.max_elems)
        tok = tok + self.proj(o_v)  # (B, n, C)
        tok_traj = tok_traj + self.proj_t(o_t)  # (B, K, n, C)
        tok = tok + self.mlp(tok, self.norm_m)
        tok_traj = tok_traj + self.mlp_t(tok_traj, self.norm_mt)
        return tok, tok_traj


class SyncSelfBlock(nn.Module):
    """Decoder block: self-attention map from the vertex tokens, applied to the vertex
    tokens and to each chunk's trajectory tokens; separate MLPs per stream."""

    def __init__(self, width: int, num_heads: int = 8, mlp_ratio: float = 4.0, max_elems: int = 1 << 26):
        super().__init__()
        self.heads, self.max_elems = num_heads, max_elems
        self.norm, self.norm_t = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv, self.v_t = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.proj, self.proj_t = nn.Linear(width, width), nn.Linear(width, width)
        self.norm_m, self.norm_mt = nn.LayerNorm(width), nn.LayerNorm(width)
        self.mlp, self.mlp_t = MLP(width, mlp_ratio), MLP(width, mlp_ratio)

    def forward(self, x, t, token_mask):
        # x (B, n, C) vertex tokens, t (B, K, n, C) trajectory tokens, token_mask (B, n)
        q, k, v = norm_linear(self.norm, self.qkv, x).chunk(3, dim=-1)
        o_v, o_t = _sync_sdpa(q, k, v, norm_linear(self.norm_t, self.v_t, t), self.heads, token_mask, self.max_elems)
        x = x + self.proj(o_v)
        t = t + self.proj_t(o_t)
        x = x + self.mlp(x, self.norm_m)
        t = t + self.mlp_t(t, self.norm_mt)
        return x, t


class SyncDecodeCross(nn.Module):
    """Final cross-attention: queries = all N encoder vertex features, keys = vertex
    tokens, values = each chunk's trajectory tokens; residual = the query features
    (``residual=False``: the attention output alone)."""

    def __init__(self, width: int, num_heads: int = 8, max_elems: int = 1 << 26, residual: bool = True):
        super().__init__()
        self.heads, self.max_elems, self.residual = num_heads, max_elems, residual
        self.norm_q, self.norm_k, self.norm_t = nn.LayerNorm(width), nn.LayerNorm(width), nn.LayerNorm(width)
        self.q, self.k, self.v_t = nn.Linear(width, width), nn.Linear(width, width), nn.Linear(width, width)
        self.proj_t = nn.Linear(width, width)

    def forward(self, vert, x, t, token_mask):
        # vert (B, N, C) queries, x (B, n, C) keys, t (B, K, n, C) values -> (B, K, N, C)
        _, o_t = _sync_sdpa(norm_linear(self.norm_q, self.q, vert), norm_linear(self.norm_k, self.k, x), None,
                            norm_linear(self.norm_t, self.v_t, t), self.heads, token_mask, self.max_elems)
        o = self.proj_t(o_t)  # (B, K, N, C)
        return vert.unsqueeze(1) + o if self.residual else o
