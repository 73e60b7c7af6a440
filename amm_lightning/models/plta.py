"""Power-Law Topology-Aware (PLTA) attention (paper Eq. hop_band and the PLTA softmax).

    out = softmax(Q K^T / sqrt(d_k) + log(Adj + eps)) V + x,   Adj = sum_l w_l Band_l

with w_l = gamma^l (fixed, default gamma = 0.5) or learnable per-band weights
(initialised to ones, paper's "learn" row). Q, K, V are linear projections of the
(layer-normed) vertex features; ``num_heads`` = 1 reproduces the paper's single-head
formula exactly (default), more heads share the same bias.

The bias of a (query, key) pair is looked up from a small per-layer table through an
integer code: code l <= L_hop for Band_l, FAR = L_hop + 1 for pairs of one sample beyond
2^L_hop hops (log eps), NEG = L_hop + 2 for pairs that must never attend (padding,
other samples) -> -inf. Every row keeps its diagonal (band 0), so no softmax row is
ever fully masked: padding vertices attend to themselves only, and are never keys of
real vertices.

Two implementations behind one ``PLTAPlan`` (built once per forward, shared by layers):
  * "dense": (B, N, N) code matrix, one fused SDPA call; the paper formula verbatim.
  * "sparse": per sample, vertices are grouped into compact clusters (greedy balls of
    nearest unassigned vertices, seeds in reverse Cuthill-McKee order) and packed into
    query blocks of <= ``block_size`` rows; a block attends to the union of its rows'
    <= 2^L_hop-hop neighbourhoods only (far pairs have weight eps / sum ~ 1e-9 relative).
    Compact blocks keep that union small (~1.5x one neighbourhood instead of a stripe
    of the mesh). Rows that only have themselves (padding, isolated vertices) are not
    attended at all: their output is their own value. Forward and backward are one
    autograd Function that recomputes each block's scores in backward (flash-style),
    so memory is O(M x d) instead of O(pairs). With ``skip_far=False`` a block attends
    to all real vertices of its sample: the exact formula in O(block x N) memory.
The per-sample part of a sparse plan (``SamplePlan``) depends only on the topology and
is cached by the model (see ``DyMeshVAEFlex``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee

from .attention import MLP, merge_heads, norm_linear, split_heads
from .hop_bands import HopBands


# ------------------------------------------------------------------ per-sample layout
@dataclass
class SamplePlan:
    """Sparse layout of one sample's n slots (local indices 0..n-1)."""

    n: int
    order: torch.Tensor  # (n_c,) long, local slot of each attention position (clustered rows)
    self_rows: torch.Tensor  # (n - n_c,) long, local slots that only attend to themselves
    blocks: list  # [(r0, r1, keys (U,) long positions in [0, n_c), codes (r1-r0, U) uint8)]
    work: int  # sum of block rows x keys (score entries per head)
    _bias: dict = field(default_factory=dict)  # constant-table bias per block

    @property
    def nbytes(self) -> int:
        b = self.order.numel() * 8 + self.self_rows.numel() * 8
        # codes (uint8) + room for one cached float32 bias per code
        b += sum(k.numel() * 8 + c.numel() * 5 for _, _, k, c in self.blocks)
        return b

    def block_bias(self, i: int, table: torch.Tensor, key: tuple | None) -> torch.Tensor:
        """table[codes] of block i (b, U); cached under ``key`` (``table_key``: None for a
        table that needs a gradient)."""
        codes = self.blocks[i][3]
        if key is None:
            return table[codes.to(table.device).long()]
        cached = self._bias.get(key)
        if cached is None:
            if len(self._bias) >= 4:  # one entry per distinct table (per layer at most)
                self._bias.clear()
            cached = self._bias[key] = [None] * len(self.blocks)
        if cached[i] is None:
            cached[i] = table[codes.to(table.device).long()]
        return cached[i]


