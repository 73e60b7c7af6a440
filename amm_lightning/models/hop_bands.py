"""Hop bands of PLTA attention (paper Eq. hop_band) without dense N x N matrices.

With graph hop distance d(i, j) on the 1-ring graph (H_1 includes the diagonal):
    Band_0 = {d <= 1},   Band_l = {2^(l-1) < d <= 2^l},  l = 1..L_hop
which is exactly C_{2^l} AND NOT C_{2^(l-1)} of the paper's doubling recursion.
Pairs farther than 2^L_hop hops are in no band (Adj = 0, weight eps).

Computed by a truncated multi-source BFS in vectorised numpy: sources are processed in
blocks of S, the (source, vertex) pairs of one BFS level are expanded through the CSR
graph at once, and a dense (S, M) int8 distance scratch (S * M <= 4M cells, cache
friendly) marks what was reached. Work is O(pairs x degree), memory O(M x reach)
(50K-vertex grid: ~4 s).
The graph is the FLATTENED batch graph (index b*N + i); padding slots have no edges,
so their only band-0 neighbour is themselves. Caching per topology and the attention
layout built from the bands live in topology.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch


@dataclass
class HopBands:
    """CSR over flattened vertex slots: row i holds the j with d(i, j) <= 2^l_hop,
    ``band[k]`` the band index (uint8) of pair (i, indices[k]). Rows include i itself.
    ``dist`` (optional, uint8) is the exact hop distance of each pair."""

    indptr: torch.Tensor  # (M + 1,) int64
    indices: torch.Tensor  # (P,) int64, sorted within each row
    band: torch.Tensor  # (P,) uint8
    num_nodes: int
    l_hop: int
    dist: torch.Tensor | None = None  # (P,) uint8

    @property
    def num_pairs(self) -> int:
        return int(self.indices.numel())

    @property
    def nbytes(self) -> int:
        ts = [self.indptr, self.indices, self.band] + ([self.dist] if self.dist is not None else [])
        return sum(t.numel() * t.element_size() for t in ts)

    def rows(self) -> torch.Tensor:
        counts = self.indptr[1:] - self.indptr[:-1]
        return torch.repeat_interleave(torch.arange(self.num_nodes, device=counts.device), counts)

    def to(self, device) -> "HopBands":
        return HopBands(self.indptr.to(device), self.indices.to(device), self.band.to(device),
                        self.num_nodes, self.l_hop, None if self.dist is None else self.dist.to(device))


def band_of_distance(d: np.ndarray) -> np.ndarray:
    """Band index for hop distances d >= 0 (0 for d <= 1, ceil(log2 d) otherwise)."""
    d = np.asarray(d, dtype=np.int64)
    out = np.zeros(d.shape, dtype=np.int64)
    big = d > 1
    # ceil(log2 d) for integers d >= 2 == bit length of (d - 1)
    out[big] = np.frexp((d[big] - 1).astype(np.float64))[1]
    return out


def _symmetric_csr(e: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    e = e[:, e[0] != e[1]]
    A = sp.csr_matrix((np.ones(e.shape[1], np.int8), (e[0], e[1])), shape=(M, M))
    A = (A + A.T).tocsr()  # symmetric, duplicates merged (values unused)
    return A.indptr.astype(np.int64), A.indices.astype(np.int64)


def truncated_bfs(indptr: np.ndarray, indices: np.ndarray, max_d: int, max_cells: int = 1 << 22):
    """All pairs (i, j) with d(i, j) <= max_d on an undirected CSR graph (M nodes).
    Returns CSR (indptr (M+1,), cols (P,) sorted per row, dist (P,) uint8)."""
    M = indptr.size - 1
    deg_all = np.diff(indptr)
    S = max(1, min(M, max_cells // max(M, 1)))  # sources per block
    dist = np.full(S * M, -1, np.int8)  # scratch: distance of (source, vertex), -1 unseen
    owner = np.empty(S * M, np.int32)  # scratch for O(n) de-duplication
    counts = np.zeros(M, np.int64)
    col_parts, dist_parts = [], []
    for s0 in range(0, M, S):
        s1 = min(M, s0 + S)
        fs = np.arange(s1 - s0, dtype=np.int64)  # frontier: local source id
        fv = fs + s0  # frontier: vertex
        key = fs * M + fv  # flat scratch index
        dist[key] = 0
        touched = [key]
        for h in range(1, max_d + 1):
            deg = deg_all[fv]
            tot = int(deg.sum())
            if tot == 0:
                break
            # neighbours of every frontier pair: CSR ranges expanded without a Python loop
            start = np.repeat(indptr[fv] - (np.cumsum(deg) - deg), deg)
            key = np.repeat(fs * M, deg) + indices[start + np.arange(tot)]
            key = key[dist[key] < 0]  # undirected: unseen == exactly distance h
            if key.size == 0:
                break
            ar = np.arange(key.size, dtype=np.int32)
            owner[key] = ar  # one writer survives per distinct key
            key = key[owner[key] == ar]
            dist[key] = h
            touched.append(key)
            fs, fv = np.divmod(key, M)
        allk = np.concatenate(touched)
        allk.sort()  # row-major: by source, then by column
        d = dist[allk].astype(np.uint8)
        dist[allk] = -1  # reset only what was touched
        r, c = np.divmod(allk, M)
        counts[s0:s1] = np.bincount(r, minlength=s1 - s0)
        col_parts.append(c)
        dist_parts.append(d)
    out_ptr = np.zeros(M + 1, np.int64)
    np.cumsum(counts, out=out_ptr[1:])
    cols = np.concatenate(col_parts) if col_parts else np.zeros(0, np.int64)
    dd = np.concatenate(dist_parts) if dist_parts else np.zeros(0, np.uint8)
    return out_ptr, cols, dd


def hop_bands(edge_index, num_nodes: int, l_hop: int = 4) -> HopBands:
    """edge_index (2, E) (torch or numpy, both directions, any order) -> HopBands."""
    device = edge_index.device if isinstance(edge_index, torch.Tensor) else torch.device("cpu")
    e = edge_index.detach().cpu().numpy() if isinstance(edge_index, torch.Tensor) else np.asarray(edge_index)
    e = e.astype(np.int64).reshape(2, -1)
    M = int(num_nodes)
    max_d = 2 ** int(l_hop)
    indptr, indices = _symmetric_csr(e, M)
    ptr, cols, dist = truncated_bfs(indptr, indices, max_d)
    band = band_of_distance(np.arange(max_d + 1)).astype(np.uint8)[dist]
    t = lambda a: torch.from_numpy(a).to(device)  # noqa: E731
    return HopBands(t(ptr), t(cols), t(band), M, int(l_hop), t(dist))
