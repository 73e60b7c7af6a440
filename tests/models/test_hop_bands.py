import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from amm_lightning.models.hop_bands import band_of_distance, hop_bands


def brute_force_bands(edges, n, l_hop):
    A = sp.csr_matrix((np.ones(edges.shape[1]), (edges[0], edges[1])), shape=(n, n))
    D = shortest_path(A, unweighted=True, directed=False)  # BFS per source, dense (test only)
    within = D <= 2 ** l_hop
    rows, cols = np.nonzero(within)
    d = D[rows, cols].astype(np.int64)
    return rows, cols, band_of_distance(d), d


def check(hb, edges, n, l_hop):
    rows, cols, band, dist = brute_force_bands(edges, n, l_hop)
    assert hb.num_pairs == len(rows)
    r = hb.rows().numpy()
    assert np.array_equal(r, rows) and np.array_equal(hb.indices.numpy(), cols)
    assert np.array_equal(hb.band.numpy().astype(np.int64), band)
    assert np.array_equal(hb.dist.numpy().astype(np.int64), dist)


def test_band_of_distance():
    d = np.arange(0, 33)
    expect = [0, 0, 1, 2, 2] + [3] * 4 + [4] * 8 + [5] * 16
    assert band_of_distance(d).tolist() == expect


@pytest.mark.parametrize("name", ["CesiumMan", "RiggedFigure", "robot", "AnimatedMorphSphere"])
def test_hop_bands_match_bfs(real_meshes, name):
    m = real_meshes[name]
    n = len(m["v"])
    hb = hop_bands(m["edges"], n, l_hop=4)
    check(hb, m["edges"], n, 4)


@pytest.mark.parametrize("l_hop", [0, 1, 2, 3, 5])
def test_hop_bands_all_l_hop(real_meshes, l_hop):
    m = real_meshes["RiggedFigure"]
    check(hop_bands(m["edges"], len(m["v"]), l_hop), m["edges"], len(m["v"]), l_hop)


def test_paper_doubling_recursion(real_meshes):
    """Bands equal the paper's C_{2^l} = Bool(C C) OR C, Band_l = C_{2^l} AND NOT C_{2^(l-1)}."""
    m = real_meshes["RiggedFigure"]
    n = len(m["v"])
    H1 = np.eye(n, dtype=bool)
    H1[m["edges"][0], m["edges"][1]] = True
    C, bands = H1, [H1]
    for _ in range(4):
        Cn = ((C.astype(np.int64) @ C.astype(np.int64)) > 0) | C
        bands.append(Cn & ~C)
        C = Cn
    hb = hop_bands(m["edges"], n, 4)
    dense = np.full((n, n), -1)
    dense[hb.rows().numpy(), hb.indices.numpy()] = hb.band.numpy()
    for l, B in enumerate(bands):
        assert np.array_equal(dense == l, B)


def test_flattened_padded_batch(real_meshes):
    a, b = real_meshes["RiggedFigure"], real_meshes["greenman"]
    N = 400
    e = np.concatenate([a["edges"], b["edges"] + N], axis=1)
    hb = hop_bands(e, 2 * N, 3)
    check(hb, e, 2 * N, 3)
    rows = hb.rows().numpy()
    pad = np.r_[len(a["v"]):N, N + len(b["v"]):2 * N]
    for p in pad[:5]:  # padding: only itself, band 0
        sel = rows == p
        assert hb.indices.numpy()[sel].tolist() == [p] and hb.band.numpy()[sel].tolist() == [0]
    assert not np.any((rows < N) != (hb.indices.numpy() < N))  # no pair crosses samples


def test_small_scratch_blocks_same_result(real_meshes):
    """The BFS processes sources in blocks sized by a scratch budget: any budget gives the
    same bands (block boundaries never leak between sources)."""
    from amm_lightning.models.hop_bands import _symmetric_csr, truncated_bfs

    m = real_meshes["robot"]  # many components
    n = len(m["v"])
    ip, ix = _symmetric_csr(m["edges"], n)
    ref = truncated_bfs(ip, ix, 16)
    for cells in (n, 7 * n + 3):
        out = truncated_bfs(ip, ix, 16, max_cells=cells)
        assert all(np.array_equal(a, b) for a, b in zip(ref, out))
