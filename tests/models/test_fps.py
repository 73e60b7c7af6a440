import torch

from amm_lightning.models.fps import farthest_point_sampling, num_tokens


def test_never_picks_padding_and_counts():
    torch.manual_seed(0)
    B, N = 3, 64
    feat = torch.randn(B, N, 8)
    mask = torch.zeros(B, N, dtype=torch.bool)
    mask[0, :] = True
    mask[1, :20] = True
    mask[2, 10:30] = True  # index 0 is padding here
    feat[~mask] = 1000.0  # padding with huge features must still never be picked
    idx, tm = farthest_point_sampling(feat, mask, ratio=0.125)
    assert idx.shape == (3, 8)
    assert tm.sum(1).tolist() == [8, 2, 2]  # round(64/8), round(20/8), round(20/8)
    for b in range(B):
        assert mask[b, idx[b]].all()  # every index, also filler ones, is a valid vertex
        assert len(set(idx[b, tm[b]].tolist())) == int(tm[b].sum())  # distinct picks


def test_valid_vertex_zero_is_not_treated_as_padding():
    feat = torch.zeros(2, 10, 3)
    feat[:, 0] = torch.tensor([5.0, 0, 0])  # vertex 0 is the farthest / largest norm
    feat[:, 1:6] = torch.randn(5, 3) * 0.1
    mask = torch.zeros(2, 10, dtype=torch.bool)
    mask[:, :6] = True
    idx, tm = farthest_point_sampling(feat, mask, count=3)
    assert idx[:, 0].tolist() == [0, 0] and tm.all()
    assert (idx != 0).any(1).all()  # and later picks are other vertices


def test_alone_equals_in_padded_batch():
    torch.manual_seed(1)
    a, b = torch.randn(1, 50, 16), torch.randn(1, 30, 16)
    batch = torch.zeros(2, 50, 16)
    batch[0], batch[1, :30] = a[0], b[0]
    mask = torch.zeros(2, 50, dtype=torch.bool)
    mask[0], mask[1, :30] = True, True
    idx, tm = farthest_point_sampling(batch, mask, ratio=0.25)
    ia, _ = farthest_point_sampling(a, torch.ones(1, 50, dtype=torch.bool), ratio=0.25)
    ib, tb = farthest_point_sampling(b, torch.ones(1, 30, dtype=torch.bool), ratio=0.25)
    assert torch.equal(idx[0], ia[0])
    k = int(tb.sum())
    assert torch.equal(idx[1, :k], ib[0, :k]) and int(tm[1].sum()) == k


def test_num_tokens():
    nv = torch.tensor([8192, 100, 3, 1])
    assert num_tokens(nv).tolist() == [1024, 12, 1, 1]  # round(100/8)=12, never 0
    assert num_tokens(nv, count=256).tolist() == [256, 100, 3, 1]


def test_num_tokens_floor():
    """n = min(N, max(min_tokens, round(ratio N))); count mode ignores the floor."""
    nv = torch.tensor([8192, 4096, 2338, 600, 8, 1, 0])
    assert num_tokens(nv, min_tokens=512).tolist() == [1024, 512, 512, 512, 8, 1, 1]
    assert num_tokens(nv, min_tokens=64).tolist() == [1024, 512, 292, 75, 8, 1, 1]
    assert num_tokens(nv, count=16, min_tokens=512).tolist() == [16, 16, 16, 16, 8, 1, 1]


def test_pairwise_matrix_path_picks_as_the_gemv_path(monkeypatch):
    """Small batches take every pairwise distance from one GEMM; large ones run a GEMV per
    step. Both pick the same tokens (padded batch, uneven lengths)."""
    from amm_lightning.models import fps

    torch.manual_seed(0)
    feat = torch.randn(3, 700, 64)
    mask = torch.arange(700)[None] < torch.tensor([700, 512, 333])[:, None]
    a = fps.farthest_point_sampling(feat, mask, ratio=0.25)
    monkeypatch.setattr(fps, "FPS_MATRIX_MAX", 0)
    b = fps.farthest_point_sampling(feat, mask, ratio=0.25)
    assert torch.equal(a[1], b[1]) and torch.equal(a[0], b[0])