def table_key(table: torch.Tensor) -> tuple | None:
    """Cache key of a constant bias table (values, dtype, device), None if it needs a
    gradient. Computed once per kernel call: ``tolist`` is a device sync on GPU."""
    return None if table.requires_grad else (table.dtype, table.device, tuple(table.tolist()))


def _csr_gather(indptr: np.ndarray, rows: np.ndarray):
    """Concatenated CSR ranges of ``rows``: (positions into indices, local row id)."""
    starts, ends = indptr[rows], indptr[rows + 1]
    cnt = ends - starts
    tot = int(cnt.sum())
    pos = np.repeat(starts - (np.cumsum(cnt) - cnt), cnt) + np.arange(tot)
    return pos, np.repeat(np.arange(rows.size), cnt)


def build_sample_plan(hop: HopBands, valid: np.ndarray | None = None, block_size: int = 128,
                      skip_far: bool = True) -> SamplePlan:
    """hop: bands of ONE sample (n nodes, local indices); valid (n,) bool (None = all)."""
    n = hop.num_nodes
    L = hop.l_hop
    FAR = L + 1
    indptr = hop.indptr.cpu().numpy()
    indices = hop.indices.cpu().numpy()
    band = hop.band.cpu().numpy()
    dist = hop.dist.cpu().numpy() if hop.dist is not None else band  # band order if no exact distance
    rowlen = np.diff(indptr)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    # rows attending to themselves only: padding always; isolated real vertices when far
    # pairs are skipped (their other keys would all be FAR)
    self_only = ~valid | ((rowlen <= 1) if skip_far else False)
    # seeds in RCM order of the 1-ring graph, so successive clusters grow along a front
    rows_all = np.repeat(np.arange(n), rowlen)
    ring = dist <= 1
    A1 = csr_matrix((np.ones(int(ring.sum()), np.int8), (rows_all[ring], indices[ring])), shape=(n, n))
    seeds = reverse_cuthill_mckee(A1, symmetric_mode=True).astype(np.int64)
    assigned = self_only.copy()
    clusters = []
    for s in seeds:
        if assigned[s]:
            continue
        nb = indices[indptr[s]:indptr[s + 1]]  # includes s (distance 0)
        free = ~assigned[nb]
        cand, d = nb[free], dist[indptr[s]:indptr[s + 1]][free]
        take = cand[np.argsort(d, kind="stable")[:block_size]]  # nearest unassigned first
        assigned[take] = True
        clusters.append(take)
    # pack consecutive clusters (small components, fragments) into blocks of <= block_size rows
    groups, cur, size = [], [], 0
    for c in clusters:
        if size and size + c.size > block_size:
            groups.append(np.concatenate(cur))
            cur, size = [], 0
        cur.append(c)
        size += c.size
    if cur:
        groups.append(np.concatenate(cur))
    order = np.concatenate(groups) if groups else np.zeros(0, np.int64)
    n_c = order.size
    pos_of = np.full(n, -1, np.int64)
    pos_of[order] = np.arange(n_c)
    blocks, work, r0 = [], 0, 0
    for g in groups:
        r1 = r0 + g.size
        p, lrow = _csr_gather(indptr, g)
        cols = pos_of[indices[p]]
        ok = cols >= 0  # neighbours that are attention rows (skip padding when skip_far=False)
        cols, lrow, bnd = cols[ok], lrow[ok], band[p][ok]
        keys = np.unique(cols) if skip_far else np.arange(n_c)
        codes = np.full((g.size, keys.size), FAR, np.uint8)
        codes[lrow, np.searchsorted(keys, cols)] = bnd
        blocks.append((r0, r1, torch.from_numpy(keys), torch.from_numpy(codes)))
        work += g.size * keys.size
        r0 = r1
    self_rows = np.flatnonzero(self_only)
    return SamplePlan(n, torch.from_numpy(order), torch.from_numpy(self_rows), blocks, work)


