import pytest
import torch

from amm_lightning.models.dymesh_vae import PRESETS, DyMeshVAEFlex, VAEOutput
from amm_lightning.modules.losses import gaussian_kl

from model_helpers import make_batch, randomize_zero_init


def _kl(out):
    return gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask)  # per sample (B,)


def run(net, batch, **kw):
    return net(batch["vertices"], batch["vertex_mask"], batch["edge_index"], normals=batch["normals"], **kw)


def sub_batch(batch, b, n):
    """Sample b alone, cropped to its n real vertices."""
    N = batch["vertices"].shape[2]
    e = batch["edge_index"]
    sel = (e[0] >= b * N) & (e[0] < b * N + N)
    return dict(vertices=batch["vertices"][b:b + 1, :, :n], vertex_mask=batch["vertex_mask"][b:b + 1, :n],
                edge_index=e[:, sel] - b * N, normals=batch["normals"][b:b + 1, :n])


@pytest.fixture(scope="module")
def mixed_batch(real_meshes):
    return make_batch([real_meshes["RiggedFigure"], real_meshes["greenman"]], T=32, seed=0)


@pytest.mark.parametrize("impl,affine", [("dense", False), ("sparse", False), ("dense", True)])
def test_padded_batch_matches_single(mixed_batch, impl, affine):
    torch.manual_seed(0)
    net = randomize_zero_init(DyMeshVAEFlex("tiny", plta_impl=impl, plta_block=64, global_affine=affine)).eval()
    with torch.no_grad():
        out = run(net, mixed_batch, sample_posterior=False)
        assert torch.isfinite(out.traj_rec).all() and torch.isfinite(out.mu).all()
        for b, n in enumerate(mixed_batch["vertex_mask"].sum(1).tolist()):
            single = run(net, sub_batch(mixed_batch, b, n), sample_posterior=False)
            k = int(single.token_mask.sum())
            assert torch.equal(out.token_idx[b, :k], single.token_idx[0, :k])
            assert int(out.token_mask[b].sum()) == k
            assert (out.traj_rec[b, :, :n] - single.traj_rec[0]).abs().max() < 1e-5
            assert (out.mu[b, :, :k] - single.mu[0, :, :k]).abs().max() < 1e-5
            assert (out.traj_rec[b, :, n:] == 0).all()


def test_contract_shapes_48_frames(real_meshes):
    batch = make_batch([real_meshes["RiggedFigure"], real_meshes["greenman"]], T=48)
    net = randomize_zero_init(DyMeshVAEFlex("tiny"))
    out = run(net, batch)
    B, T, N, _ = batch["vertices"].shape
    assert isinstance(out, VAEOutput)
    assert out.traj_rec.shape == (B, T, N, 3) and out.vertices_rec.shape == (B, T, N, 3)
    n = out.token_mask.shape[1]
    n_max = int(batch["vertex_mask"].sum(1).max())
    assert n == min(n_max, max(net.min_tokens, round(n_max / 8)))
    for t in (out.mu, out.logvar, out.z):
        assert t.shape == (B, 3, n, 32)
    assert out.v0_latent.shape == (B, n, 32) and out.token_mask.dtype == torch.bool
    assert torch.allclose(out.vertices_rec, batch["vertices"][:, :1] + out.traj_rec)
    kl = _kl(out)
    assert kl.shape == (B,) and torch.isfinite(kl).all()
    (out.traj_rec.square().mean() + kl.mean()).backward()
    # encode / decode split (SGTT path): decode(encode_shape(V0), z) == forward's decode
    net.eval()
    with torch.no_grad():
        o = run(net, batch, sample_posterior=False)
        enc = net.encode(batch["vertices"], batch["vertex_mask"], batch["edge_index"], batch["normals"])
        assert torch.allclose(net.decode(enc, enc.mu, 48), o.traj_rec, atol=1e-6)
        shape = net.encode_shape(batch["vertices"][:, 0], batch["vertex_mask"], batch["edge_index"], batch["normals"])
        assert torch.allclose(shape.v0_latent, o.v0_latent, atol=1e-5)
        assert torch.allclose(net.decode(shape, o.mu), o.traj_rec, atol=1e-5)  # 3 chunks -> 48 frames


