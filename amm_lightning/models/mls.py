"""Moving-least-squares interpolation from FPS tokens to all vertices (the decoder's ``mls_head``).

Why: the paper's decoder gives each vertex a soft attention blend of token features. Blending
the tokens' *offsets* shrinks a turn wherever the blend's centroid is not the vertex (inside a
curved surface: a spinning sphere decodes as a crumpled cylinder). MLS with a linear basis
reproduces every affine field exactly, whatever the weights: if the token offsets are
b_j = A p_j + c, the interpolated offset at x is A x + c. Per vertex v, over its k nearest
tokens j (weights w_vj = (1 - d^2 / h^2)^2, h the (k+1)-th nearest token's distance,
normalised to sum 1):

    xbar = sum_j w_vj p_j,   Cov = sum_j w_vj (p_j - xbar)(p_j - xbar)^T + ridge
    phi_vj = w_vj (1 + (p_j - xbar)^T Cov^-1 (x_v - xbar)),   offset_v = sum_j phi_vj b_j

phi depends on the rest pose only (computed once per decode, no gradient); applying it is one
sparse (N x n, k entries per row) matmul, O(N k S) for S offset channels.
"""

from __future__ import annotations

import torch

# ridge on the neighbourhood covariance, relative to its trace: a flat neighbourhood (all
# tokens in one plane) gets no linear term along its normal instead of an exploding one
RIDGE = 1e-4
ROW_BLOCK = 4096  # vertices per block of the N x n distance matrix


@torch.no_grad()
def mls_weights(rest: torch.Tensor, token_pos: torch.Tensor, token_mask: torch.Tensor, k: int = 12,
                ridge: float = RIDGE) -> tuple[torch.Tensor, torch.Tensor]:
    """rest (B, N, 3), token_pos (B, n, 3), token_mask (B, n) -> idx (B, N, k') token indices
    and phi (B, N, k') MLS coefficients (fp32), k' = min(k, n). Padded tokens get weight 0;
    a sample needs one real token. Always fp32, whatever the surrounding autocast: the 3 x 3
    covariances rounded to bf16 come out singular."""
    with torch.autocast(rest.device.type, enabled=False):
        return _mls_weights_fp32(rest, token_pos, token_mask, k, ridge)


def _mls_weights_fp32(rest, token_pos, token_mask, k, ridge):
    # padded rows may hold anything: they must not turn the sparse matrix NaN (0 x NaN = NaN)
    rest, token_pos = rest.float().nan_to_num(0.0, 0.0, 0.0), token_pos.float().nan_to_num(0.0, 0.0, 0.0)
    B, N, _ = rest.shape
    kk = min(k + 1, token_pos.shape[1])  # the (k+1)-th nearest sets the support radius
    idx_blocks, d2_blocks = [], []
    for s in range(0, N, ROW_BLOCK):
        # exact differences (not the |a|^2 + |b|^2 - 2ab GEMM form): a padded batch and a
        # single sample then pick the same neighbours
        d2 = torch.cdist(rest[:, s:s + ROW_BLOCK], token_pos, compute_mode="donot_use_mm_for_euclid_dist").square()
        d2 = d2.masked_fill(~token_mask[:, None, :], float("inf"))
        d2k, ik = d2.topk(kk, dim=-1, largest=False)  # (B, rows, k + 1), nearest first
        idx_blocks.append(ik)
        d2_blocks.append(d2k)
    idx, d2 = torch.cat(idx_blocks, 1), torch.cat(d2_blocks, 1)  # (B, N, k + 1)
    real = torch.isfinite(d2)
    # compact support: w = (1 - d^2 / h^2)^2 with h the first neighbour left out, so a
    # neighbour's weight reaches 0 before it leaves the set (near ties at the k-th neighbour
    # change nothing); with no neighbour left out (n <= k real tokens), h = 1.5 x the farthest
    h2 = 2.25 * d2.masked_fill(~real, 0.0).amax(-1, keepdim=True)
    if d2.shape[-1] > k:  # a (k+1)-th token exists: it is the radius where it is a real one
        cut = d2[..., k:]
        h2 = torch.where(torch.isfinite(cut), cut, h2)
        idx, d2, real = idx[..., :k], d2[..., :k], real[..., :k]
    h2 = h2.clamp(min=1e-12)
    w = (1.0 - torch.where(real, d2, h2) / h2).clamp(min=0.0).square()  # (B, N, k)
    # all k tied with the first one left out (e.g. tokens on one point): equal weights
    w = torch.where(w.sum(-1, keepdim=True) > 1e-12, w, real.to(w.dtype))
    w = w / w.sum(-1, keepdim=True).clamp(min=1e-12)
    p = _take(token_pos, idx)  # (B, N, k, 3)
    xbar = (w[..., None] * p).sum(2)  # (B, N, 3)
    dp = p - xbar[:, :, None]  # (B, N, k, 3)
    cov = torch.einsum("bnk,bnki,bnkj->bnij", w, dp, dp)  # (B, N, 3, 3)
    tr = cov.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None]
    # + 1e-6 x the support radius^2: finite even where every neighbour sits on one point
    cov = cov + (ridge * tr + 1e-6 * h2[..., None] + 1e-12) * torch.eye(3, device=cov.device, dtype=cov.dtype)
    g = torch.linalg.solve(cov, (rest - xbar)[..., None])[..., 0]  # (B, N, 3) Cov^-1 (x - xbar)
    phi = w * (1.0 + (dp * g[:, :, None]).sum(-1))  # (B, N, k)
    return idx, phi.nan_to_num(0.0, 0.0, 0.0)


def _flat_index(idx: torch.Tensor, num_tokens: int) -> torch.Tensor:
    """Per-sample token indices (B, N, k) -> rows of the (B n)-row flattened batch, (B N k,)."""
    return (idx + num_tokens * torch.arange(idx.shape[0], device=idx.device)[:, None, None]).reshape(-1)


def _take(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, n, S), idx (B, N, k) -> (B, N, k, S)."""
    B, n, S = values.shape
    return values.reshape(B * n, S).index_select(0, _flat_index(idx, n)).view(*idx.shape, S)


def mls_matrix(idx: torch.Tensor, phi: torch.Tensor, num_tokens: int) -> torch.Tensor:
    """idx / phi (B, N, k) -> the sparse (B N, B n) interpolation matrix (fp32, COO): one
    sparse matmul applies it, ~5x faster on CPU than gathering (B, N, k, S) values and far
    leaner in backward (its gradient is the transposed product, not a scatter)."""
    B, N, k = idx.shape
    rows = torch.arange(B * N, device=idx.device).repeat_interleave(k)
    return torch.sparse_coo_tensor(torch.stack([rows, _flat_index(idx, num_tokens)]), phi.reshape(-1).float(),
                                   (B * N, B * num_tokens), check_invariants=False).coalesce()


def mls_apply(values: torch.Tensor, matrix: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """values (B, n, S) per token, ``mls_matrix`` -> (B, N, S) in the values' dtype."""
    B, n, S = values.shape
    # fp32 outside autocast: under bf16 autocast the sparse product's backward would meet a
    # bf16 gradient against its fp32 matrix (RuntimeError in SparseAddmmBackward0)
    with torch.autocast(values.device.type, enabled=False):
        out = torch.sparse.mm(matrix, values.reshape(B * n, S).float())  # (B N, S)
    return out.view(B, num_vertices, S).to(values.dtype)
