"""models/mls.py: moving-least-squares token -> vertex interpolation, against exact answers."""

import pytest
import torch

from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.models.mls import mls_apply, mls_matrix, mls_weights


def interp(values, idx, phi):
    return mls_apply(values, mls_matrix(idx, phi, values.shape[1]), idx.shape[1])

from model_helpers import make_batch, randomize_zero_init


def _sphere(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return (x / x.norm(dim=-1, keepdim=True)).float()


def test_affine_fields_are_reproduced_exactly_on_a_curved_surface():
    """Token offsets A p + c interpolate to A x + c at every vertex (a plain normalised
    weighted blend of the same offsets shrinks towards the surface's inside)."""
    rest = _sphere(600)[None]  # (1, N, 3) on the unit sphere
    tok = rest[:, :150]
    mask = torch.ones(1, 150, dtype=torch.bool)
    ang = 1.3
    A = torch.tensor([[ang, 0.2, 0.0], [-0.4, 0.1, 0.3], [0.0, 0.5, -0.2]])
    c = torch.tensor([0.1, -0.2, 0.3])
    idx, phi = mls_weights(rest, tok, mask, k=12)
    out = interp(tok @ A.T + c, idx, phi)  # (1, N, 3)
    want = rest @ A.T + c
    assert (out - want).abs().max() < 5e-3 * A.abs().max()
    w = phi.new_ones(phi.shape) / phi.shape[-1]  # a plain blend of the same neighbours
    blend = interp(tok @ A.T + c, idx, w)
    assert (blend - want).abs().max() > 10 * (out - want).abs().max()
    assert torch.allclose(phi.sum(-1), torch.ones(1, 600), atol=1e-4)  # partition of unity


def test_weights_and_product_stay_fp32_under_bf16_autocast():
    """bf16-mixed training: the weights must equal the fp32 ones (the 3 x 3 covariances in bf16
    came out singular: a LinAlgError mid-training), and the product's backward must run."""
    rest = _sphere(600)[None]
    tok, mask = rest[:, :150], torch.ones(1, 150, dtype=torch.bool)
    idx, phi = mls_weights(rest, tok, mask, k=12)
    values = torch.randn(1, 150, 6, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        idx_b, phi_b = mls_weights(rest, tok, mask, k=12)
        out = interp(values.to(torch.bfloat16), idx_b, phi_b)
    assert phi_b.dtype == torch.float32 and torch.equal(idx_b, idx) and torch.equal(phi_b, phi)
    out.float().square().sum().backward()
    assert values.grad is not None and torch.isfinite(values.grad).all()


def test_padded_tokens_get_no_weight_and_flat_neighbourhoods_stay_finite():
    g = torch.Generator().manual_seed(1)
    plane = torch.cat([torch.rand(1, 200, 2, generator=g), torch.zeros(1, 200, 1)], -1)  # z = 0
    tok = torch.cat([plane[:, :40], torch.full((1, 10, 3), 1e6)], 1)  # 10 padded tokens far away
    mask = torch.tensor([[True] * 40 + [False] * 10])
    idx, phi = mls_weights(plane, tok, mask, k=8)
    assert torch.isfinite(phi).all()
    assert not (idx >= 40).any() or phi[idx >= 40].abs().max() == 0
    vals = torch.cat([tok[:, :40, :2] * 2.0, torch.full((1, 10, 2), float("nan"))], 1)
    vals = torch.where(mask[..., None], vals, torch.zeros(()))  # padding zeroed as the decoder's
    out = interp(vals, idx, phi)
    assert (out - plane[..., :2] * 2.0).abs().max() < 1e-3  # the ridge: ~1e-4 of the spread
    # NaN in padded vertex rows stays there: the real rows are unchanged and nothing is NaN
    dirty = torch.cat([plane, torch.full((1, 5, 3), float("nan"))], 1)
    idx2, phi2 = mls_weights(dirty, tok, mask, k=8)
    assert torch.isfinite(phi2).all() and torch.equal(phi2[:, :200], mls_weights(plane, tok, mask, k=8)[1])
    # every token on one point (duplicated vertices): finite, and the point's offset everywhere
    same = torch.zeros(1, 20, 3)
    idx, phi = mls_weights(plane, same, torch.ones(1, 20, dtype=torch.bool), k=8)
    assert torch.isfinite(phi).all()
    assert torch.allclose(interp(torch.ones(1, 20, 2), idx, phi), torch.ones(1, 200, 2), atol=1e-4)
    # fewer real tokens than neighbours: still a partition of unity over the real ones
    idx, phi = mls_weights(plane, tok[:, :3], mask[:, :3], k=8)
    assert idx.shape[-1] == 3 and torch.allclose(phi.sum(-1), torch.ones(1, 200), atol=1e-4)


@pytest.fixture(scope="module")
def batch(real_meshes):
    return make_batch([real_meshes["RiggedFigure"], real_meshes["greenman"]], T=32, seed=0)


def test_vae_mls_head_decodes_a_token_affine_motion_exactly(batch):
    """mls_head with the per-vertex head at zero: a bias-only MLS head (every token offset
    by the same shift) moves every real vertex by that shift; the switch is zero-init and
    padded samples match their single runs."""
    torch.manual_seed(0)
    net = DyMeshVAEFlex("tiny", mls_head=True).eval()
    assert net.mls_head in net.zero_init_layers()
    run = dict(vertices=batch["vertices"], vertex_mask=batch["vertex_mask"], edge_index=batch["edge_index"],
               normals=batch["normals"], sample_posterior=False)
    with torch.no_grad():
        assert net(**run).traj_rec.abs().max() == 0
        shift = torch.linspace(0, 0.5, net.L_C)[:, None] * torch.tensor([0.0, 1.0, 0.2])  # (L_C, 3)
        net.mls_head.bias.copy_(shift.reshape(-1))
        out = net(**run).traj_rec  # (B, 32, N, 3)
    vm = batch["vertex_mask"][:, None, :, None]
    from amm_lightning.models.chunking import tdgw_blend
    want = tdgw_blend(shift[None, None, :, None, :].expand(2, 2, -1, batch["vertices"].shape[2], -1), 32,
                      tdgw=net.tdgw, L_S=net.L_S)
    torch.testing.assert_close(out, want * vm, atol=1e-5, rtol=1e-5)


def test_vae_mls_head_padded_batch_matches_single(batch):
    torch.manual_seed(0)
    net = randomize_zero_init(DyMeshVAEFlex("tiny", mls_head=True)).eval()
    with torch.no_grad():
        out = net(batch["vertices"], batch["vertex_mask"], batch["edge_index"], batch["normals"],
                  sample_posterior=False).traj_rec
        for b, n in enumerate(batch["vertex_mask"].sum(1).tolist()):
            e = batch["edge_index"]
            N = batch["vertices"].shape[2]
            sel = (e[0] >= b * N) & (e[0] < b * N + N)
            one = net(batch["vertices"][b:b + 1, :, :n], batch["vertex_mask"][b:b + 1, :n], e[:, sel] - b * N,
                      batch["normals"][b:b + 1, :n], sample_posterior=False).traj_rec
            assert (out[b, :, :n] - one[0]).abs().max() < 1e-5
            assert (out[b, :, n:] == 0).all()
    with pytest.raises(ValueError, match="mls_neighbours must be an integer >= 1"):
        DyMeshVAEFlex("tiny", mls_head=True, mls_neighbours=0)
    # gradients reach the MLS head in training
    net.train()
    o = net(batch["vertices"], batch["vertex_mask"], batch["edge_index"], batch["normals"])
    o.traj_rec.square().mean().backward()
    assert net.mls_head.weight.grad.abs().sum() > 0