def test_normals_from_faces_and_frame_mask(real_meshes):
    batch = make_batch([real_meshes["greenman"]], T=32)
    net = randomize_zero_init(DyMeshVAEFlex("tiny")).eval()
    with torch.no_grad():
        a = run(net, batch, sample_posterior=False)
        b = net(batch["vertices"], batch["vertex_mask"], batch["edge_index"], faces=batch["faces"],
                sample_posterior=False)
        assert (a.traj_rec - b.traj_rec).abs().max() < 1e-4
        fm = torch.ones(1, 32, dtype=torch.bool)
        fm[:, 16:] = False
        c = run(net, batch, frame_mask=fm, sample_posterior=False)
        assert c.chunk_mask.tolist() == [[True, False]]
        assert torch.isfinite(_kl(c)).all()


# the decoder options vae_demo trains with (conf/experiment/vae_demo.yaml) go through bf16 too:
# the MLS head's sparse product once failed in backward under autocast
BF16_CASES = {"dense": dict(plta_impl="dense"), "sparse": dict(plta_impl="sparse"),
              "demo_decoder": dict(plta_impl="sparse", mls_head=True, chunk_role=True, traj_bands=2,
                                   traj_freq=0.25, logvar_init=-6.0),
              "global_affine": dict(plta_impl="sparse", mls_head=True, global_affine=True)}


@pytest.mark.parametrize("case", list(BF16_CASES))
def test_bf16_autocast(mixed_batch, case):
    net = randomize_zero_init(DyMeshVAEFlex("tiny", plta_block=64, **BF16_CASES[case]))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = run(net, mixed_batch)
        loss = out.traj_rec.float().square().mean() + _kl(out).mean()
    assert torch.isfinite(out.traj_rec).all() and torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_gradient_checkpointing_same_grads(mixed_batch):
    torch.manual_seed(0)
    net = randomize_zero_init(DyMeshVAEFlex("tiny"))
    grads = []
    for ckpt in (False, True):
        net.grad_checkpoint = ckpt
        net.zero_grad()
        torch.manual_seed(1)
        out = run(net, mixed_batch)
        (out.traj_rec.square().mean() + _kl(out).mean()).backward()
        grads.append([p.grad.clone() for p in net.parameters()])
    for g0, g1 in zip(*grads):
        assert torch.allclose(g0, g1, atol=1e-6, rtol=1e-5)