def split_hop(hop: HopBands, B: int, N: int) -> list[HopBands]:
    """Batch bands over B*N flattened slots -> B per-sample bands (local indices)."""
    out = []
    for b in range(B):
        p0, p1 = int(hop.indptr[b * N]), int(hop.indptr[(b + 1) * N])
        d = None if hop.dist is None else hop.dist[p0:p1]
        out.append(HopBands(hop.indptr[b * N:(b + 1) * N + 1] - p0, hop.indices[p0:p1] - b * N,
                            hop.band[p0:p1], N, hop.l_hop, d))
    return out


def concat_hops(hops: list[HopBands], N: int) -> HopBands:
    """Per-sample bands (n_b <= N nodes each) -> bands of the flattened (B*N) padded batch;
    padding slots get themselves only (band 0)."""
    ptrs, idx, bands, dists, off = [torch.zeros(1, dtype=torch.long)], [], [], [], 0
    L = hops[0].l_hop
    for b, h in enumerate(hops):
        pad = N - h.num_nodes
        counts = torch.cat([h.indptr[1:] - h.indptr[:-1], torch.ones(pad, dtype=torch.long)])
        ptrs.append(off + counts.cumsum(0))
        off += int(counts.sum())
        idx += [h.indices + b * N, torch.arange(h.num_nodes, N) + b * N]
        bands += [h.band, torch.zeros(pad, dtype=torch.uint8)]
        dists += [h.dist if h.dist is not None else h.band, torch.zeros(pad, dtype=torch.uint8)]
    return HopBands(torch.cat(ptrs), torch.cat(idx), torch.cat(bands), len(hops) * N, L, torch.cat(dists))


# ------------------------------------------------------------------ batch plan
@dataclass
class PLTAPlan:
    mode: str  # "dense" | "sparse"
    B: int
    N: int
    l_hop: int
    dense_valid: torch.Tensor | None = None  # (B, N, N) bool, both ends real (or diagonal)
    dense_flat: torch.Tensor | None = None  # (P,) flat index b*N*N + i*N + j of every band pair
    dense_band: torch.Tensor | None = None  # (P,) long band of every pair
    # sparse: attention position p holds flattened slot perm[p]; positions >= self_start
    # attend to themselves only
    perm: torch.Tensor | None = None  # (M,) long
    inv_perm: torch.Tensor | None = None  # (M,) long
    self_start: int = 0
    blocks: list = field(default_factory=list)  # [(r0, r1, keys (U,) positions, SamplePlan, i)]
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
            self._cache[ck] = out
        else:
            out = far.view(-1).index_put((self.dense_flat,), vals).view(B, N, N)
        return out

    @property
    def far_code(self) -> int:
        return self.l_hop + 1

    @property
    def neg_code(self) -> int:
        return self.l_hop + 2

    @property
    def work(self) -> int:
        """Score entries per head: sparse sum of block x keys, dense B N^2."""
        if self.mode == "dense":
            return self.B * self.N * self.N
        return sum((r1 - r0) * k.numel() for r0, r1, k, _, _ in self.blocks)


def assemble_sparse(splans: list[SamplePlan], B: int, N: int, l_hop: int, device=None) -> PLTAPlan:
    """Per-sample plans (sample b owns slots b*N .. b*N + splans[b].n - 1) -> batch plan."""
    perm, self_parts, blocks, pos = [], [], [], 0
    for b, spl in enumerate(splans):
        perm.append(spl.order + b * N)
        for i, (r0, r1, keys, _) in enumerate(spl.blocks):
            blocks.append((pos + r0, pos + r1, keys + pos, spl, i))
        pos += spl.order.numel()
        self_parts += [spl.self_rows + b * N, torch.arange(spl.n, N) + b * N]
    perm = torch.cat(perm + self_parts)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.numel())
    if device is not None:
        perm, inv = perm.to(device), inv.to(device)
        blocks = [(r0, r1, k.to(device), s, i) for r0, r1, k, s, i in blocks]
    return PLTAPlan("sparse", B, N, l_hop, perm=perm, inv_perm=inv, self_start=pos, blocks=blocks)


