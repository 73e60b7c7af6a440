"""The SGTT's pooled text path read out linearly: a ridge fit of the trained MLP over the training captions.

Why (issue 18, docs/BENCHMARKS.md "fourteenth session"): the pooled path ``pool_embed`` maps the mean of a
caption's text states (B, 384) to the SGTT's width, and classifier-free guidance pushes from its answer for the
null text to its answer for the prompt. Trained with Adam on a few hundred captions, the MLP answers along
directions in which those captions hardly differ, and both a new sentence and the null text differ from them
mostly there. The ridge fit keeps its answer where the captions vary and shrinks the rest: a paraphrase lands
nearer the captions of its word, and the null text, mostly outside their span, lands nearer the captions'
mean output (on the demo bundle 3.0 from it against the MLP's 4.4; captions lie 7.2 from it on average), so
guidance pushes more from an average caption toward the prompt's word. Measured, most of the gain is that
second part: with the null kept at the MLP's own answer the read-out loses (26 against 31 of 72 on the demo
bundle); with the null at the captions' mean output and the MLP kept for the prompts it gains as much (37).

What it does: after training, on the pooled states p_k of the K distinct training captions (collected while
training, modules/caption_bank.py), fit the linear map closest to the MLP's own outputs e_k = MLP(p_k) by
ridge regression::

    W = argmin_W  sum_k |e_k - e_mean - (p_k - p_mean) W|^2 + ridge * K * |W|^2

so along a principal direction of the captions with variance s^2 (per caption) the fitted slope is the MLP's
slope x s^2 / (s^2 + ridge): the directions the captions span keep the response they trained, and the rest is
shrunk toward the mean output. The exported bundle's ``pool_head`` is "linear" with these weights
(bundles/export.py); the rest of the network is unchanged. Off by default (the paper has no pooled path).

The calibration (``calibrate_pooled``, on in an exported read-out unless ``--no-text-calibration``): a new
sentence's pooled embedding lies nearer the captions' mean output than the captions do on average (the benchmark's
paraphrases at 0.5-0.9 of the captions' mean distance from it on the demo bundle; its spin paraphrase at
0.51), and the network answers a weak condition with a weak motion (that paraphrase turned the meshes 12-82
degrees where the training phrasing turns them 140-555). So at sampling a prompt's embedding e is moved out
along its own direction from the captions' mean output c to at least their mean distance r from it:
e' = c + g (e - c), g = clamp(r / |e - c|, 1, MAX_POOL_GAIN). A condition already that far is unchanged, the
null condition (which guidance pushes from) is never moved, and nothing changes in training.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

MAX_RIDGE = 1e4
# the calibration lengthens a prompt's pooled embedding at most this much (one near the captions' mean has
# no direction worth trusting; the demo's paraphrases need at most 2)
MAX_POOL_GAIN = 3.0


def check_ridge(ridge, where: str = "model.text_readout_ridge") -> float | None:
    """None (off) or a finite ridge > 0; anything else raises ValueError naming ``where``."""
    if ridge is None:
        return None
    if isinstance(ridge, bool) or not isinstance(ridge, (int, float)) or not math.isfinite(float(ridge)) \
            or not 0.0 < float(ridge) <= MAX_RIDGE:
        raise ValueError(f"{where} must be null (off) or a number in (0, {MAX_RIDGE:g}], got {ridge!r}")
    return float(ridge)


@torch.no_grad()
def ridge_readout(head: nn.Module, pooled: torch.Tensor, ridge: float) -> tuple[nn.Linear, float]:
    """The linear map nearest to ``head`` on ``pooled`` (K, D) (module docstring) -> (Linear(D, W), R^2 of
    the fit on those rows: 1 = the head was already linear there). Solved in float64."""
    ridge = check_ridge(ridge, "ridge")
    if ridge is None:
        raise ValueError("ridge_readout needs a ridge > 0")
    if pooled.dim() != 2 or pooled.shape[0] < 2:
        raise ValueError(f"ridge_readout needs pooled states (K >= 2, D), got {tuple(pooled.shape)}")
    ref = next(head.parameters())
    p = pooled.to(device=ref.device, dtype=torch.float64)
    e = head(pooled.to(device=ref.device, dtype=ref.dtype)).double()  # (K, W)
    p_mean, e_mean = p.mean(0), e.mean(0)
    pc, ec = p - p_mean, e - e_mean
    K, D = p.shape
    gram = pc.T @ pc + ridge * K * torch.eye(D, dtype=p.dtype, device=p.device)  # (D, D)
    w = torch.linalg.solve(gram, pc.T @ ec)  # (D, W)
    lin = nn.Linear(D, e.shape[1]).to(device=ref.device, dtype=ref.dtype)
    lin.weight.copy_(w.T.to(ref.dtype))
    lin.bias.copy_((e_mean - p_mean @ w).to(ref.dtype))
    resid = (ec - pc @ w).pow(2).sum()
    total = ec.pow(2).sum().clamp(min=1e-30)
    return lin, float(1.0 - resid / total)


def _check_pooled_states(net: nn.Module, pooled: torch.Tensor, what: str):
    """An SGTT with the pooled text path and caption states (K, text_dim) for it -> its cfg; else ValueError."""
    cfg = getattr(net, "cfg", None)
    if cfg is None or not getattr(cfg, "text_pooled", False):
        raise ValueError(f"{what} needs an SGTT with the pooled text path (model.net.text_pooled=true)")
    if pooled.dim() != 2 or pooled.shape[1] != cfg.text_dim:
        raise ValueError(f"pooled caption states must be (K, {cfg.text_dim}), got {tuple(pooled.shape)}")
    return cfg


def linearise_pooled_text(net: nn.Module, pooled: torch.Tensor, ridge: float) -> float:
    """Replace an SGTT's MLP ``pool_embed`` by its ridge read-out over ``pooled`` (K, text_dim), in place;
    ``net.cfg.pool_head`` becomes "linear", so ``net.config()`` rebuilds what the state dict holds.
    Returns the fit's R^2."""
    cfg = _check_pooled_states(net, pooled, "the text read-out")
    if cfg.pool_head != "mlp":
        raise ValueError(f"the SGTT's pooled head is already {cfg.pool_head!r}: nothing to read out")
    lin, r2 = ridge_readout(net.pool_embed, pooled, ridge)
    net.pool_embed = lin
    cfg.pool_head = "linear"
    return r2