ABLATIONS = {
    # Tab. ablation_hybrid: (a) Flex, (b) PLTA, (c) V_nor, (d) TDGW
    "baseline": dict(chunking="holistic", neighbourhood="one_ring", normal_mode="none", tdgw=False),
    "flex_only": dict(chunking="chunk", neighbourhood="one_ring", normal_mode="none", tdgw=False),
    "plta_only": dict(chunking="holistic", neighbourhood="plta", normal_mode="none"),
    "vnor_only": dict(chunking="holistic", neighbourhood="one_ring", normal_mode="enc2"),
    "flex_tdgw": dict(chunking="chunk", neighbourhood="one_ring", normal_mode="none", tdgw=True),
    "M2": dict(neighbourhood="plta", normal_mode="none", tdgw=False),
    "M3": dict(neighbourhood="plta", normal_mode="enc2", tdgw=False),
    "full": dict(),
    # Tab. chunk (holistic width), Tab. normal_pe
    "no_chunk_512": dict(chunking="holistic", width=64),
    "enc1": dict(normal_mode="enc1"), "enc3": dict(normal_mode="enc3"),
    "no_neighbourhood": dict(neighbourhood="none"),
    # Tab. plta
    **{f"l_hop_{l}": dict(l_hop=l) for l in range(6)},
    **{f"gamma_{g}": dict(gamma=g) for g in (0.3, 0.7, 1.0)},
    "gamma_learn": dict(gamma_learnable=True),
    "fps_count": dict(fps_count=16),
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_ablation_switch_runs(real_meshes, name):
    batch = make_batch([real_meshes["greenman"]], T=32)
    net = DyMeshVAEFlex("tiny", holistic_frames=64, **ABLATIONS[name])
    out = run(net, batch)
    assert out.traj_rec.shape == batch["vertices"].shape and torch.isfinite(out.traj_rec).all()
    (out.traj_rec.square().mean() + _kl(out).mean()).backward()


def test_presets_build():
    for name, size in PRESETS.items():
        net = DyMeshVAEFlex(name)
        assert net.width == size["width"] and len(net.dec) == size["dec_blocks"]
    paper = DyMeshVAEFlex("paper")
    assert len(paper.plta) == 2 and paper.head.out_features == 72 and paper.latent_dim == 32


def test_zero_init_starts_at_rest_pose(mixed_batch):
    """Head and residual output projections start at zero: the untrained model predicts
    no motion (vertices_rec == frame 0) and every block starts as the identity."""
    net = DyMeshVAEFlex("tiny")
    assert net.zero_init_layers() == [net.head]
    for lin in net.zero_init_layers():
        assert lin.weight.abs().max() == 0 and lin.bias.abs().max() == 0
    assert net.head in net.zero_init_layers()
    out = run(net, mixed_batch)
    assert out.traj_rec.abs().max() == 0
    assert torch.equal(out.vertices_rec, mixed_batch["vertices"][:, :1].expand_as(out.vertices_rec))
    # training still reaches every layer: the head gets a gradient at step 0
    out.traj_rec.sum().backward()
    assert net.head.weight.grad is not None and net.head.weight.grad.abs().sum() > 0
    # opt-in DiT-style variant: residual branches start as the identity too
    res = DyMeshVAEFlex("tiny", zero_init="residual")
    assert len(res.zero_init_layers()) > 1
    assert all(lin.weight.abs().max() == 0 for lin in res.zero_init_layers())
    assert run(res, mixed_batch).traj_rec.abs().max() == 0
    assert DyMeshVAEFlex("tiny", zero_init="none").head.weight.abs().max() > 0


@pytest.mark.parametrize("impl", ["dense", "sparse"])
def test_cached_plan_matches_explicit_hop(mixed_batch, impl):
    """The per-sample topology cache gives the same output as bands passed as hop=."""
    from amm_lightning.models.topology import TOPOLOGY_CACHE

    torch.manual_seed(0)
    net = randomize_zero_init(DyMeshVAEFlex("tiny", plta_impl=impl, plta_block=64)).eval()
    B, _, N, _ = mixed_batch["vertices"].shape
    hop = net.compute_hop_bands(mixed_batch["edge_index"], B * N)
    with torch.no_grad():
        a = run(net, mixed_batch, sample_posterior=False, hop=hop)
        TOPOLOGY_CACHE.clear()
        b = run(net, mixed_batch, sample_posterior=False)  # miss: builds and caches
        hits = TOPOLOGY_CACHE.hits
        c = run(net, mixed_batch, sample_posterior=False)  # hit
    assert TOPOLOGY_CACHE.hits == hits + B
    assert (a.traj_rec - b.traj_rec).abs().max() < 1e-5
    assert torch.equal(b.traj_rec, c.traj_rec)


def test_lean_mlp_matches_plain():
    """attention.MLP's memory-lean backward (gelu recomputed) == autograd of the plain graph."""
    from amm_lightning.models.attention import MLP

    torch.manual_seed(0)
    mlp = MLP(8, 4.0).double()
    x = torch.randn(3, 5, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: mlp(t), (x,))
    y = mlp(x)
    ref = mlp.fc2(mlp.act(mlp.fc1(x)))
    g = torch.randn_like(y)
    a = torch.autograd.grad(y, [x] + list(mlp.parameters()), g)
    b = torch.autograd.grad(ref, [x] + list(mlp.parameters()), g)
    assert torch.allclose(y, ref) and all(torch.allclose(u, v) for u, v in zip(a, b))


def test_lean_point_embed_matches_plain():
    """PointEmbed's recomputing backward (input without grad) == autograd of the plain graph."""
    from amm_lightning.models.embedding import PointEmbed

    torch.manual_seed(0)
    pe = PointEmbed(6, 4, 16).double()
    x = torch.randn(2, 7, 6, dtype=torch.float64)
    y = pe(x)
    ref = pe.proj(pe.fourier(x))
    g = torch.randn_like(y)
    a = torch.autograd.grad(y, list(pe.parameters()), g)
    b = torch.autograd.grad(ref, list(pe.parameters()), g)
    assert torch.allclose(y, ref) and all(torch.allclose(u, v) for u, v in zip(a, b))


def test_lean_norm_linear_matches_plain():
    """norm_linear's recomputing backward == autograd of lin(norm(x)) (all five gradients)."""
    import torch.nn as nn

    from amm_lightning.models.attention import norm_linear

    torch.manual_seed(0)
    norm, lin = nn.LayerNorm(8).double(), nn.Linear(8, 5).double()
    with torch.no_grad():
        norm.weight.add_(torch.randn(8, dtype=torch.float64) * 0.3)
        norm.bias.add_(torch.randn(8, dtype=torch.float64) * 0.3)
    x = torch.randn(2, 6, 8, dtype=torch.float64, requires_grad=True)
    params = [x, norm.weight, norm.bias, lin.weight, lin.bias]
    assert torch.autograd.gradcheck(lambda t: norm_linear(norm, lin, t), (x,))
    y, ref = norm_linear(norm, lin, x), lin(norm(x))
    g = torch.randn_like(y)
    a, b = torch.autograd.grad(y, params, g), torch.autograd.grad(ref, params, g)
    assert torch.allclose(y, ref) and all(torch.allclose(u, v) for u, v in zip(a, b))


def test_edges_into_padding_are_a_clear_error(mixed_batch):
    """An edge list that reaches a padded slot is a malformed batch: say so, by sample."""
    vm = mixed_batch["vertex_mask"].clone()
    b = int(vm.sum(1).argmax())
    last = int(vm[b].sum()) - 1
    vm[b, last] = False  # the slot still has edges in edge_index
    net = DyMeshVAEFlex("tiny")
    with pytest.raises(ValueError, match=f"sample {b} references vertex slot {last}"):
        run(net, dict(mixed_batch, vertex_mask=vm))


def cube_mesh():
    """8 vertices, 12 triangles (the smallest closed mesh the token floor must not starve)."""
    import numpy as np

    from amm_lightning.geometry import one_ring_edges, vertex_normals_np

    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int64)
    return dict(v=v, f=f, edges=one_ring_edges(f, 8), normals=vertex_normals_np(v, f))


