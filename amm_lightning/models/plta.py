"""Power-Law Topology-Aware (PLTA) attention (paper Eq. hop_band and the PLTA softmax).

    out = softmax(Q K^T / sqrt(d_k) + log(Adj + eps)) V + x,   Adj = sum_l w_l Band_l

with w_l = gamma^l (fixed, default gamma = 0.5) or learnable per-band weights
(initialised to ones, paper's "learn" row). Q, K, V are linear projections of the
(layer-normed) vertex features; ``num_heads`` = 1 reproduces the paper's single-head
formula exactly (default), more heads share the same bias.

The bias of a (query, key) pair is looked up from a small per-layer table through an
integer band code (topology.py): code l <= L_hop for Band_l, FAR = L_hop + 1 for pairs of
one sample beyond 2^L_hop hops (log eps), -inf for pairs that must never attend (padding,
other samples). Every row keeps its diagonal (band 0), so no softmax row is ever fully
masked: padding vertices attend to themselves only, and are never keys of real vertices.

This file holds the kernels; the ``TopologyPlan`` they run on (built once per batch,
shared by the layers) comes from topology.py:
  * "dense": (B, N, N) bias, one fused SDPA call; the paper formula verbatim.
  * "flex": the same pairs as (B, N, N) uint8 codes through FlexAttention (score_mod looks
    up the band weight, a block mask skips empty tiles): opt-in, meant for CUDA.
  * "sparse": clustered query blocks, each attending to its rows' neighbourhoods only.
    Rows that only have themselves (padding, isolated vertices) are not attended at all:
    their output is their own value. Blocks of similar key counts are padded into a few
    groups and run as batched GEMMs; forward and backward are one autograd Function that
    recomputes the scores in backward from the saved log-sum-exp, so memory is O(M x d)
    plus one group's scores instead of O(pairs).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .buffers import to_default_device
from .attention import MLP, merge_heads, norm_linear, split_heads
from .topology import TopologyPlan


# ------------------------------------------------------------------ block-sparse kernel
def table_key(table: torch.Tensor) -> tuple | None:
    """Cache key of a constant bias table (values, dtype, device), None if it needs a
    gradient. Computed once per kernel call: ``tolist`` is a device sync on GPU."""
    return None if table.requires_grad else (table.dtype, table.device, tuple(table.tolist()))


class _GroupedSparseAttention(torch.autograd.Function):
    """q, k, v (H, M, d) in plan order -> (H, M, d).

    The plan's blocks, in groups padded to one (G, R, U) shape (plan.block_groups: blocks of
    similar key counts together), run as batched GEMMs: S = Q K^T / sqrt(d) + bias, P =
    exp(S - lse), O = P V. Backward recomputes S from the saved log-sum-exp (no softmax
    pass, nothing of size pairs is kept between passes: memory O(M x d) + one group's
    scores). One code path for every device, dtype and for learnable band weights. On an
    idle 2-core CPU it is about as fast as one SDPA call per block (per layer fwd + bwd,
    width 256: 0.25-0.27 s vs 0.26 s at N = 4,096 x 2; 0.48-0.49 s vs 0.45 s for the
    8,160-vertex dragon) and 2-3x faster when the cores are shared (fewer, larger ops); ATen's fused CPU flash
    kernel was slower (its backward at d = 256) and gives no bias gradient. Groups of
    <= 4 blocks (max_blocks) keep the key padding small. Softmax statistics are fp32 for
    half-precision inputs."""

    @staticmethod
    def forward(ctx, q, k, v, table, plan: TopologyPlan, max_blocks: int = 4):
        H, M, d = q.shape
        scale = 1.0 / math.sqrt(d)
        groups = plan.block_groups(max_blocks)
        key = table_key(table)
        biases = plan.cached(None if key is None else ("group_bias", max_blocks) + key,
                             lambda: [table[g.codes.long()] for g in groups])  # (G, R, U) each
        out = torch.empty_like(v)
        lses = []
        for g, bias in zip(groups, biases):
            G, R = g.rows.shape
            s = _scores(_gather(q, g.rows), _gather(k, g.keys), bias, scale)  # (G*H, R, U), fp32 for half inputs
            lse = torch.logsumexp(s, dim=-1, keepdim=True)  # (G*H, R, 1)
            p = s.sub_(lse).exp_().to(v.dtype)
            vg = _gather(v, g.keys)  # (G*H, U, d)
            o = torch.bmm(p, vg).view(G, H, R, d).transpose(0, 1).reshape(H, G * R, d)
            out[:, g.real_rows] = o[:, g.real]
            lses.append(lse)
        out[:, plan.self_start:] = v[:, plan.self_start:]  # softmax over the row's only key
        ctx.save_for_backward(q, k, v, out, table, *lses)
        ctx.plan, ctx.biases, ctx.max_blocks = plan, biases, max_blocks
        return out

    @staticmethod
    def backward(ctx, dout):
        q, k, v, out, table, *lses = ctx.saved_tensors
        plan = ctx.plan
        H, M, d = q.shape
        scale = 1.0 / math.sqrt(d)
        dout = dout.contiguous()
        dq, dk, dv = torch.zeros_like(q), torch.zeros_like(k), torch.zeros_like(v)
        acc = _acc_dtype(q.dtype)
        gtab = torch.zeros(table.shape, dtype=acc, device=table.device) if ctx.needs_input_grad[3] else None
        for g, bias, lse in zip(plan.block_groups(ctx.max_blocks), ctx.biases, lses):
            G, R = g.rows.shape
            U = g.keys.shape[1]
            qg, kg, vg = _gather(q, g.rows), _gather(k, g.keys), _gather(v, g.keys)  # (G*H, R | U, d)
            p = _scores(qg, kg, bias.detach(), scale).sub_(lse).exp_()  # (G*H, R, U) in acc
            do = _gather(dout, g.rows) * g.row_mask.repeat_interleave(H, 0)[:, :, None].to(dout.dtype)  # pad rows: 0
            delta = (do.to(acc) * _gather(out, g.rows).to(acc)).sum(-1, keepdim=True)  # rowsum(dO * O)
            dv_g = torch.bmm(p.to(do.dtype).transpose(1, 2), do)  # (G*H, U, d)
            ds = p.mul_(torch.bmm(do, vg.transpose(1, 2)).to(acc).sub_(delta))  # dL/dS (G*H, R, U)
            if gtab is not None:  # bias shared by heads: dL/dtable[c] = sum of dS over pairs with code c
                gtab.index_add_(0, g.codes.reshape(-1).long().to(ds.device),
                                ds.view(G, H, R, U).sum(1).reshape(-1))
            ds = ds.to(q.dtype)
            dq_g = (torch.bmm(ds, kg) * scale).view(G, H, R, d).transpose(0, 1).reshape(H, G * R, d)
            dq[:, g.real_rows] = dq_g[:, g.real]
            keys = g.keys.reshape(-1)  # padded keys have P = 0: zero gradient
            dk.index_add_(1, keys, (torch.bmm(ds.transpose(1, 2), qg) * scale).view(G, H, U, d).transpose(0, 1)
                          .reshape(H, G * U, d))
            dv.index_add_(1, keys, dv_g.view(G, H, U, d).transpose(0, 1).reshape(H, G * U, d))
        dv[:, plan.self_start:] += dout[:, plan.self_start:]
        return dq, dk, dv, None if gtab is None else gtab.to(table.dtype), None, None


class _PermuteRows(torch.autograd.Function):
    """x[perm] for a permutation: the backward is the gather by the inverse permutation, not the
    accumulating scatter that indexing's backward is (which must allow repeated indices)."""

    @staticmethod
    def forward(ctx, x, perm, inv_perm):
        ctx.save_for_backward(inv_perm)
        return x[perm]

    @staticmethod
    def backward(ctx, grad):
        (inv_perm,) = ctx.saved_tensors
        return grad[inv_perm], None, None