@torch.no_grad()
def pooled_shell(embeddings: torch.Tensor) -> tuple[torch.Tensor, float]:
    """The captions' pooled embeddings (K, W) -> (their mean c (W,), their mean distance r from it): what
    ``calibrate_pooled`` moves a prompt out to. Computed in float64."""
    if embeddings.dim() != 2 or embeddings.shape[0] < 2:
        raise ValueError(f"pooled_shell needs embeddings (K >= 2, W), got {tuple(embeddings.shape)}")
    e = embeddings.double()
    center = e.mean(0)
    radius = float((e - center).norm(dim=-1).mean())
    if not torch.isfinite(center).all() or not math.isfinite(radius):
        raise ValueError("pooled_shell: the captions' embeddings are not finite")
    return center.to(embeddings.dtype), radius


def calibrate_pooled(e: torch.Tensor, center: torch.Tensor, radius: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """e (B, W) pooled embeddings; rows (B,) bool: the prompts to move out (module docstring), the others (the
    null condition) as they are. A row at the centre itself (no direction) stays put; never NaN."""
    d = e - center.to(e.dtype)  # (B, W)
    n = d.float().norm(dim=-1, keepdim=True)  # (B, 1)
    gain = (radius.float() / n.clamp(min=1e-12)).clamp(1.0, MAX_POOL_GAIN)
    move = (n > 1e-12) & (gain > 1.0) & rows.view(-1, 1).bool()  # (B, 1); the others exactly as they came
    return torch.where(move, center.to(e.dtype) + d * gain.to(e.dtype), e)


@torch.no_grad()
def set_pool_calibration(net: nn.Module, pooled: torch.Tensor) -> float:
    """Give an SGTT the calibration of its pooled text (module docstring) over the training captions' pooled
    states ``pooled`` (K, text_dim), in place: the buffers ``pool_center`` / ``pool_radius`` from its own
    ``pool_embed`` on them, and ``net.cfg.pool_calibration`` True. Returns the radius."""
    cfg = _check_pooled_states(net, pooled, "the text calibration")
    ref = next(net.pool_embed.parameters())
    center, radius = pooled_shell(net.pool_embed(pooled.to(device=ref.device, dtype=ref.dtype)).float())
    net.register_buffer("pool_center", center.to(ref.dtype))
    net.register_buffer("pool_radius", torch.tensor(radius, dtype=ref.dtype, device=ref.device))
    cfg.pool_calibration = True
    return radius
