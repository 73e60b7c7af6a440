"""Power-Law Topology-Aware (PLTA) attention (paper Eq. hop_band and the PLTA softmax).

    out = softmax(Q K^T / sqrt(d_k) + log(Adj + eps)) V + x,   Adj = sum_l w_l Band_l

with w_l = gamma^l (fixed, default gamma = 0.5) or learnable per-band weights
(initialised to ones, paper's "learn" row). Q, K, V are linear projections of the
(layer-normed) vertex features; ``num_heads`` = 1 reproduces the paper's single-head
formula exactly (default), more heads share the same bias.

The bias of a (query, key) pair is looked up from a small per-layer table through an
integer code: code l <= L_hop for Band_l, FAR = L_hop + 1 for pairs of one sample beyond
2^L_hop hops (log eps), NEG = L_hop + 2 for pairs that must never attend (padding,
other samples in a flattened block) -> -inf. Every row keeps its diagonal (band 0),
so no softmax row is ever fully masked: padding vertices attend to themselves only,
and are never keys of real vertices.

Two implementations behind one ``PLTAPlan`` (built once per forward, shared by layers):
  * "dense": (B, N, N) code matrix, one fused SDPA call; the paper formula verbatim.
  * "sparse": queries of the flattened batch in blocks; each block attends to the union
    of its rows' <= 2^L_hop-hop neighbours only (gathered once per block, not per pair),
    so far pairs (weight eps / sum ~ 1e-9 relative) are skipped. With ``skip_far=False``
    a block attends to all slots of its samples instead, which is the exact formula
    in O(block x N) memory ("blocked").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import MLP, merge_heads, split_heads
from .hop_bands import HopBands


@dataclass
class PLTAPlan:
    mode: str  # "dense" | "sparse"
    B: int
    N: int
    l_hop: int
    dense_valid: torch.Tensor | None = None  # (B, N, N) bool, both ends real (or diagonal)
    dense_flat: torch.Tensor | None = None  # (P,) flat index b*N*N + i*N + j of every band pair
    dense_band: torch.Tensor | None = None  # (P,) long band of every pair
    blocks: list = field(default_factory=list)  # [(r0, r1, keys (U,), codes (r1-r0, U) uint8)]
    _cache: dict = field(default_factory=dict)  # bias tensors for constant tables

    def dense_bias(self, table: torch.Tensor) -> torch.Tensor:
        """(B, N, N) float bias: log(eps) far, -inf for padding pairs, table[band] on pairs."""
        cacheable = not table.requires_grad
        ck = ("dense", table.dtype, tuple(table.tolist())) if cacheable else None
        if cacheable and ck in self._cache:
            return self._cache[ck]
        B, N = self.B, self.N
        far = torch.full((B, N, N), float(table[self.far_code].detach()), dtype=table.dtype, device=table.device)
        far.masked_fill_(~self.dense_valid, float("-inf"))
        vals = table[self.dense_band]
        if cacheable:
            far.view(-1)[self.dense_flat] = vals
            out = far
        else:
            out = far.view(-1).index_put((self.dense_flat,), vals).view(B, N, N)
        if cacheable:
            self._cache[ck] = out
        return out

    def bias_from_codes(self, table: torch.Tensor, codes: torch.Tensor, key) -> torch.Tensor:
        """table[codes] without an int64 copy of ``codes``; cached when ``table`` is constant."""
        cacheable = not table.requires_grad
        ck = (key, table.dtype, tuple(table.tolist())) if cacheable else None
        if cacheable and ck in self._cache:
            return self._cache[ck]
        if table.requires_grad:
            out = table[codes.long()]
        else:
            out = torch.empty(codes.shape, dtype=table.dtype, device=codes.device)
            for c in range(table.numel()):
                out.masked_fill_(codes == c, table[c])
        if cacheable:
            self._cache[ck] = out
        return out

    @property
    def far_code(self) -> int:
        return self.l_hop + 1

    @property
    def neg_code(self) -> int:
        return self.l_hop + 2


def build_plan(hop: HopBands, vertex_mask: torch.Tensor, mode: str = "auto", block_size: int = 256,
               skip_far: bool = True, dense_max_elems: int = 1 << 25) -> PLTAPlan:
    """hop: bands over the flattened (B*N) slots; vertex_mask (B, N) bool."""
    B, N = vertex_mask.shape
    device = vertex_mask.device
    L = hop.l_hop
    FAR, NEG = L + 1, L + 2
    if mode == "auto":
        mode = "dense" if B * N * N <= dense_max_elems else "sparse"
    indptr, indices, band = hop.indptr.to(device), hop.indices.to(device), hop.band.to(device)
    vm = vertex_mask.reshape(-1)
    if mode == "dense":
        valid = vertex_mask[:, :, None] & vertex_mask[:, None, :]  # (B, N, N)
        rows = hop.rows().to(device)
        b = rows // N
        flat = rows * N + (indices - b * N)  # == b*N*N + i*N + j
        return PLTAPlan("dense", B, N, L, dense_valid=valid, dense_flat=flat, dense_band=band.long())
    if mode != "sparse":
        raise ValueError(f"unknown PLTA mode {mode!r}")
    sid = torch.arange(B, device=device).repeat_interleave(N)  # sample of each slot
    M = B * N
    blocks = []
    indptr_cpu = indptr.cpu()
    for r0 in range(0, M, block_size):
        r1 = min(M, r0 + block_size)
        p0, p1 = int(indptr_cpu[r0]), int(indptr_cpu[r1])
        cols = indices[p0:p1]
        lrow = torch.repeat_interleave(torch.arange(r1 - r0, device=device), (indptr[r0 + 1:r1 + 1] - indptr[r0:r1]))
        if skip_far:
            keys = torch.unique(cols)  # sorted union of the block's neighbourhoods
        else:
            keys = torch.arange(int(sid[r0]) * N, (int(sid[r1 - 1]) + 1) * N, device=device)
        rows_g = torch.arange(r0, r1, device=device)
        ok = (sid[rows_g][:, None] == sid[keys][None, :]) & vm[rows_g][:, None] & vm[keys][None, :]
        codes = torch.full((r1 - r0, keys.numel()), FAR, dtype=torch.uint8, device=device)
        codes.masked_fill_(~ok, NEG)
        codes[lrow, torch.searchsorted(keys, cols)] = band[p0:p1]
        blocks.append((r0, r1, keys, codes))
    return PLTAPlan("sparse", B, N, L, blocks=blocks)


class PLTAAttention(nn.Module):
    """x (B, N, C) -> x + PLTA(LN(x)). ``neighbourhood="one_ring"`` turns the layer into
    the conference DyMeshVAE's hard 1-ring-masked attention (bias 0 inside, -inf outside)."""

    def __init__(self, width: int, num_heads: int = 1, l_hop: int = 4, gamma: float = 0.5,
                 gamma_learnable: bool = False, neighbourhood: str = "plta", eps: float = 1e-9):
        super().__init__()
        self.heads, self.l_hop, self.eps, self.neighbourhood = num_heads, l_hop, eps, neighbourhood
        self.norm = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.gamma_learnable = gamma_learnable
        if gamma_learnable:
            self.band_weight = nn.Parameter(torch.ones(l_hop + 1))  # paper: initialised to ones
        else:
            self.register_buffer("band_weight", gamma ** torch.arange(l_hop + 1, dtype=torch.float32),
                                 persistent=False)

    def bias_table(self) -> torch.Tensor:
        """(L_hop + 3,) float: log(w_l + eps) for bands, log(eps) far, -inf forbidden."""
        if self.neighbourhood == "one_ring":
            inside = torch.zeros(self.l_hop + 1, device=self.band_weight.device)
            far = torch.tensor([-math.inf], device=inside.device)
        else:
            inside = torch.log(self.band_weight.clamp(min=0) + self.eps)
            far = torch.tensor([math.log(self.eps)], device=inside.device)
        return torch.cat([inside, far, torch.tensor([-math.inf], device=inside.device)])

    def attend(self, q, k, v, plan: PLTAPlan) -> torch.Tensor:
        """q, k, v (B, H, N, d) -> (B, H, N, d)."""
        table = self.bias_table().to(q.dtype)
        if plan.mode == "dense":
            bias = plan.dense_bias(table).unsqueeze(1)  # (B, 1, N, N)
            return F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        B, H, N, d = q.shape
        qf = q.transpose(0, 1).reshape(H, B * N, d)  # (H, M, d) flattened slots
        kf = k.transpose(0, 1).reshape(H, B * N, d)
        vf = v.transpose(0, 1).reshape(H, B * N, d)
        outs = []
        for bi, (r0, r1, keys, codes) in enumerate(plan.blocks):
            bias = plan.bias_from_codes(table, codes, bi)  # (b, U)
            outs.append(F.scaled_dot_product_attention(
                qf[:, r0:r1].unsqueeze(0), kf[:, keys].unsqueeze(0), vf[:, keys].unsqueeze(0),
                attn_mask=bias[None, None]).squeeze(0))  # (H, b, d)
        out = torch.cat(outs, dim=1)  # (H, M, d)
        return out.view(H, B, N, d).transpose(0, 1)

    def forward(self, x: torch.Tensor, plan: PLTAPlan) -> torch.Tensor:
        qkv = self.qkv(self.norm(x))  # (B, N, 3C)
        q, k, v = (split_heads(t, self.heads) for t in qkv.chunk(3, dim=-1))  # (B, H, N, d)
        return x + self.proj(merge_heads(self.attend(q, k, v, plan)))


class PLTABlock(nn.Module):
    """PLTA attention + residual, then a pre-norm MLP + residual."""

    def __init__(self, width: int, mlp_ratio: float = 4.0, **attn_kw):
        super().__init__()
        self.attn = PLTAAttention(width, **attn_kw)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor, plan: PLTAPlan) -> torch.Tensor:
        x = self.attn(x, plan)  # (B, N, C)
        return x + self.mlp(self.norm2(x))