def test_token_floor(real_meshes):
    """Issue 9: n = min(N, max(min_tokens, round(N / 8))) per sample (default floor 512);
    a padded batch mixes per-sample counts through token_mask; fps_count mode unchanged."""
    assert DyMeshVAEFlex("tiny").min_tokens == 512
    torch.manual_seed(0)
    cube, cesium = cube_mesh(), real_meshes["CesiumMan"]  # 8 and 2338 vertices
    with torch.no_grad():
        out = run(randomize_zero_init(DyMeshVAEFlex("tiny")).eval(), make_batch([cube]))
        assert out.token_mask.shape == (1, 8) and out.token_mask.all()  # min(N, 512): every vertex
        assert sorted(out.token_idx[0].tolist()) == list(range(8))
        out = run(randomize_zero_init(DyMeshVAEFlex("tiny")).eval(), make_batch([cesium]))
        assert out.token_mask.shape == (1, 512) and out.token_mask.all()  # 2338 / 8 = 292 < floor
        # above the floor the ratio rule applies; padded batch: per-sample counts, no NaN
        net = randomize_zero_init(DyMeshVAEFlex("tiny", min_tokens=64)).eval()
        batch = make_batch([cube, cesium], T=32)
        out = run(net, batch)
    assert out.token_mask.sum(1).tolist() == [8, 292] and out.token_mask.shape == (2, 292)
    assert out.mu.shape == (2, 2, 292, 32)
    for t in (out.traj_rec, out.mu, out.logvar, out.v0_latent, _kl(out)):
        assert torch.isfinite(t).all()
    assert batch["vertex_mask"][0, out.token_idx[0]].all()  # filler tokens are real vertices
    assert (out.traj_rec[0, :, 8:] == 0).all()
    # fixed-count mode ignores the floor
    with torch.no_grad():
        out = run(DyMeshVAEFlex("tiny", fps_count=16), batch)
    assert out.token_mask.sum(1).tolist() == [8, 16]
    with pytest.raises(ValueError, match="min_tokens"):
        DyMeshVAEFlex("tiny", min_tokens=-1)


@pytest.mark.parametrize("kw, msg", [
    (dict(width=30), "width=30 is not divisible by num_heads=8"),  # paper preset: 8 heads
    (dict(preset="tiny", num_heads=3), "width=32 is not divisible by num_heads=3"),
    (dict(preset="tiny", plta_heads=5), "width=32 is not divisible by plta_heads=5"),
    (dict(preset="tiny", num_heads=0), "num_heads must be a positive integer"),
])
def test_width_heads_mismatch_is_a_build_error(kw, msg):
    """Issue 10: caught when the network is built, naming the keywords (not deep in a view)."""
    with pytest.raises(ValueError, match=msg):
        DyMeshVAEFlex(**kw)