def permute_rows(x: torch.Tensor, perm: torch.Tensor, inv_perm: torch.Tensor) -> torch.Tensor:
    """x (M, ...) -> x[perm]; ``inv_perm`` is perm's inverse (inv_perm[perm] = arange(M))."""
    return _PermuteRows.apply(x, perm, inv_perm)


def _gather(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t (H, M, d), idx (G, L) positions -> (G*H, L, d), group-major (the bmm batch)."""
    G, L = idx.shape
    return t[:, idx].transpose(0, 1).reshape(G * t.shape[0], L, t.shape[-1])


def _scores(qg: torch.Tensor, kg: torch.Tensor, bias: torch.Tensor, scale: float) -> torch.Tensor:
    """(G*H, R, U) scores Q K^T * scale + bias of one block group (qg (G*H, R, d), kg
    (G*H, U, d), bias (G, R, U) shared by the heads), in _acc_dtype."""
    G, R, U = bias.shape
    H = qg.shape[0] // G
    b = bias.unsqueeze(1).expand(G, H, R, U).reshape(G * H, R, U)  # a view when H = 1
    acc = _acc_dtype(qg.dtype)
    if qg.dtype == acc:
        return torch.baddbmm(b.to(acc), qg, kg.transpose(1, 2), alpha=scale)
    return torch.bmm(qg, kg.transpose(1, 2)).to(acc).mul_(scale).add_(b.to(acc))


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    """Softmax statistics dtype: fp32 for half types, else the input's (fp32, fp64)."""
    return torch.promote_types(dtype, torch.float32)


def sparse_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, table: torch.Tensor,
                     plan: TopologyPlan, max_blocks: int = 4) -> torch.Tensor:
    """q, k, v (H, M, d) in plan order -> (H, M, d), table (L_hop + 3,) (gradient if it needs one)."""
    return _GroupedSparseAttention.apply(q, k, v, table, plan, max_blocks)


