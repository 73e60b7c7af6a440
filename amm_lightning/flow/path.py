"""The rectified-flow path and its loss (paper eq. rf_loss).

    Z_t = (1 - t) Z + t eps          interpolate(z, eps, t)
    v*  = Z - eps                    velocity_target(z, eps)
    L   = || v_theta(Z_t) - v* ||^2  flow_loss(v_pred, v_target, mask)  (mean over real elements)
"""

from __future__ import annotations

import torch


def _expand_t(t: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    # t (B,) or scalar -> (B, 1, ..., 1) broadcastable against like (B, ...)
    t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
    if t.dim() == 0:
        return t
    if t.shape[0] != like.shape[0]:
        raise ValueError(f"t has {t.shape[0]} entries but the latent batch is {like.shape[0]}")
    return t.reshape(-1, *([1] * (like.dim() - 1)))


def interpolate(z: torch.Tensor, eps: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Z_t = (1 - t) Z + t eps; z, eps (B, ...), t (B,) or a scalar."""
    tt = _expand_t(t, z)
    return (1 - tt) * z + tt * eps


def velocity_target(z: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """The constant velocity of the straight path, v = Z - eps (= -dZ_t/dt)."""
    return z - eps


def latent_mask(token_mask: torch.Tensor | None, chunk_mask: torch.Tensor | None,
                num_chunks: int | None = None, num_tokens: int | None = None) -> torch.Tensor | None:
    """(B, n) token mask and (B, C) chunk mask -> (B, C, n) bool mask of real latent rows
    (None when both are None)."""
    if token_mask is None and chunk_mask is None:
        return None
    if token_mask is None:
        return chunk_mask[:, :, None].expand(-1, -1, num_tokens)
    if chunk_mask is None:
        return token_mask[:, None, :].expand(-1, num_chunks, -1)
    return chunk_mask[:, :, None] & token_mask[:, None, :]


def flow_loss(v_pred: torch.Tensor, v_target: torch.Tensor, mask: torch.Tensor | None = None,
              reduction: str = "mean") -> torch.Tensor:
    """Masked MSE between predicted and target velocity, computed in float32.

    v_pred, v_target (B, C, n, c) (any shape works); mask bool, broadcastable from the left
    (e.g. (B, C, n) from ``latent_mask``), True = real. reduction="mean": one scalar, the mean
    over all real elements; "per_sample": (B,) means per sample (0 for a sample with nothing real).
    A fully masked batch gives 0 (still attached to the graph)."""
    if v_pred.shape != v_target.shape:
        raise ValueError(f"flow_loss: prediction {tuple(v_pred.shape)} and target {tuple(v_target.shape)} differ")
    err = (v_pred.float() - v_target.float()).square()  # (B, C, n, c)
    if mask is None:
        w = torch.ones_like(err)
    else:
        if mask.dim() > err.dim() or mask.shape != err.shape[:mask.dim()]:
            raise ValueError(f"flow_loss: mask {tuple(mask.shape)} does not match the latent {tuple(err.shape)}")
        w = mask.reshape(*mask.shape, *([1] * (err.dim() - mask.dim()))).to(err.dtype).expand_as(err)
    err = torch.where(w > 0, err, torch.zeros((), dtype=err.dtype, device=err.device))  # padding: exactly 0, even if NaN
    if reduction == "mean":
        return err.sum() / w.sum().clamp_min(1.0)
    if reduction == "per_sample":
        dims = tuple(range(1, err.dim()))
        return err.sum(dims) / w.sum(dims).clamp_min(1.0)
    raise ValueError(f"flow_loss: unknown reduction {reduction!r}")