def build_dense_plan(hop: HopBands, vertex_mask: torch.Tensor) -> PLTAPlan:
    B, N = vertex_mask.shape
    device = vertex_mask.device
    valid = vertex_mask[:, :, None] & vertex_mask[:, None, :]  # (B, N, N)
    rows = hop.rows().to(device)
    b = rows // N
    flat = rows * N + (hop.indices.to(device) - b * N)  # == b*N*N + i*N + j
    return PLTAPlan("dense", B, N, hop.l_hop, dense_valid=valid, dense_flat=flat, dense_band=hop.band.to(device).long())


def select_plan(vertex_mask: torch.Tensor, l_hop: int, mode: str, skip_far: bool, dense_max_elems: int,
                sample_plans, batch_hop, dense_work_ratio: float = 0.6, dense_cheap: bool = True) -> PLTAPlan:
    """The mode policy, shared by ``build_plan`` and the model's cached path.
    ``sample_plans()`` -> per-sample SamplePlans, ``batch_hop()`` -> bands of the flattened
    batch; each is only called when needed. "auto": sparse unless the dense (B, N, N) bias
    fits ``dense_max_elems`` and sparse score work exceeds ``dense_work_ratio`` of dense
    (or far pairs are not skipped); ``dense_cheap=False`` (batch_hop would have to run a
    BFS again) keeps "auto" sparse."""
    B, N = vertex_mask.shape
    if mode not in ("auto", "dense", "sparse"):
        raise ValueError(f"unknown PLTA mode {mode!r}")
    dense_ok = mode == "auto" and dense_cheap and B * N * N <= dense_max_elems
    if mode == "dense" or (dense_ok and not skip_far):
        return build_dense_plan(batch_hop(), vertex_mask)
    plan = assemble_sparse(sample_plans(), B, N, l_hop, vertex_mask.device)
    if dense_ok and plan.work > dense_work_ratio * B * N * N:
        return build_dense_plan(batch_hop(), vertex_mask)
    return plan


def build_plan(hop: HopBands, vertex_mask: torch.Tensor, mode: str = "auto", block_size: int = 128,
               skip_far: bool = True, dense_max_elems: int = 1 << 25, dense_work_ratio: float = 0.6) -> PLTAPlan:
    """hop: bands over the flattened (B*N) slots; vertex_mask (B, N) bool (see select_plan)."""
    B, N = vertex_mask.shape

    def sample_plans():
        vm = vertex_mask.cpu().numpy()
        return [build_sample_plan(h, vm[b], block_size, skip_far) for b, h in enumerate(split_hop(hop.to("cpu"), B, N))]

    return select_plan(vertex_mask, hop.l_hop, mode, skip_far, dense_max_elems, sample_plans, lambda: hop,
                       dense_work_ratio)


