"""The loss switches compute what they name (hand-computed tiny tensors), ignore padding,
and the VAE module uses the configured pair."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.modules.losses import edge_loss, gaussian_kl, reconstruction_loss
from amm_lightning.modules.vae_module import VAELitModule
from module_test_utils import padded_batch


def _rec_case():
    """B=1, T=3 (frame 2 padded), N=3 (vertex 2 padded). Valid errors: (3, 4, 0) at
    (frame 0, vertex 0), (0, 0, 0) at (0, 1), (1, 0, 0) at (1, 0), (0, 2, 0) at (1, 1).
    Distances 5, 0, 1, 2; squared 25, 0, 1, 4."""
    target = torch.zeros(1, 3, 3, 3)
    pred = target.clone()
    pred[0, 0, 0] = torch.tensor([3.0, 4.0, 0.0])
    pred[0, 1, 0] = torch.tensor([1.0, 0.0, 0.0])
    pred[0, 1, 1] = torch.tensor([0.0, 2.0, 0.0])
    pred[0, 2] = 1e3  # padded frame
    pred[0, :, 2] = -1e3  # padded vertex
    return pred, target, torch.tensor([[True, True, False]]), torch.tensor([[True, True, False]])


def test_mse_is_mean_square_per_coordinate_over_valid_pairs():
    pred, target, vm, fm = _rec_case()
    assert reconstruction_loss(pred, target, vm, fm, "mse").item() == pytest.approx((25 + 0 + 1 + 4) / (3 * 4))


def test_l2_is_mean_distance_per_valid_vertex_frame():
    pred, target, vm, fm = _rec_case()
    assert reconstruction_loss(pred, target, vm, fm, "l2").item() == pytest.approx((5 + 0 + 1 + 2) / 4, rel=1e-6)


def test_l2_gradient_is_finite_at_zero_error_and_zero_on_padding():
    pred, target, vm, fm = _rec_case()
    pred.requires_grad_(True)
    reconstruction_loss(pred, target, vm, fm, "l2").backward()
    g = pred.grad
    assert torch.isfinite(g).all()
    assert torch.count_nonzero(g[0, 2]) == 0 and torch.count_nonzero(g[0, :, 2]) == 0  # padding
    assert torch.count_nonzero(g[0, 0, 1]) == 0  # exact reconstruction: no push
    # d/dp ||p|| / 4 = p / (4 ||p||) at (3, 4, 0)
    assert g[0, 0, 0].tolist() == pytest.approx([3 / 20, 4 / 20, 0.0], rel=1e-5)


def _kl_case():
    """B=2, K=2 chunks, n=2 tokens, C=2. Sample 0: token 1 and chunk 1 padded; its one
    valid position has mu (1, 2), logvar (0, log 2): per channel 0.5 (mu^2 + s^2 - 1 - log s^2)
    = 0.5, 0.5 (4 + 2 - 1 - log 2). Sample 1: no valid position."""
    mu = torch.full((2, 2, 2, 2), 7.0)  # garbage on padding
    logvar = torch.full((2, 2, 2, 2), 5.0)
    mu[0, 0, 0] = torch.tensor([1.0, 2.0])
    logvar[0, 0, 0] = torch.tensor([0.0, math.log(2.0)])
    token_mask = torch.tensor([[True, False], [False, False]])
    chunk_mask = torch.tensor([[True, False], [True, True]])
    per_channel = [0.5, 0.5 * (4 + 2 - 1 - math.log(2.0))]
    return mu, logvar, token_mask, chunk_mask, per_channel


def test_kl_sum_and_mean_reductions():
    mu, logvar, tm, cm, per_channel = _kl_case()
    kl_sum = gaussian_kl(mu, logvar, tm, cm, "sum")
    kl_mean = gaussian_kl(mu, logvar, tm, cm, "mean")
    assert kl_sum.tolist() == pytest.approx([sum(per_channel), 0.0], rel=1e-6)
    assert kl_mean.tolist() == pytest.approx([sum(per_channel) / 2, 0.0], rel=1e-6)


def test_kl_averages_over_valid_positions():
    mu = torch.zeros(1, 2, 1, 3)
    mu[0, 1, 0] = 2.0  # second chunk: KL 0.5 * 4 per channel
    logvar = torch.zeros_like(mu)
    kl = gaussian_kl(mu, logvar, torch.tensor([[True]]), torch.tensor([[True, True]]), "mean")
    assert kl.item() == pytest.approx((0.0 + 2.0) / 2)


def test_kl_of_a_network_output_ignores_its_padding():
    """The one KL (the network has no loss of its own): padded tokens of a real forward pass
    may hold anything, even NaN, and change nothing."""
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2, min_tokens=0)
    b = padded_batch((32, 20))
    with torch.no_grad():
        out = net(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"],
                  frame_mask=b["frame_mask"])
    assert not bool(out.token_mask.all())  # the second sample has padded tokens
    ours = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask, "sum")
    pad = ~out.token_mask[:, None, :, None]
    spoilt = gaussian_kl(out.mu.masked_fill(pad, float("nan")), out.logvar.masked_fill(pad, float("inf")),
                         out.token_mask, out.chunk_mask, "sum")
    assert torch.isfinite(ours).all() and (ours > 0).all()
    torch.testing.assert_close(spoilt, ours, rtol=0, atol=0)


def test_bad_switch_values_are_refused():
    with pytest.raises(ValueError, match="rec_loss must be one of"):
        reconstruction_loss(torch.zeros(1, 1, 1, 3), torch.zeros(1, 1, 1, 3), torch.ones(1, 1, dtype=torch.bool),
                            None, "l1")
    opt = functools.partial(torch.optim.AdamW, lr=1e-3)
    with pytest.raises(ValueError, match="kl_reduction must be one of"):
        VAELitModule(DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2), opt, kl_reduction="avg")


@pytest.mark.parametrize("rec_loss,kl_reduction", [("mse", "sum"), ("l2", "mean"), ("l2", "sum")])
def test_module_losses_follow_the_switches(rec_loss, kl_reduction):
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2)
    m = VAELitModule(net, functools.partial(torch.optim.AdamW, lr=1e-3), kl_weight=0.5,
                     rec_loss=rec_loss, kl_reduction=kl_reduction)
    b = padded_batch()
    with torch.no_grad():
        out = m(b, sample_posterior=False)
        losses = m.losses(b, out)
    rec = reconstruction_loss(out.vertices_rec, b["vertices"], b["vertex_mask"], b["frame_mask"], rec_loss)
    kl = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask, kl_reduction).mean()
    torch.testing.assert_close(losses["rec"], rec)
    torch.testing.assert_close(losses["kl"], kl)
    torch.testing.assert_close(losses["loss"], rec + 0.5 * kl)


def _edge_case():
    """B=2, N=3 slots, T=2 (sample 1's frame 1 padded). Sample 0: a path 0-1-2, sample 1:
    vertices 0-1 real (slot 2 padding) with the edge 0-1, and an edge to the padding slot
    that must not count. Both directions of every edge, as collate writes them."""
    target = torch.randn(2, 2, 3, 3)
    pred = target.clone()
    pred[:, :, :, 0] += 7.0  # a shared translation: every edge vector exact
    pred[0, 0, 1] += torch.tensor([0.0, 3.0, 4.0])  # sample 0, frame 0: vertex 1 off by 5
    pred[1, 0, 0] += torch.tensor([0.0, 0.0, 2.0])  # sample 1, frame 0: vertex 0 off by 2
    pred[1, 1] += 100.0  # padded frame of sample 1 (the translation keeps edges exact, noise not)
    pred[1, 1, 0] += 50.0
    pred[1, :, 2] = -1e3  # padding slot
    pairs = [(0, 1), (1, 2), (3, 4), (4, 5)]  # (4, 5): sample 1's edge to its padding slot
    e = torch.tensor([[a for a, b in pairs] + [b for a, b in pairs], [b for a, b in pairs] + [a for a, b in pairs]])
    vm = torch.tensor([[True, True, True], [True, True, False]])
    fm = torch.tensor([[True, True], [True, False]])
    return pred, target, e, vm, fm


def test_edge_loss_is_the_mean_edge_vector_error_over_valid_frames_and_edges():
    pred, target, e, vm, fm = _edge_case()
    # valid (frame, directed edge) pairs: sample 0: 4 directed edges x 2 frames = 8; sample 1:
    # 2 directed edges (0-1) x 1 frame = 2. Errors: sample 0 frame 0, the 4 edges touching
    # vertex 1 are off by 5; sample 1 frame 0, the 2 directed edges 0-1 by 2.
    want = (4 * 5 + 2 * 2) / 10
    assert edge_loss(pred, target, e, vm, fm).item() == pytest.approx(want, rel=1e-5)


def test_edge_loss_ignores_translations_and_padding_and_has_finite_gradients():
    pred, target, e, vm, fm = _edge_case()
    shifted = target + torch.tensor([1.0, -2.0, 0.5])
    assert edge_loss(shifted, target, e, vm, fm).item() == pytest.approx(0.0, abs=1e-5)
    p = pred.clone().requires_grad_(True)
    edge_loss(p, target, e, vm, fm).backward()
    assert torch.isfinite(p.grad).all()
    assert p.grad[1, 1].abs().max() == 0 and p.grad[1, :, 2].abs().max() == 0  # padded frame / slot
    assert edge_loss(pred, target, e[:, :0], vm, fm).item() == 0.0  # no edges: 0, not NaN


def test_module_adds_the_edge_term_only_when_weighted():
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2)
    opt = functools.partial(torch.optim.AdamW, lr=1e-3)
    b = padded_batch()
    plain = VAELitModule(net, opt, kl_weight=0.5)
    weighted = VAELitModule(net, opt, kl_weight=0.5, edge_weight=2.0)
    with torch.no_grad():
        out = plain(b, sample_posterior=False)
        lp, lw = plain.losses(b, out), weighted.losses(b, out)
    assert "edge" not in lp
    edge = edge_loss(out.vertices_rec, b["vertices"], b["edge_index"], b["vertex_mask"], b["frame_mask"])
    assert edge.item() > 0
    torch.testing.assert_close(lw["edge"], edge)
    torch.testing.assert_close(lw["loss"], lp["loss"] + 2.0 * edge)
    with pytest.raises(ValueError, match="edge_weight"):
        VAELitModule(net, opt, edge_weight=float("nan"))
