"""Reconstruction and animation metrics (paper Sec. "Evaluation Metrics"), pure torch.

Every function takes padded batches with masks and only looks at valid (frame, vertex)
pairs, so padding never changes a value. Each returns one value per sample (B,) by
default (``reduction="none"``); ``reduction="mean"`` averages over the samples, which is
how the validation loop and evaluate.py report a data set (every clip weighs the same).

Shapes: pred / gt (B, T, N, 3) absolute positions; vertex_mask (B, N) bool;
frame_mask (B, T) bool or None (all frames valid).
"""

from __future__ import annotations

from typing import Sequence

import torch

# Edges shorter than this in the ground truth have no defined length ratio (unit-cube units).
MIN_EDGE_LENGTH = 1e-8


def _reduce(per_sample: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return per_sample
    if reduction == "mean":
        return per_sample.mean()
    raise ValueError(f"reduction must be 'none' or 'mean', got {reduction!r}")


def _frame_mask(frame_mask: torch.Tensor | None, pred: torch.Tensor) -> torch.Tensor:
    if frame_mask is None:
        return torch.ones(pred.shape[:2], dtype=torch.bool, device=pred.device)
    return frame_mask.bool()


def ave(
    pred: torch.Tensor,
    gt: torch.Tensor,
    vertex_mask: torch.Tensor,
    frame_mask: torch.Tensor | None = None,
    reduction: str = "none",
) -> torch.Tensor:
    """Average Vertex Error: mean L2 distance between reconstructed and ground-truth
    vertices over the valid vertices of all valid frames (frame 0 included)."""
    fm = _frame_mask(frame_mask, pred)
    valid = (fm[:, :, None] & vertex_mask.bool()[:, None, :]).to(torch.float64)  # (B, T, N)
    dist = (pred.double() - gt.double()).norm(dim=-1)  # (B, T, N)
    per_sample = (dist * valid).sum(dim=(1, 2)) / valid.sum(dim=(1, 2)).clamp(min=1.0)
    return _reduce(per_sample.float(), reduction)


def amd(
    vertices: torch.Tensor,
    vertex_mask: torch.Tensor,
    frame_mask: torch.Tensor | None = None,
    reduction: str = "none",
) -> torch.Tensor:
    """Average Moving Distance: mean L2 displacement of valid vertices between consecutive
    frames, over the frame pairs (t, t+1) where both frames are valid."""
    fm = _frame_mask(frame_mask, vertices)
    pair = fm[:, 1:] & fm[:, :-1]  # (B, T-1)
    valid = (pair[:, :, None] & vertex_mask.bool()[:, None, :]).to(torch.float64)
    step = (vertices[:, 1:].double() - vertices[:, :-1].double()).norm(dim=-1)  # (B, T-1, N)
    per_sample = (step * valid).sum(dim=(1, 2)) / valid.sum(dim=(1, 2)).clamp(min=1.0)
    return _reduce(per_sample.float(), reduction)


def edges_from_faces(faces: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """Unique undirected edges of a padded face batch as a flat (2, E) list over the
    flattened vertex slots (index b * N + i), the same indexing as the batch's
    ``edge_index``. faces (B, M, 3) long, padding rows -1."""
    B = faces.shape[0]
    f = faces.long()
    valid = (f >= 0).all(dim=-1)  # (B, M)
    offset = (torch.arange(B, device=f.device) * num_vertices)[:, None, None]
    f = (f + offset)[valid]  # (F, 3) flat indices
    a = torch.cat([f[:, 0], f[:, 1], f[:, 2]])
    b = torch.cat([f[:, 1], f[:, 2], f[:, 0]])
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    keep = lo != hi
    code = torch.unique(lo[keep] * (B * num_vertices) + hi[keep])
    return torch.stack([code // (B * num_vertices), code % (B * num_vertices)])


def rho_abn(
    pred: torch.Tensor,
    gt: torch.Tensor,
    edges: torch.Tensor,
    vertex_mask: torch.Tensor,
    frame_mask: torch.Tensor | None = None,
    taus: Sequence[float] = (2.0, 5.0, 10.0),
    reduction: str = "none",
    frames_per_block: int = 16,
) -> dict[float, torch.Tensor]:
    """Anomalous Edge Ratio: fraction of (edge, frame) pairs whose length ratio
    reconstructed / input is above tau or below 1 / tau, over all valid frames.

    edges: either faces (B, M, 3) with -1 padding, or a flat (2, E) edge list over the
    flattened vertex slots (the batch's ``edge_index``; both directions of an edge give
    the same ratio, so a directed list yields the same fraction as the undirected one).
    Edges touching a padded vertex are ignored; so are (edge, frame) pairs whose
    ground-truth length is below MIN_EDGE_LENGTH (ratio undefined). A sample without any
    valid edge gets 0. Returns {tau: (B,) or scalar}.
    """
    B, T, N, _ = pred.shape
    if edges.dim() == 3:
        edges = edges_from_faces(edges, N)
    src, dst = edges[0].long(), edges[1].long()
    flat_mask = vertex_mask.bool().reshape(-1)
    keep = flat_mask[src] & flat_mask[dst]
    src, dst = src[keep], dst[keep]
    sample = src // N  # which sample each edge belongs to
    fm = _frame_mask(frame_mask, pred)

    # (B*N, T, 3) views so one gather picks an edge's endpoints in every frame
    p = pred.permute(0, 2, 1, 3).reshape(B * N, T, 3)
    g = gt.permute(0, 2, 1, 3).reshape(B * N, T, 3)
    abnormal = {tau: torch.zeros(B, dtype=torch.float64, device=pred.device) for tau in taus}
    total = torch.zeros(B, dtype=torch.float64, device=pred.device)
    # frames in blocks: an (E, T, 3) gather for large meshes and 64 frames is big
    for t0 in range(0, T, frames_per_block):
        t1 = min(T, t0 + frames_per_block)
        len_p = (p[src, t0:t1].double() - p[dst, t0:t1].double()).norm(dim=-1)  # (E, t)
        len_g = (g[src, t0:t1].double() - g[dst, t0:t1].double()).norm(dim=-1)
        ok = (len_g > MIN_EDGE_LENGTH) & fm[sample, t0:t1]
        ratio = len_p / len_g.clamp(min=MIN_EDGE_LENGTH)
        total.index_add_(0, sample, ok.double().sum(dim=1))
        for tau in taus:
            bad = ok & ((ratio > tau) | (ratio < 1.0 / tau))
            abnormal[tau].index_add_(0, sample, bad.double().sum(dim=1))
    return {tau: _reduce((abnormal[tau] / total.clamp(min=1.0)).float(), reduction) for tau in taus}


# ---------------------------------------------------------------- one metric set
RHO_TAUS = (2.0, 5.0, 10.0)


def rho_name(tau: float) -> str:
    """Metric key of rho_abn at threshold tau: rho_abn_2, rho_abn_5, rho_abn_10, rho_abn_2.5."""
    return f"rho_abn_{tau:g}"


def metric_names(taus: Sequence[float] = RHO_TAUS) -> list[str]:
    """The names reconstruction_metrics returns, in report order (static_ave next to ave)."""
    return ["ave", "static_ave", *[rho_name(t) for t in taus], "amd_rec", "amd_gt"]


@torch.no_grad()
def reconstruction_metrics(pred: torch.Tensor, batch: dict,
                           taus: Sequence[float] = RHO_TAUS) -> dict[str, torch.Tensor]:
    """Per-sample metrics {name: (B,)} of a reconstruction ``pred`` (B, T, N, 3) of a batch
    (docs/CONTRACTS.md format), on valid frames and vertices; keys = metric_names(taus).

    ``static_ave`` is the AVE of the rest-pose baseline (frame 0 predicted for every frame):
    a model that learned motion has ave well below it. Used by the VAE module's validation
    and test loops and by amm-eval, so both report the same numbers."""
    pred, gt = pred.float(), batch["vertices"].float()
    vm, fm = batch["vertex_mask"], batch["frame_mask"]
    res = {
        "ave": ave(pred, gt, vm, fm),
        "static_ave": ave(gt[:, :1].expand_as(gt), gt, vm, fm),
    }
    for tau, v in rho_abn(pred, gt, batch["edge_index"], vm, fm, taus=tuple(taus)).items():
        res[rho_name(tau)] = v
    res["amd_rec"] = amd(pred, vm, fm)
    res["amd_gt"] = amd(gt, vm, fm)
    return res
