"""The VAE loss terms, each with the convention switch the paper and the conference code
disagree on (paper Sec. "DyMeshVAE-Flex Decoder": L_dvae = L_rec + eta * L_kl, eta = 1e-6).

Reconstruction (``rec_loss``):
    "mse"  mean squared error per coordinate over the valid (frame, vertex) pairs: the
           paper's "standard MSE reconstruction loss".
    "l2"   mean L2 distance ||pred - gt|| per valid (frame, vertex) pair: the conference
           code (and the AVE metric itself). About 1 / AVE times the pressure of "mse".
Edge term (``edge_loss``, off unless the LitModule's ``edge_weight`` > 0; not in the paper):
    mean over the valid (frame, edge) pairs of ||(p_i - p_j) - (g_i - g_j)||, the error of
    each 1-ring edge vector, in the units of "l2". The vertex loss is minimised by the same
    reconstruction, but a crumpled surface whose vertices are each a little off costs it
    little; the edge term sees the local shape (what rho_abn counts) directly.
KL (``kl_reduction``), KL(q || N(0, I)) over the valid (chunk, token) positions:
    "sum"  summed over the latent channels, averaged over positions (the usual per-vector KL).
    "mean" averaged over the channels too: the conference code; 1 / latent_dim of "sum".
The conference convention ("l2" + "mean") puts ~1e3-1e4 times less weight on the KL
relative to the reconstruction than the paper's literal reading, and learns better on
held-out data (issue 9: the KL no longer collapses; bench/vae_learning_bench.py).

Shapes: pred / target (B, T, N, 3); edge_index (2, E) over the flattened slots b * N + i;
vertex_mask (B, N) bool; frame_mask (B, T) bool or None; mu / logvar (B, K, n, C); token_mask
(B, n) bool; chunk_mask (B, K) bool or None.
"""

from __future__ import annotations

import torch

REC_LOSSES = ("mse", "l2")
KL_REDUCTIONS = ("sum", "mean")
# floor of the squared distance under the square root: d/dx sqrt(x) is infinite at 0, and
# padded or perfectly reconstructed pairs have x = 0 exactly (the floor is a 1e-6 distance)
L2_EPS = 1e-12


def check_choice(name: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return value


def _valid_pairs(shape: torch.Size, vertex_mask: torch.Tensor, frame_mask: torch.Tensor | None) -> torch.Tensor:
    """(B, T, N) float32, 1 on the valid (frame, vertex) pairs."""
    valid = vertex_mask.bool()[:, None, :]
    if frame_mask is not None:
        valid = valid & frame_mask.bool()[:, :, None]
    return valid.expand(shape[:3]).to(torch.float32)


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, vertex_mask: torch.Tensor,
                        frame_mask: torch.Tensor | None, kind: str = "mse") -> torch.Tensor:
    """Scalar float32 over the valid (frame, vertex) pairs of the whole batch (each pair
    weighs the same): "mse" = mean of (pred - target)^2 over pairs and the 3 coordinates,
    "l2" = mean of ||pred - target|| over pairs. 0 for an empty mask; padding never
    contributes a value or a gradient."""
    check_choice("rec_loss", kind, REC_LOSSES)
    valid = _valid_pairs(pred.shape, vertex_mask, frame_mask)
    sq = (pred.float() - target.float()).square().sum(dim=-1)  # (B, T, N)
    if kind == "mse":
        return torch.where(valid > 0, sq, 0.0).sum() / (3.0 * valid.sum()).clamp(min=1.0)
    dist = torch.where(valid > 0, sq.clamp(min=L2_EPS).sqrt(), 0.0)  # (B, T, N)
    return dist.sum() / valid.sum().clamp(min=1.0)


def edge_loss(pred: torch.Tensor, target: torch.Tensor, edge_index: torch.Tensor, vertex_mask: torch.Tensor,
              frame_mask: torch.Tensor | None) -> torch.Tensor:
    """Scalar float32: mean of ||(pred_i - pred_j) - (target_i - target_j)|| over the valid
    (frame, edge) pairs (both ends real vertices of one sample, the frame valid); 0 without
    any. Edges are collate's (2, E) slot pairs, which never cross samples."""
    B, T, N, _ = pred.shape
    src, dst = edge_index[0].long(), edge_index[1].long()  # (E,)
    if src.numel() == 0:
        return pred.float().sum() * 0.0
    p = pred.float().transpose(0, 1).reshape(T, B * N, 3)  # (T, B*N, 3)
    g = target.float().transpose(0, 1).reshape(T, B * N, 3)
    d = (p[:, src] - p[:, dst]) - (g[:, src] - g[:, dst])  # (T, E, 3)
    vm = vertex_mask.bool().reshape(-1)
    valid = (vm[src] & vm[dst])[None].expand(T, -1)  # (T, E)
    if frame_mask is not None:
        valid = valid & frame_mask.bool().t()[:, src // N]  # the frame mask of the edge's sample
    dist = torch.where(valid, d.square().sum(-1).clamp(min=L2_EPS).sqrt(), 0.0)  # (T, E)
    return dist.sum() / valid.sum().clamp(min=1).to(dist.dtype)


def gaussian_kl(mu: torch.Tensor, logvar: torch.Tensor, token_mask: torch.Tensor,
                chunk_mask: torch.Tensor | None = None, reduction: str = "sum") -> torch.Tensor:
    """Per-sample KL(N(mu, exp(logvar)) || N(0, I)) (B,) float32 over the valid (chunk,
    token) positions: "sum" sums the C channels of each position, "mean" averages them;
    both then average over the valid positions. A sample without a valid position gets 0."""
    check_choice("kl_reduction", reduction, KL_REDUCTIONS)
    mu, lv = mu.float(), logvar.float()
    kl = 0.5 * (mu.square() + lv.exp() - 1.0 - lv)  # (B, K, n, C)
    kl = kl.sum(-1) if reduction == "sum" else kl.mean(-1)  # (B, K, n)
    m = token_mask.bool()[:, None, :]
    if chunk_mask is not None:
        m = m & chunk_mask.bool()[:, :, None]
    m = m.expand(kl.shape)
    return torch.where(m, kl, 0.0).sum((1, 2)) / m.sum((1, 2)).to(kl.dtype).clamp(min=1.0)