def _paired(switch: dict, seed: int = 0):
    """Default net and the switched one with the default's weights (where names match)."""
    torch.manual_seed(seed)
    ref = randomize_zero_init(DyMeshVAEFlex("tiny")).eval()
    net = DyMeshVAEFlex("tiny", **switch).eval()
    missing, unexpected = net.load_state_dict(ref.state_dict(), strict=False)
    assert not missing  # the switch only ever removes parts
    return ref, net, set(unexpected)


def _capture(module, store, key, what="input"):
    def hook(mod, args, out):
        store[key] = (args[0] if what == "input" else out).detach().clone()
    return module.register_forward_hook(hook)


def test_switch_plta_mlp(mixed_batch):
    """plta_mlp=False removes exactly the PLTA blocks' MLPs (paper: attention + residual)."""
    ref, net, removed = _paired(dict(plta_mlp=False))
    assert removed == {k for k in ref.state_dict() if k.startswith("plta.") and (".mlp." in k or ".norm2." in k)}
    assert removed and all(b.mlp is None for b in net.plta)
    with torch.no_grad():
        assert (run(ref, mixed_batch, sample_posterior=False).traj_rec
                - run(net, mixed_batch, sample_posterior=False).traj_rec).abs().max() > 1e-6
        for blk in ref.plta:  # an MLP that adds nothing == no MLP
            blk.mlp.fc2.weight.zero_()
            blk.mlp.fc2.bias.zero_()
        a, b = run(ref, mixed_batch, sample_posterior=False), run(net, mixed_batch, sample_posterior=False)
    assert torch.allclose(a.traj_rec, b.traj_rec, atol=1e-6) and torch.allclose(a.mu, b.mu, atol=1e-6)


def test_switch_dec_cross_residual(mixed_batch):
    """dec_cross_residual=False drops exactly the query-feature residual of the final cross-attention."""
    ref, net, removed = _paired(dict(dec_cross_residual=False))
    assert not removed
    got = {}
    hooks = [_capture(ref.dec_cross, got, "ref", "output"), _capture(net.dec_cross, got, "net", "output"),
             ref.dec_cross.register_forward_hook(lambda m, args, out: got.__setitem__("vert", args[0].detach()))]
    with torch.no_grad():
        a, b = run(ref, mixed_batch, sample_posterior=False), run(net, mixed_batch, sample_posterior=False)
    for h in hooks:
        h.remove()
    assert torch.allclose(got["ref"] - got["net"], got["vert"].unsqueeze(1).expand_as(got["ref"]), atol=1e-5)
    assert torch.equal(a.mu, b.mu) and not torch.allclose(a.traj_rec, b.traj_rec)


@pytest.mark.parametrize("switch, norm, head, same, differs", [
    ("kl_head_norm", "traj_norm", "to_moments", "v0_latent", "mu"),
    ("v0_latent_norm", "v0_norm", "to_v0_latent", "mu", "v0_latent"),
    ("out_head_norm", "head_norm", "head", "mu", "traj_rec"),
])
def test_switch_head_norms(mixed_batch, switch, norm, head, same, differs):
    """Each LayerNorm switch removes exactly that norm: its head then sees the norm's input."""
    ref, net, removed = _paired({switch: False})
    assert removed == {f"{norm}.weight", f"{norm}.bias"}
    assert isinstance(getattr(net, norm), torch.nn.Identity)
    got = {}
    hooks = [_capture(getattr(ref, norm), got, "norm_in"), _capture(getattr(net, head), got, "head_in")]
    with torch.no_grad():
        a, b = run(ref, mixed_batch, sample_posterior=False), run(net, mixed_batch, sample_posterior=False)
    for h in hooks:
        h.remove()
    assert torch.allclose(got["norm_in"], got["head_in"], atol=1e-6)
    assert torch.allclose(getattr(a, same), getattr(b, same), atol=1e-6)
    assert not torch.allclose(getattr(a, differs), getattr(b, differs), atol=1e-4)


