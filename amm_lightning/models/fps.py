"""Batched farthest point sampling on features with a validity mask.

Deterministic start: the valid vertex with the largest feature norm (first such index
on ties), so a sample alone and inside a padded batch picks the same points. Padding is
never selected: its distance is -inf, and a sample that runs out of requested tokens
(fewer valid vertices than the batch's n) repeats its first pick with token_mask False.
"""

from __future__ import annotations

import torch


def num_tokens(num_valid: torch.Tensor, ratio: float = 0.125, count: int | None = None,
               min_tokens: int = 0) -> torch.Tensor:
    """Tokens per sample (B,) long, always in [1, N_valid] (>= 1 for an empty sample).

    The paper gives both rules: "1/8 of N" (ratio) and "a fixed number independent of N"
    (count). ratio mode: min(N_valid, max(min_tokens, round(ratio * N_valid))); the floor
    keeps small meshes from collapsing to a handful of tokens (round(N/8) is one token at
    N = 8). count mode: min(count, N_valid)."""
    nv = num_valid.long().clamp(min=1)
    if count is not None:
        return nv.clamp(max=int(count))
    n = torch.round(num_valid.double() * ratio).long().clamp(min=int(min_tokens))
    return n.clamp(min=1).minimum(nv)


FPS_MATRIX_MAX = 1 << 26  # Gram-matrix entries (256 MiB fp32: N = 8192 at B = 1) for the one-GEMM path


@torch.no_grad()
def farthest_point_sampling(feat: torch.Tensor, mask: torch.Tensor, ratio: float = 0.125,
                            count: int | None = None, min_tokens: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """feat (B, N, C), mask (B, N) bool -> idx (B, n) long, token_mask (B, n) bool."""
    B, N, C = feat.shape
    x = feat.detach().float()
    k_b = num_tokens(mask.sum(1), ratio, count, min_tokens)  # (B,)
    n = int(k_b.max())
    neg = torch.tensor(-float("inf"), device=x.device)
    norms = torch.where(mask, x.square().sum(-1), neg)
    cur = norms.argmax(dim=1)  # (B,) start
    idx = torch.empty(B, n, dtype=torch.long, device=x.device)
    dist = torch.where(mask, torch.full_like(norms, float("inf")), neg)  # (B, N)
    ar = torch.arange(B, device=x.device)
    sq = x.square().sum(-1)  # (B, N)
    # |x - c|^2 = |x|^2 + |c|^2 - 2 x.c. Small batches: every x.c at once with one GEMM
    # (B, N, N), then each step reads one row; else one batched GEMV per step (each step
    # then streams all of x: memory-bound, ~4x slower at N = 4096)
    gram = torch.bmm(x, x.transpose(1, 2)) if B * N * N <= FPS_MATRIX_MAX else None  # (B, N, N)
    for s in range(n):
        idx[:, s] = cur
        if gram is not None:
            dot = gram[ar, cur]  # (B, N)
        else:
            dot = torch.bmm(x, x[ar, cur][:, :, None]).squeeze(-1)  # (B, N)
        d = sq + sq[ar, cur, None] - 2.0 * dot
        dist = torch.minimum(dist, d)  # padding stays -inf
        cur = dist.argmax(dim=1)
    token_mask = torch.arange(n, device=x.device)[None, :] < k_b[:, None]
    idx = torch.where(token_mask, idx, idx[:, :1])  # filler -> first pick (a valid vertex)
    return idx, token_mask
