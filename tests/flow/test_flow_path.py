"""The rectified-flow path and masked loss."""

import torch

from amm_lightning.flow import flow_loss, interpolate, latent_mask, velocity_target


def test_path_endpoints_and_target():
    g = torch.Generator().manual_seed(0)
    z, eps = torch.randn(3, 2, 5, 4, generator=g), torch.randn(3, 2, 5, 4, generator=g)
    torch.testing.assert_close(interpolate(z, eps, torch.zeros(3)), z)
    torch.testing.assert_close(interpolate(z, eps, torch.ones(3)), eps)
    t = torch.tensor([0.2, 0.5, 0.9])
    zt = interpolate(z, eps, t)
    torch.testing.assert_close(zt[1], 0.5 * z[1] + 0.5 * eps[1])
    # the target is the constant velocity that carries Z_t back to Z: Z_t + t v = Z
    v = velocity_target(z, eps)
    torch.testing.assert_close(zt + t.view(-1, 1, 1, 1) * v, z)


def test_loss_zero_for_oracle_and_positive_otherwise():
    g = torch.Generator().manual_seed(1)
    z, eps = torch.randn(2, 3, 6, 32, generator=g), torch.randn(2, 3, 6, 32, generator=g)
    target = velocity_target(z, eps)
    oracle = lambda zt, t: z - eps  # a "network" that returns exactly Z - eps
    t = torch.rand(2, generator=g)
    assert flow_loss(oracle(interpolate(z, eps, t), t), target).item() < 1e-12
    assert flow_loss(torch.zeros_like(target), target).item() > 0.5


def test_masked_loss_ignores_padding_even_nan():
    g = torch.Generator().manual_seed(2)
    target = torch.randn(2, 3, 4, 8, generator=g)
    pred = target + 1.0  # error exactly 1 per element everywhere
    token_mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    chunk_mask = torch.tensor([[True, True, False], [True, True, True]])
    mask = latent_mask(token_mask, chunk_mask)
    assert mask.shape == (2, 3, 4)
    pred[~mask] = float("nan")  # padding may hold garbage
    loss = flow_loss(pred, target, mask)
    torch.testing.assert_close(loss, torch.tensor(1.0))
    per = flow_loss(pred, target, mask, reduction="per_sample")
    torch.testing.assert_close(per, torch.ones(2))
    # a fully masked batch gives 0, not NaN
    assert flow_loss(pred, target, torch.zeros(2, 3, 4, dtype=torch.bool)).item() == 0.0