# ------------------------------------------------------------------ dense kernel
def dense_sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor,
               splits: int | None = None) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + bias) v: q, k, v (B, H, N, d), bias (B, 1, N, N) float.

    One fused SDPA call. Its CPU backward works one (batch, head) item per thread, and with
    fewer items than threads (B = 1 and PLTA's single head) it was measured 5-7x slower per
    score entry (N = 8192: 25 s vs 3.7 s). Query rows are independent, so they are cut into
    ``splits`` groups that become extra batch items (k, v and the bias rows broadcast, exact);
    None = just enough groups for the CPU threads, 1 on other devices."""
    B, H, N, d = q.shape
    if splits is None:
        splits = -(-torch.get_num_threads() // (B * H)) if q.device.type == "cpu" else 1
    splits = max(1, min(int(splits), N))
    if splits == 1:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
    L = N // splits
    n0 = L * splits  # rows n0.. (fewer than ``splits``) go in a call of their own

    def grouped(t, rows):  # (B, h, n0, c) -> (B * splits, h, L, c)
        return t[:, :, :n0].reshape(B, t.shape[1], splits, L, rows).transpose(1, 2).reshape(
            B * splits, t.shape[1], L, rows)

    def shared(t):  # (B, H, N, d) -> (B * splits, H, N, d), the same keys for every group
        return t.unsqueeze(1).expand(B, splits, *t.shape[1:]).reshape(B * splits, *t.shape[1:])

    o = F.scaled_dot_product_attention(grouped(q, d), shared(k), shared(v), attn_mask=grouped(bias, N))
    o = o.reshape(B, splits, H, L, v.shape[-1]).transpose(1, 2).reshape(B, H, n0, v.shape[-1])
    if n0 < N:
        o = torch.cat([o, F.scaled_dot_product_attention(q[:, :, n0:], k, v, attn_mask=bias[:, :, n0:])], dim=2)
    return o


# ------------------------------------------------------------------ FlexAttention kernel
_COMPILED_FLEX = None


def _compiled_flex_attention():
    """torch.compile(flex_attention), built on first use (eager FlexAttention materialises
    every score; compiling needs Triton on CUDA, a C++ compiler on CPU). Default dynamic
    handling: ``dynamic=True`` from the start hit an Inductor C++ codegen error on CPU
    (torch 2.13); automatic dynamic shapes take over after the first new vertex count."""
    global _COMPILED_FLEX
    if _COMPILED_FLEX is None:
        from torch.nn.attention.flex_attention import flex_attention

        _COMPILED_FLEX = torch.compile(flex_attention)
    return _COMPILED_FLEX


def flex_plta(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, table: torch.Tensor,
              plan: TopologyPlan) -> torch.Tensor:
    """The PLTA formula through FlexAttention (``plta_impl="flex"``, meant for CUDA):
    q, k, v (B, H, N, d) -> (B, H, N, d). A score_mod adds table[code] of each pair from the
    plan's (B, N, N) uint8 codes; the block mask skips 128 x 128 tiles with no band pair (far
    pairs too when the plan skips them, as the sparse kernel does) and pairs with a padding
    end. Tested against the dense formula: compiled forward on CPU (FlexAttention has no CPU
    backward), forward + backward on CUDA (``gpu`` tests); not timed on a GPU yet."""
    from torch.nn.attention.flex_attention import create_block_mask

    if q.device.type == "cpu" and torch.is_grad_enabled() and (q.requires_grad or table.requires_grad):
        raise NotImplementedError("plta_impl='flex' has no backward on CPU (FlexAttention trains on CUDA only); "
                                  "train on CPU with plta_impl='auto' | 'sparse' | 'dense' (same formula)")
    codes = plan.dense_codes()  # (B, N, N) uint8
    limit = plan.l_hop if plan.skip_far else plan.far_code  # highest code that attends

    def mask_mod(b, h, qi, ki):
        return codes[b, qi, ki] <= limit

    def score_mod(score, b, h, qi, ki):
        return score + table[codes[b, qi, ki].long()]

    block_mask = plan.cached(("flex_block_mask", limit, q.device.type), lambda: create_block_mask(
        mask_mod, plan.B, None, plan.N, plan.N, device=q.device))
    return _compiled_flex_attention()(q, k, v, score_mod=score_mod, block_mask=block_mask)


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
            # w_l = exp(theta_l): positive, and d log(w_l + eps) / d theta_l stays ~1, so no
            # band can die (a clamp at 0 gives a weight driven negative zero gradient for good)
            self.band_log_weight = nn.Parameter(torch.zeros(l_hop + 1))  # paper: w initialised to ones
        else:
            w = gamma ** torch.arange(l_hop + 1, dtype=torch.float32, device="cpu")  # on the CPU: models/buffers.py
            self.register_buffer("band_weight", to_default_device(w), persistent=False)

    def band_weights(self) -> torch.Tensor:
        """(L_hop + 1,) w_l: gamma^l, or exp(theta_l) when learnable."""
        return self.band_log_weight.exp() if self.gamma_learnable else self.band_weight

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before the exp parameterisation hold the weights themselves
        old, new = prefix + "band_weight", prefix + "band_log_weight"
        if self.gamma_learnable and old in state_dict and new not in state_dict:
            state_dict[new] = state_dict.pop(old).clamp(min=self.eps).log()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def bias_table(self) -> torch.Tensor:
        """(L_hop + 3,) float: log(w_l + eps) for bands, log(eps) far, -inf forbidden."""
        if self.neighbourhood == "one_ring":
            inside = torch.zeros(self.l_hop + 1, device=self.qkv.weight.device)
            far = torch.tensor([-math.inf], device=inside.device)
        elif self.gamma_learnable:  # log(exp(theta) + eps), stable for any theta
            inside = torch.logaddexp(self.band_log_weight, torch.tensor(math.log(self.eps),
                                                                        device=self.band_log_weight.device))
            far = torch.tensor([math.log(self.eps)], device=inside.device)
        else:
            inside = torch.log(self.band_weight + self.eps)
            far = torch.tensor([math.log(self.eps)], device=inside.device)
        return torch.cat([inside, far, torch.tensor([-math.inf], device=inside.device)])

    def attend(self, qkv: torch.Tensor, plan: TopologyPlan) -> torch.Tensor:
        """qkv (B, N, 3C) -> attention output (B, N, C)."""
        B, N, C3 = qkv.shape
        C, H = C3 // 3, self.heads
        table = self.bias_table()
        if plan.mode == "flex":
            q, k, v = (split_heads(t, H) for t in qkv.chunk(3, dim=-1))  # (B, H, N, d)
            return merge_heads(flex_plta(q, k, v, table.to(q.dtype), plan))
        if plan.mode == "dense":
            q, k, v = (split_heads(t, H) for t in qkv.chunk(3, dim=-1))  # (B, H, N, d)
            table = table.to(q.dtype)
            bias = plan.dense_bias(table, table_key(table)).unsqueeze(1)  # (B, 1, N, N)
            return merge_heads(dense_sdpa(q, k, v, bias))
        # one gather into plan order for q, k and v together, heads first: (3, H, M, d)
        x = permute_rows(qkv.reshape(B * N, 3, H, C // H), plan.perm, plan.inv_perm).permute(1, 2, 0, 3)
        with torch.autocast(qkv.device.type, enabled=False):
            o = sparse_attention(x[0].contiguous(), x[1].contiguous(), x[2].contiguous(),
                                 table.to(torch.promote_types(x.dtype, torch.float32)), plan)  # (H, M, d)
        return permute_rows(o.permute(1, 0, 2).reshape(B * N, C), plan.inv_perm, plan.perm).view(B, N, C)

    def forward(self, x: torch.Tensor, plan: TopologyPlan) -> torch.Tensor:
        return x + self.proj(self.attend(norm_linear(self.norm, self.qkv, x), plan))


class PLTABlock(nn.Module):
    """PLTA attention + residual, then (``mlp=True``, default) a pre-norm MLP + residual.
    ``mlp=False`` is the paper's equation as written: attention + residual only."""

    def __init__(self, width: int, mlp_ratio: float = 4.0, mlp: bool = True, **attn_kw):
        super().__init__()
        self.attn = PLTAAttention(width, **attn_kw)
        if mlp:
            self.norm2 = nn.LayerNorm(width)
            self.mlp = MLP(width, mlp_ratio)
        else:
            self.norm2 = self.mlp = None

    def forward(self, x: torch.Tensor, plan: TopologyPlan) -> torch.Tensor:
        x = self.attn(x, plan)  # (B, N, C)
        return x if self.mlp is None else x + self.mlp(x, self.norm2)
