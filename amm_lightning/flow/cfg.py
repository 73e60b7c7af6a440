"""Classifier-free guidance (paper "Inference": zeta = 3.0; training drops the text with p = 0.1).

Training: ``cfg_dropout`` replaces each sample's text condition by the null condition with
probability p (per sample, seedable).
Sampling: ``guided_velocity`` evaluates the conditional and the null branch in ONE batched
network call (batch 2B) and returns v = v_u + zeta (v_c - v_u).

Guidance interval (``max_t``; 1 = the paper, guidance at every step): for t > max_t (the first,
noisiest steps; t = 1 is noise) the velocity is the conditional one alone, one network call
of batch B. Why: guidance at high noise pushes each token's latent along its own direction
before the shape has formed (Kynkaanniemi et al. 2024 find guidance harmful there too); on the
demo's bundle, guidance only for t <= 0.8 halved the generated rho_abn^2 (0.024 -> 0.012:
torn meshes) at the same text accuracy within seed noise (docs/BENCHMARKS.md, issue 18).

Text conditions are (tokens (B, L, D), mask (B, L) bool, True = real). The null condition comes
from the text encoder (``enc.null(B)``); it may have another length L, so both are padded to a
common length with masked zeros (``pad_text``).
"""

from __future__ import annotations

from typing import Callable

import torch


def pad_text(tokens: torch.Tensor, mask: torch.Tensor, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad (B, L, D) tokens and (B, L) mask to ``length`` with zeros / False."""
    B, L, D = tokens.shape
    if L == length:
        return tokens, mask
    if L > length:
        raise ValueError(f"pad_text: cannot pad {L} tokens down to {length}")
    tokens = torch.cat([tokens, tokens.new_zeros(B, length - L, D)], dim=1)
    mask = torch.cat([mask, mask.new_zeros(B, length - L)], dim=1)
    return tokens, mask


def _match(tokens, mask, null_tokens, null_mask, batch: int):
    # Broadcast a (1, L0, D) null to the batch and pad both to one length.
    if null_tokens.shape[0] == 1 and batch != 1:
        null_tokens, null_mask = null_tokens.expand(batch, -1, -1), null_mask.expand(batch, -1)
    if null_tokens.shape[0] != batch or null_tokens.shape[-1] != tokens.shape[-1]:
        raise ValueError(f"null condition {tuple(null_tokens.shape)} does not fit the text batch {tuple(tokens.shape)}")
    L = max(tokens.shape[1], null_tokens.shape[1])
    tokens, mask = pad_text(tokens, mask.bool(), L)
    null_tokens, null_mask = pad_text(null_tokens.to(tokens.dtype), null_mask.bool(), L)
    return tokens, mask, null_tokens, null_mask


def cfg_dropout(tokens: torch.Tensor, mask: torch.Tensor, null_tokens: torch.Tensor, null_mask: torch.Tensor,
                p: float = 0.1, generator: torch.Generator | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Replace each sample's text by the null condition with probability p.

    tokens (B, L, D), mask (B, L); null_tokens (B or 1, L0, D), null_mask (B or 1, L0).
    Returns (tokens (B, L', D), mask (B, L'), dropped (B,) bool), L' = max(L, L0)."""
    B = tokens.shape[0]
    tokens, mask, null_tokens, null_mask = _match(tokens, mask, null_tokens, null_mask, B)
    if p <= 0:
        return tokens, mask, torch.zeros(B, dtype=torch.bool, device=tokens.device)
    gen_device = generator.device if generator is not None else tokens.device
    dropped = (torch.rand(B, generator=generator, device=gen_device) < p).to(tokens.device)  # (B,)
    tokens = torch.where(dropped[:, None, None], null_tokens, tokens)
    mask = torch.where(dropped[:, None], null_mask, mask)
    return tokens, mask, dropped


def _double(x):
    # Repeat a batch-first tensor for the [cond; null] batch; None and non-tensors pass through.
    return torch.cat([x, x], dim=0) if isinstance(x, torch.Tensor) else x


def guided_velocity(model: Callable[..., torch.Tensor], z_t: torch.Tensor, t: torch.Tensor,
                    text: torch.Tensor, text_mask: torch.Tensor, null_text: torch.Tensor,
                    null_mask: torch.Tensor, scale: float = 3.0, max_t: float = 1.0, calibrate_text: bool = False,
                    **cond) -> torch.Tensor:
    """v = v_u + scale (v_c - v_u) from one call of ``model`` on the batch [conditional; null];
    where t > max_t, v = v_c (every t above it: one call on the conditional batch alone).

    model(z_t, t, text=..., text_mask=..., **cond) -> v, e.g. an SGTT (``cond`` = shape_latent,
    token_mask, chunk_mask: batch-first tensors, duplicated here). z_t (B, ...), t (B,) or scalar,
    text (B, L, D), null_text (B or 1, L0, D). Returns (B, ...) in z_t's dtype. ``calibrate_text``: the model
    also gets ``calibrate_text`` (B,) bool, True on the conditional rows and False on the null ones (an SGTT
    with pool_calibration moves the prompts' pooled text, never the null's: models/text_readout.py)."""
    B = z_t.shape[0]
    text, text_mask, null_text, null_mask = _match(text, text_mask, null_text, null_mask, B)
    t = torch.as_tensor(t, device=z_t.device, dtype=torch.float32)
    t = t.expand(B) if t.dim() == 0 else t
    # t <= 1 always: max_t >= 1 (the paper) needs no comparison and no host sync in the loop
    unguided = t > max_t if max_t < 1.0 else None  # (B,)
    n_unguided = int(unguided.sum()) if unguided is not None else 0
    if n_unguided == B:
        flags = {"calibrate_text": torch.ones(B, dtype=torch.bool, device=z_t.device)} if calibrate_text else {}
        return model(z_t, t, text=text, text_mask=text_mask, **cond, **flags).to(z_t.dtype)
    flags = {"calibrate_text": torch.arange(2 * B, device=z_t.device) < B} if calibrate_text else {}  # [cond; null]
    v = model(_double(z_t), _double(t), text=torch.cat([text, null_text], 0),
              text_mask=torch.cat([text_mask, null_mask], 0), **{k: _double(x) for k, x in cond.items()}, **flags)
    v_c, v_u = v[:B].float(), v[B:].float()  # (B, ...) each
    g = v_u + scale * (v_c - v_u)
    if n_unguided:
        g = torch.where(unguided.view(B, *([1] * (g.dim() - 1))), v_c, g)
    return g.to(z_t.dtype)
