import math

import numpy as np
import pytest
import torch

from amm_lightning.models.embedding import VertexEmbed
from amm_lightning.models.hop_bands import hop_bands
from amm_lightning.models.plta import PLTAAttention, PLTABlock
from amm_lightning.models.topology import build_plan

from model_helpers import make_batch


def paper_formula(x, layer, edges_flat, N, vmask, l_hop, gamma, eps=1e-9):
    """Literal dense formula of the paper per sample: softmax(QK^T/sqrt(d) + log(Adj + eps)) V,
    Adj from brute-force BFS distances (scipy), padding excluded."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import shortest_path

    B = x.shape[0]
    M = B * N
    A = sp.csr_matrix((np.ones(edges_flat.shape[1]), (edges_flat[0], edges_flat[1])), shape=(M, M))
    D = torch.from_numpy(shortest_path(A, unweighted=True, directed=False))
    h = layer.norm(x)
    q, k, v = layer.qkv(h).chunk(3, dim=-1)
    outs = []
    for b in range(B):
        n = int(vmask[b].sum())
        d = D[b * N:b * N + n, b * N:b * N + n]
        adj = torch.zeros_like(d)
        adj[d <= 1] = 1.0
        for l in range(1, l_hop + 1):
            adj[(d > 2 ** (l - 1)) & (d <= 2 ** l)] = gamma ** l
        s = q[b, :n] @ k[b, :n].T / math.sqrt(q.shape[-1]) + torch.log(adj + eps).to(q.dtype)
        o = x[b, :n] + layer.proj(torch.softmax(s, -1) @ v[b, :n])
        outs.append(o)
    return outs


@pytest.fixture(scope="module")
def cesium_setup(real_meshes):
    torch.manual_seed(0)
    m = real_meshes["CesiumMan"]
    batch = make_batch([m])
    emb = VertexEmbed(32, 8, "enc2")
    with torch.no_grad():
        x = emb(batch["vertices"][:, 0], batch["normals"])  # (1, N, 32)
    N = x.shape[1]
    hb = hop_bands(batch["edge_index"], N, 4)
    return batch, x, hb


def test_dense_matches_paper_formula(cesium_setup, real_meshes):
    batch, x, hb = cesium_setup
    torch.manual_seed(1)
    layer = PLTAAttention(32, num_heads=1, l_hop=4, gamma=0.5).double()
    x = x.double()
    plan = build_plan(hb, batch["vertex_mask"], "dense")
    with torch.no_grad():
        out = layer(x, plan)
        ref = paper_formula(x, layer, batch["edge_index"].numpy(), x.shape[1], batch["vertex_mask"], 4, 0.5)
    assert torch.allclose(out[0], ref[0], atol=1e-10)


@pytest.mark.parametrize("threads", [1, 7])
def test_dense_sdpa_matches_formula_padded_batch(real_meshes, monkeypatch, threads):
    """The fused-SDPA dense path (fp32, float log-weight bias as attn_mask) equals the
    literal formula per sample within 1e-5 in a padded batch, also with its query rows
    cut into extra batch items (threads=7: 7 groups at B=1, 4 at B=2)."""
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    torch.manual_seed(5)
    batch = make_batch([real_meshes["RiggedFigure"], real_meshes["robot"], real_meshes["greenman"]])
    B, _, N, _ = batch["vertices"].shape
    hb = hop_bands(batch["edge_index"], B * N, 4)
    layer = PLTAAttention(16, num_heads=1, l_hop=4, gamma=0.5)
    m = batch["vertex_mask"]
    for sel in ([0, 1, 2], [1]):  # B = 3, and B = 1 (the case that gets split)
        x = torch.randn(len(sel), N, 16)
        sub = m[sel]
        keep = torch.cat([torch.arange(N) + b * N for b in sel])
        e = batch["edge_index"]
        ok = torch.isin(e[0], keep)
        remap = torch.full((B * N,), -1, dtype=torch.long)
        remap[keep] = torch.arange(keep.numel())
        edges = remap[e[:, ok]]
        plan = build_plan(hop_bands(edges, len(sel) * N, 4), sub, "dense")
        with torch.no_grad():
            out = layer(x, plan)
            ref = paper_formula(x, layer, edges.numpy(), N, sub, 4, 0.5)
        assert torch.isfinite(out).all()
        for b in range(len(sel)):
            n = int(sub[b].sum())
            assert (out[b, :n] - ref[b]).abs().max() <= 1e-5


def test_dense_sdpa_query_groups_exact():
    """Query groups as batch items: same output and gradients (q, k, v, bias) as one call."""
    from amm_lightning.models.plta import dense_sdpa

    torch.manual_seed(6)
    for B, H, N in ((1, 1, 37), (2, 2, 33)):
        q, k, v = (torch.randn(B, H, N, 8, dtype=torch.float64, requires_grad=True) for _ in range(3))
        bias = torch.randn(B, 1, N, N, dtype=torch.float64, requires_grad=True)
        ref = dense_sdpa(q, k, v, bias, splits=1)
        g = torch.randn_like(ref)
        gref = torch.autograd.grad(ref, [q, k, v, bias], g)
        for splits in (2, 5, N + 3):
            out = dense_sdpa(q, k, v, bias, splits=splits)
            gout = torch.autograd.grad(out, [q, k, v, bias], g)
            assert torch.allclose(out, ref, atol=1e-12)
            assert all(torch.allclose(a, b, atol=1e-12) for a, b in zip(gout, gref))


@pytest.mark.parametrize("heads", [1, 4])
def test_sparse_matches_dense_on_real_mesh(cesium_setup, heads):
    batch, x, hb = cesium_setup
    torch.manual_seed(2)
    blk = PLTABlock(32, 2.0, num_heads=heads, l_hop=4, gamma=0.5)
    with torch.no_grad():
        dense = blk(x, build_plan(hb, batch["vertex_mask"], "dense"))
        sparse = blk(x, build_plan(hb, batch["vertex_mask"], "sparse", block_size=128))
        blocked = blk(x, build_plan(hb, batch["vertex_mask"], "sparse", block_size=300, skip_far=False))
    # skipping the far field (weight eps) stays within 1e-4 of the dense formula
    assert (sparse - dense).abs().max().item() <= 1e-4
    assert (blocked - dense).abs().max().item() <= 1e-5


def test_sparse_matches_dense_padded_batch(real_meshes):
    torch.manual_seed(3)
    batch = make_batch([real_meshes["RiggedFigure"], real_meshes["robot"], real_meshes["greenman"]])
    B, _, N, _ = batch["vertices"].shape
    x = torch.randn(B, N, 16)
    hb = hop_bands(batch["edge_index"], B * N, 4)
    layer = PLTAAttention(16, num_heads=2, l_hop=4, gamma=0.5)
    with torch.no_grad():
        d = layer(x, build_plan(hb, batch["vertex_mask"], "dense"))
        s = layer(x, build_plan(hb, batch["vertex_mask"], "sparse", block_size=100))
    m = batch["vertex_mask"]
    assert torch.isfinite(d).all() and torch.isfinite(s).all()
    assert (d[m] - s[m]).abs().max() <= 1e-4
    # padding rows attend to themselves only -> identical in both paths
    assert torch.allclose(d[~m], s[~m], atol=1e-5)
    # padding never acts as a key: changing padded features leaves real rows unchanged
    x2 = x.clone()
    x2[~m] = 100.0
    with torch.no_grad():
        d2 = layer(x2, build_plan(hb, batch["vertex_mask"], "dense"))
    assert torch.equal(d2[m], d[m])


def test_one_ring_mode_is_hard_mask(real_meshes):
    m = real_meshes["RiggedFigure"]
    batch = make_batch([m])
    N = len(m["v"])
    hb = hop_bands(batch["edge_index"], N, 0)
    layer = PLTAAttention(8, l_hop=0, neighbourhood="one_ring")
    x = torch.randn(1, N, 8)
    with torch.no_grad():
        out = layer(x, build_plan(hb, batch["vertex_mask"], "dense"))
        out_s = layer(x, build_plan(hb, batch["vertex_mask"], "sparse", block_size=64))
    assert torch.allclose(out, out_s, atol=1e-6)
    # vertex 0's output depends only on its 1-ring
    nbr = set(m["edges"][1][m["edges"][0] == 0].tolist()) | {0}
    far = [j for j in range(N) if j not in nbr][:10]
    x2 = x.clone()
    x2[0, far] += 5.0
    with torch.no_grad():
        out2 = layer(x2, build_plan(hb, batch["vertex_mask"], "dense"))
    assert torch.allclose(out2[0, 0], out[0, 0], atol=1e-6)


@pytest.mark.parametrize("mode", ["dense", "sparse"])
def test_learnable_gamma_gets_gradient(cesium_setup, mode):
    batch, x, hb = cesium_setup
    layer = PLTAAttention(32, l_hop=4, gamma_learnable=True)
    assert torch.equal(layer.band_weights().detach(), torch.ones(5))  # paper: initialised to ones
    with torch.no_grad():  # a band pushed far down (a clamped weight would sit at 0 with zero grad)
        layer.band_log_weight[2] = -30.0
    layer(x, build_plan(hb, batch["vertex_mask"], mode)).square().sum().backward()
    g = layer.band_log_weight.grad
    assert g is not None and torch.isfinite(g).all() and (g != 0).all()
    assert layer.band_weights()[2] > 0


@pytest.mark.parametrize("learnable", [False, True])
def test_sparse_gradients_match_dense(real_meshes, learnable):
    """The block-sparse kernel's hand-written backward agrees with autograd through the
    dense SDPA (inputs, weights and learnable band weights), padded batch of two meshes."""
    torch.manual_seed(4)
    batch = make_batch([real_meshes["RiggedFigure"], real_meshes["greenman"]])
    B, _, N, _ = batch["vertices"].shape
    hb = hop_bands(batch["edge_index"], B * N, 4)
    blk = PLTABlock(16, 2.0, num_heads=2, l_hop=4, gamma=0.5, gamma_learnable=learnable).double()
    if learnable:
        with torch.no_grad():
            blk.attn.band_log_weight.copy_(torch.tensor([1.0, 0.6, 0.4, 0.3, 0.2]).log())
    x0 = torch.randn(B, N, 16, dtype=torch.float64)
    m = batch["vertex_mask"]
    w = torch.randn(B, N, 16, dtype=torch.float64) * m[..., None]
    grads = []
    for mode, kw in (("dense", {}), ("sparse", dict(block_size=50)), ("sparse", dict(block_size=70, skip_far=False))):
        blk.zero_grad()
        x = x0.clone().requires_grad_(True)
        (blk(x, build_plan(hb, m, mode, **kw)) * w).sum().backward()
        grads.append([x.grad] + [p.grad.clone() for p in blk.parameters()])
    for g_dense, g_sparse, g_blocked in zip(*grads):
        assert (g_sparse - g_dense).abs().max() <= 1e-4 * max(1.0, g_dense.abs().max().item())
        assert (g_blocked - g_dense).abs().max() <= 1e-8 * max(1.0, g_dense.abs().max().item())


def test_sparse_blocks_are_compact(real_meshes):
    """Cluster ordering keeps a block's key set near one neighbourhood's size (not a stripe
    of the mesh): score work well below dense on a mesh whose 16-hop ball is 27% of it."""
    m = real_meshes["CesiumMan"]
    n = len(m["v"])
    hb = hop_bands(m["edges"], n, 4)
    plan = build_plan(hb, torch.ones(1, n, dtype=torch.bool), "sparse", block_size=128)
    assert plan.work < 0.5 * n * n
    assert sorted(plan.perm.tolist()) == list(range(n))


@pytest.mark.parametrize("heads,kw", [(1, dict(block_size=50)), (2, dict(block_size=70, skip_far=False)),
                                      (2, dict(block_size=33))])
def test_grouped_kernel_is_exact_for_any_grouping_fp32(real_meshes, heads, kw):
    """The sparse kernel batches blocks into padded groups; any grouping (one block per
    group = the plain block loop, the default 4, 16) gives the same outputs and q/k/v
    gradients in fp32 on a padded 3-mesh batch, and they match the fp64 computation."""
    from amm_lightning.models.plta import sparse_attention

    batch = make_batch([real_meshes["RiggedFigure"], real_meshes["robot"], real_meshes["greenman"]])
    B, _, N, _ = batch["vertices"].shape
    plan = build_plan(hop_bands(batch["edge_index"], B * N, 4), batch["vertex_mask"], "sparse", **kw)
    assert len(plan.block_groups(3)) > 1 and sum(g.real.numel() for g in plan.block_groups(3)) == plan.self_start
    table = PLTAAttention(8, l_hop=4, gamma=0.5).bias_table()
    torch.manual_seed(5)
    q0, k0, v0 = (torch.randn(heads, B * N, 16, dtype=torch.float64) for _ in range(3))
    g_out = torch.randn(heads, B * N, 16, dtype=torch.float64)
    res = []
    for dtype, max_blocks in ((torch.float64, 4), (torch.float32, 1), (torch.float32, 4), (torch.float32, 16)):
        q, k, v = (t.to(dtype).requires_grad_(True) for t in (q0, k0, v0))
        out = sparse_attention(q, k, v, table.to(dtype), plan, max_blocks)
        res.append([out.detach().double()] + [t.double() for t in torch.autograd.grad(out, [q, k, v], g_out.to(dtype))])
    for other in res[1:]:
        for a, b in zip(res[0], other):
            assert torch.isfinite(b).all()
            assert (a - b).abs().max() <= 1e-5 * max(1.0, a.abs().max().item())


def test_sparse_kernel_bf16_close_to_fp32(cesium_setup):
    """Under bf16 autocast the sparse kernel runs on bf16 q/k/v (fp32 softmax statistics)
    and stays within bf16 rounding of the fp32 layer."""
    from amm_lightning.models import plta

    batch, x, hb = cesium_setup
    plan = build_plan(hb, batch["vertex_mask"], "sparse", block_size=64)
    layer = PLTAAttention(32, l_hop=4, gamma=0.5)
    dtypes = []
    orig = plta._GroupedSparseAttention.apply
    try:
        plta._GroupedSparseAttention.apply = lambda *a: dtypes.append(a[0].dtype) or orig(*a)
        with torch.no_grad():
            ref = layer(x, plan)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                low = layer(x, plan)
    finally:
        plta._GroupedSparseAttention.apply = orig
    assert dtypes == [torch.float32, torch.bfloat16]
    assert torch.isfinite(low).all()
    assert (low.float() - ref).abs().max() <= 0.05 * ref.abs().max()


def _has_cpp_compiler() -> bool:
    import shutil

    return any(shutil.which(c) for c in ("g++", "c++", "clang++"))


def _flex_case(real_meshes, device):
    torch.manual_seed(6)
    batch = make_batch([real_meshes["RiggedFigure"], real_meshes["greenman"]])
    B, _, N, _ = batch["vertices"].shape
    hb = hop_bands(batch["edge_index"], B * N, 4)
    m = batch["vertex_mask"].to(device)
    blk = PLTABlock(16, 2.0, num_heads=2, l_hop=4, gamma=0.5).to(device)
    x = torch.randn(B, N, 16, device=device)
    return blk, x, m, lambda mode, **kw: build_plan(hb, batch["vertex_mask"], mode, **kw).to(device)


@pytest.mark.skipif(not _has_cpp_compiler(), reason="torch.compile on CPU needs a C++ compiler")
def test_flex_forward_matches_dense_formula_cpu(real_meshes):
    """plta_impl="flex" (FlexAttention: score_mod looks up the band weight, block mask skips
    empty tiles and padding), compiled on CPU: the forward equals the dense formula on a
    padded batch, exactly with far pairs kept and within the far field's 1e-9 weights when
    skipped; on CPU a forward that needs gradients fails with a message."""
    blk, x, m, plan = _flex_case(real_meshes, "cpu")
    with torch.no_grad():
        dense = blk(x, plan("dense"))
        flex_all = blk(x, plan("flex", skip_far=False))
        flex = blk(x, plan("flex"))
    assert plan("flex").mode == "flex" and plan("flex").dense_codes().dtype == torch.uint8
    assert (flex_all[m] - dense[m]).abs().max() <= 1e-5
    assert (flex[m] - dense[m]).abs().max() <= 1e-4
    assert torch.allclose(flex[~m], dense[~m], atol=1e-5)  # padding rows: themselves only
    with pytest.raises(NotImplementedError, match="no backward on CPU"):
        blk(x.requires_grad_(True), plan("flex"))


@pytest.mark.gpu
def test_flex_forward_backward_match_dense_cuda(real_meshes):
    blk, x, m, plan = _flex_case(real_meshes, "cuda")
    w = torch.randn_like(x) * m[..., None]
    grads = []
    for p in (plan("dense"), plan("flex", skip_far=False)):
        blk.zero_grad()
        xi = x.clone().requires_grad_(True)
        out = blk(xi, p)
        (out * w).sum().backward()
        grads.append([out.detach(), xi.grad] + [q.grad.clone() for q in blk.parameters()])
    for a, b in zip(*grads):
        assert (a - b).abs().max() <= 1e-4 * max(1.0, a.abs().max().item())


def test_permute_rows_backward_is_the_inverse_gather():
    """permute_rows gives x[perm] and the same gradient as indexing's accumulating backward."""
    from amm_lightning.models.plta import permute_rows

    g = torch.Generator().manual_seed(0)
    perm = torch.randperm(37, generator=g)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(37)
    x = torch.randn(37, 3, 5, generator=g, requires_grad=True)
    w = torch.randn(37, 3, 5, generator=g)
    y = permute_rows(x, perm, inv)
    assert torch.equal(y, x[perm])
    (y * w).sum().backward()
    x2 = x.detach().clone().requires_grad_()
    (x2[perm] * w).sum().backward()
    assert torch.equal(x.grad, x2.grad)