# ------------------------------------------------------------------ block-sparse kernel
class _BlockSparseAttention(torch.autograd.Function):
    """q, k, v (H, M, d) in plan order -> (H, M, d). Scores are recomputed per block in
    backward (nothing of size pairs is kept)."""

    @staticmethod
    def forward(ctx, q, k, v, table, plan: PLTAPlan):
        out = torch.empty_like(v)
        tkey = table_key(table)
        for r0, r1, keys, spl, i in plan.blocks:
            bias = spl.block_bias(i, table, tkey).to(q.dtype)  # (b, U)
            out[:, r0:r1] = F.scaled_dot_product_attention(
                q[None, :, r0:r1], k[None][:, :, keys], v[None][:, :, keys], attn_mask=bias[None, None])[0]
        out[:, plan.self_start:] = v[:, plan.self_start:]  # softmax over the row's only key
        ctx.save_for_backward(q, k, v, out, table)
        ctx.plan = plan
        return out

    @staticmethod
    def backward(ctx, dout):
        q, k, v, out, table = ctx.saved_tensors
        plan = ctx.plan
        scale = 1.0 / math.sqrt(q.shape[-1])
        dout = dout.contiguous()
        dq, dk, dv = torch.zeros_like(q), torch.zeros_like(k), torch.zeros_like(v)
        gtab = torch.zeros_like(table) if ctx.needs_input_grad[3] else None
        delta = (dout * out).sum(-1, keepdim=True)  # (H, M, 1) rowsum(dO * O)
        tab = table.detach()
        tkey = table_key(tab)
        for r0, r1, keys, spl, i in plan.blocks:
            bias = spl.block_bias(i, tab, tkey).to(q.dtype)  # (b, U)
            qb, dob = q[:, r0:r1], dout[:, r0:r1]  # (H, b, d)
            kb, vb = k[:, keys], v[:, keys]  # (H, U, d)
            s = torch.baddbmm(bias.expand(q.shape[0], -1, -1), qb, kb.transpose(1, 2), alpha=scale)
            p = torch.softmax(s, dim=-1)  # (H, b, U)
            dv.index_add_(1, keys, torch.bmm(p.transpose(1, 2), dob))
            ds = p * (torch.bmm(dob, vb.transpose(1, 2)) - delta[:, r0:r1])  # dL/ds
            dq[:, r0:r1] = torch.bmm(ds, kb) * scale
            dk.index_add_(1, keys, torch.bmm(ds.transpose(1, 2), qb) * scale)
            if gtab is not None:  # bias shared by heads: dL/dtable[c] = sum of ds over pairs with code c
                gtab.index_add_(0, spl.blocks[i][3].to(q.device).long().reshape(-1),
                                ds.sum(0).reshape(-1).to(gtab.dtype))
        dv[:, plan.self_start:] += dout[:, plan.self_start:]
        return dq, dk, dv, gtab, None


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

    def attend(self, qkv: torch.Tensor, plan: PLTAPlan) -> torch.Tensor:
        """qkv (B, N, 3C) -> attention output (B, N, C)."""
        B, N, C3 = qkv.shape
        C, H = C3 // 3, self.heads
        table = self.bias_table()
        if plan.mode == "dense":
            q, k, v = (split_heads(t, H) for t in qkv.chunk(3, dim=-1))  # (B, H, N, d)
            bias = plan.dense_bias(table.to(q.dtype)).unsqueeze(1)  # (B, 1, N, N)
            return merge_heads(F.scaled_dot_product_attention(q, k, v, attn_mask=bias))
        # one gather into plan order for q, k and v together, heads first: (3, H, M, d)
        x = qkv.reshape(B * N, 3, H, C // H)[plan.perm].permute(1, 2, 0, 3)
        with torch.autocast(qkv.device.type, enabled=False):
            o = _BlockSparseAttention.apply(x[0].contiguous(), x[1].contiguous(), x[2].contiguous(),
                                            table.to(torch.promote_types(x.dtype, torch.float32)), plan)  # (H, M, d)
        return o.permute(1, 0, 2).reshape(B * N, C)[plan.inv_perm].view(B, N, C)

    def forward(self, x: torch.Tensor, plan: PLTAPlan) -> torch.Tensor:
        return x + self.proj(self.attend(norm_linear(self.norm, self.qkv, x), plan))


class PLTABlock(nn.Module):
    """PLTA attention + residual, then a pre-norm MLP + residual."""

    def __init__(self, width: int, mlp_ratio: float = 4.0, **attn_kw):
        super().__init__()
        self.attn = PLTAAttention(width, **attn_kw)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor, plan: PLTAPlan) -> torch.Tensor:
        x = self.attn(x, plan)  # (B, N, C)
        return x + self.mlp(x, self.norm2)
