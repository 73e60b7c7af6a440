import numpy as np
import pytest
import torch

from amm_lightning.data.bucketing import Bucketer, vertex_bucket
from amm_lightning.data.collate import LoaderSample, collate_samples
from amm_lightning.data.mesh_features import MeshTopology, TopologyCache
from amm_lightning.geometry import one_ring_edges, vertex_normals_np
from mesh_shards import animated_sample, grid_mesh


def _sample(n, t, seed, key):
    _, verts, faces, meta = animated_sample(n, t, np.random.default_rng(seed), key)
    chunks = -(-t // 16)
    return LoaderSample(key=key, vertices=verts, faces=faces,
                        edges=one_ring_edges(faces, verts.shape[1]),
                        normals=vertex_normals_np(verts[0], faces), caption=meta["caption"],
                        center=np.asarray(meta["center"], np.float32), scale=meta["scale"],
                        num_chunks=chunks)


def _edges_brute(faces, n):
    pairs = {(int(a), int(b)) for f in faces if (f >= 0).all() for a in f for b in f if a != b}
    return np.array(sorted(pairs), dtype=np.int64).T.reshape(2, -1)


def _normals_brute(v, faces):
    out = np.zeros((len(v), 3))
    for f in faces:
        if (f < 0).any():
            continue
        n = np.cross(v[f[1]] - v[f[0]], v[f[2]] - v[f[0]])  # |n| = 2 * area
        for i in f:
            out[i] += n
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > 0, out / np.where(norm > 0, norm, 1), 0)


@pytest.mark.parametrize("nx,ny", [(2, 2), (5, 7), (40, 33)])
def test_features_match_brute_force(nx, ny):
    v, f = grid_mesh(nx, ny)
    rng = np.random.default_rng(nx)
    perm = rng.permutation(len(v))
    f = perm[f]  # scramble vertex order
    v = v[np.argsort(perm)] + rng.normal(0, 0.01, v.shape).astype(np.float32)
    np.testing.assert_array_equal(one_ring_edges(f, len(v)), _edges_brute(f, len(v)))
    # an isolated vertex and -1 padding rows
    fp = np.concatenate([f, -np.ones((2, 3), np.int64)])
    np.testing.assert_array_equal(one_ring_edges(fp, len(v) + 1), _edges_brute(fp, len(v) + 1))
    np.testing.assert_allclose(vertex_normals_np(v, f), _normals_brute(v, f), atol=1e-5)
    topo = MeshTopology(f, len(v))
    np.testing.assert_array_equal(topo.edges, _edges_brute(f, len(v)))
    np.testing.assert_allclose(topo.normals(v), _normals_brute(v, f), atol=1e-5)


def test_topology_cache_lru():
    v, f = grid_mesh(4, 4)
    cache = TopologyCache(size=2)
    a = cache.get(("a", 16), f, 16)
    assert cache.get(("a", 16), f, 16) is a
    cache.get(("b", 16), f, 16)
    cache.get(("c", 16), f, 16)  # evicts "a"
    assert cache.get(("a", 16), f, 16) is not a
    assert (cache.hits, cache.misses) == (1, 4)
    assert TopologyCache(size=0).get(("a", 16), f, 16) is not TopologyCache(size=0).get(("a", 16), f, 16)


def test_collate_padding_masks_and_edges():
    samples = [_sample(30, 16, 0, "a"), _sample(70, 12, 1, "b"), _sample(50, 16, 2, "c")]
    batch = collate_samples(samples, skipped=3)
    B, T, N = 3, 16, max(s.num_vertices for s in samples)
    M = max(s.faces.shape[0] for s in samples)
    assert batch["vertices"].shape == (B, T, N, 3) and batch["vertices"].dtype == torch.float32
    assert batch["faces"].shape == (B, M, 3) and batch["faces"].dtype == torch.int64
    assert batch["normals"].shape == (B, N, 3)
    assert batch["num_chunks"].tolist() == [1, 1, 1] and int(batch["skipped"]) == 3
    assert batch["captions"] == [s.caption for s in samples] and batch["keys"] == ["a", "b", "c"]
    edges = batch["edge_index"]
    assert edges.dtype == torch.int64 and edges.shape[0] == 2
    assert (edges[0][1:] >= edges[0][:-1]).all()  # sorted by source
    assert not (edges[0] == edges[1]).any()
    for b, s in enumerate(samples):
        n, t, m = s.num_vertices, s.num_frames, s.faces.shape[0]
        assert batch["num_vertices"][b] == n
        assert batch["vertex_mask"][b, :n].all() and not batch["vertex_mask"][b, n:].any()
        assert batch["frame_mask"][b, :t].all() and not batch["frame_mask"][b, t:].any()
        torch.testing.assert_close(batch["vertices"][b, :t, :n], torch.from_numpy(s.vertices))
        assert (batch["vertices"][b, :, n:] == 0).all() and (batch["vertices"][b, t:] == 0).all()
        assert (batch["faces"][b, :m] == torch.from_numpy(s.faces)).all()
        assert (batch["faces"][b, m:] == -1).all()
        assert (batch["normals"][b, n:] == 0).all()
        torch.testing.assert_close(batch["normals"][b, :n], torch.from_numpy(vertex_normals_np(s.vertices[0], s.faces)),
                                   atol=1e-5, rtol=1e-5)
        # this sample's edges, shifted back, are exactly its own 1-ring graph
        mine = edges[:, (edges[0] >= b * N) & (edges[0] < (b + 1) * N)] - b * N
        np.testing.assert_array_equal(mine.numpy(), one_ring_edges(s.faces, n))
        assert int(mine.max()) < n  # never touches padding slots
    torch.testing.assert_close(batch["center"], torch.tensor([[0.1, 0.2, 0.3]] * 3))


def test_collate_rejects_mixed_chunks():
    with pytest.raises(ValueError, match="one chunk count"):
        collate_samples([_sample(10, 16, 0, "a"), _sample(10, 32, 1, "b")])


def test_bucketer_groups_and_budget():
    class S:
        def __init__(self, n, c):
            self.num_vertices, self.num_chunks = n, c

    rng = np.random.default_rng(0)
    edges = (512, 1024, 2048)
    bucketer = Bucketer(edges, batch_size=8, max_tokens=4000)
    out = []
    items = [S(int(rng.integers(10, 3000)), int(rng.integers(1, 5))) for _ in range(500)]
    for it in items:
        out += bucketer.add(it)
    out += bucketer.flush()
    assert sum(len(b) for b in out) == len(items)
    for b in out:
        assert len({s.num_chunks for s in b}) == 1
        assert len({vertex_bucket(s.num_vertices, edges) for s in b}) == 1
        slots = len(b) * max(s.num_vertices for s in b) * b[0].num_chunks
        assert len(b) <= 8 and (slots <= 4000 or len(b) == 1)