def test_learnable_gamma_loads_old_weights():
    """Checkpoints that stored the band weights themselves load into exp(theta)."""
    net = DyMeshVAEFlex("tiny", gamma_learnable=True)
    sd = net.state_dict()
    w = torch.tensor([1.0, 0.6, 0.4, 0.3, 0.2])
    for k in [k for k in sd if k.endswith("band_log_weight")]:
        sd[k[:-len("band_log_weight")] + "band_weight"] = w
        del sd[k]
    net.load_state_dict(sd)
    assert all(torch.allclose(b.attn.band_weights(), w) for b in net.plta)
    with pytest.raises(ValueError, match="gamma must be > 0"):
        DyMeshVAEFlex("tiny", gamma=-0.5)


def test_global_affine_head_decodes_the_rigid_motion_it_encodes(mixed_batch):
    """global_affine: with the per-vertex head at zero, the decoder's output is exactly
    (A_t - I) V0 + b_t for the affine map the head's bias holds; a rotation keeps every edge."""
    net = DyMeshVAEFlex("tiny", global_affine=True).eval()
    assert net.affine_head in net.zero_init_layers()
    assert run(net, mixed_batch).traj_rec.abs().max() == 0  # zero-init: no motion
    L_C = net.L_C
    ang = torch.linspace(0.0, 1.2, L_C)  # a turn about y per chunk frame, and a lift
    c, s = ang.cos(), ang.sin()
    R = torch.zeros(L_C, 3, 3)
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    b = torch.stack([torch.zeros(L_C), 0.1 * ang, torch.zeros(L_C)], dim=-1)  # (L_C, 3)
    p = torch.cat([R - torch.eye(3), b[:, :, None]], dim=-1)  # (L_C, 3, 4)
    with torch.no_grad():
        net.affine_head.bias.copy_(p.reshape(-1))
        out = net(mixed_batch["vertices"][:, :16], mixed_batch["vertex_mask"], mixed_batch["edge_index"],
                  normals=mixed_batch["normals"], sample_posterior=False)  # 16 frames: one chunk
    v0 = mixed_batch["vertices"][:, 0]  # (B, N, 3)
    want = torch.einsum("fij,bnj->bfni", R, v0) + b[None, :, None] - v0[:, None]  # (B, L_C, N, 3)
    vm = mixed_batch["vertex_mask"][:, None, :, None]
    # a chunk's last 16 of its 24 frames are the sequence's 16 (models/chunking.py)
    torch.testing.assert_close(out.traj_rec, want[:, L_C - 16:] * vm, atol=1e-5, rtol=1e-5)
    e = mixed_batch["edge_index"]
    flat = out.vertices_rec.permute(1, 0, 2, 3).reshape(16, -1, 3)  # (T, B*N, 3)
    lengths = (flat[:, e[0]] - flat[:, e[1]]).norm(dim=-1)  # (T, E)
    torch.testing.assert_close(lengths, lengths[:1].expand_as(lengths), atol=1e-5, rtol=1e-5)


def test_chunk_role_pins_frame_0_and_tells_the_first_chunk_from_later_ones(mixed_batch):
    """chunk_role: frame 0 of the reconstruction is the rest pose exactly; the later-chunk
    embedding changes only the frames that later chunks decode (frames >= L_S - L_O), the
    first chunk's own frames stay as they were; off, frame 0 is whatever the decoder says."""
    torch.manual_seed(0)
    vb = mixed_batch  # 32 frames: two chunks
    kw = dict(vertices=vb["vertices"], vertex_mask=vb["vertex_mask"], edge_index=vb["edge_index"],
              normals=vb["normals"], sample_posterior=False)
    net = randomize_zero_init(DyMeshVAEFlex("tiny", chunk_role=True)).eval()
    off = randomize_zero_init(DyMeshVAEFlex("tiny", chunk_role=False)).eval()
    with torch.no_grad():
        assert off(**kw).traj_rec[:, 0].abs().max() > 0
        before = net(**kw).traj_rec
        assert before[:, 0].abs().max() == 0
        net.chunk_role_embed[1].normal_()
        after = net(**kw).traj_rec
    first_only = net.L_S - (net.L_C - net.L_S)  # frames 0..7: the first chunk alone
    torch.testing.assert_close(after[:, :first_only], before[:, :first_only])
    assert (after[:, first_only:] - before[:, first_only:]).abs().max() > 1e-4
