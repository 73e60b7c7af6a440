"""Hop bands of PLTA attention (paper Eq. hop_band) without dense N x N matrices.

With graph hop distance d(i, j) on the 1-ring graph (H_1 includes the diagonal):
    Band_0 = {d <= 1},   Band_l = {2^(l-1) < d <= 2^l},  l = 1..L_hop
which is exactly C_{2^l} AND NOT C_{2^(l-1)} of the paper's doubling recursion.
Pairs farther than 2^L_hop hops are in no band (Adj = 0, weight eps).

Computed by a level-synchronous BFS from every vertex at once with sparse products
(scipy): the frontier at distance h+1 is the neighbours of frontier h minus frontiers
h and h-1 (undirected graph), so the work is O(sum_h |frontier_h| * degree) and the
memory O(N x neighbourhood). The graph is the FLATTENED batch graph (index b*N + i);
padding slots have no edges, so their only band-0 neighbour is themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch


@dataclass
class HopBands:
    """CSR over flattened vertex slots: row i holds the j with d(i, j) <= 2^l_hop,
    ``band[k]`` the band index (uint8) of pair (i, indices[k]). Rows include i itself."""

    indptr: torch.Tensor  # (M + 1,) int64
    indices: torch.Tensor  # (P,) int64, sorted within each row
    band: torch.Tensor  # (P,) uint8
    num_nodes: int
    l_hop: int

    @property
    def num_pairs(self) -> int:
        return int(self.indices.numel())

    def rows(self) -> torch.Tensor:
        counts = self.indptr[1:] - self.indptr[:-1]
        return torch.repeat_interleave(torch.arange(self.num_nodes, device=counts.device), counts)

    def to(self, device) -> "HopBands":
        return HopBands(self.indptr.to(device), self.indices.to(device), self.band.to(device),
                        self.num_nodes, self.l_hop)


def band_of_distance(d: np.ndarray) -> np.ndarray:
    """Band index for hop distances d >= 0 (0 for d <= 1, ceil(log2 d) otherwise)."""
    d = np.asarray(d, dtype=np.int64)
    out = np.zeros(d.shape, dtype=np.int64)
    big = d > 1
    # ceil(log2 d) for integers d >= 2 == bit length of (d - 1)
    out[big] = np.frexp((d[big] - 1).astype(np.float64))[1]
    return out


def hop_bands(edge_index, num_nodes: int, l_hop: int = 4) -> HopBands:
    """edge_index (2, E) (torch or numpy, both directions, any order) -> HopBands."""
    device = edge_index.device if isinstance(edge_index, torch.Tensor) else torch.device("cpu")
    e = edge_index.detach().cpu().numpy() if isinstance(edge_index, torch.Tensor) else np.asarray(edge_index)
    e = e.astype(np.int64).reshape(2, -1)
    keep = e[0] != e[1]
    e = e[:, keep]
    M = int(num_nodes)
    max_d = 2 ** int(l_hop)
    A = sp.csr_matrix((np.ones(e.shape[1], np.float32), (e[0], e[1])), shape=(M, M))
    A = A.maximum(A.T).tocsr()  # symmetric, duplicates merged
    A.data[:] = 1.0

    # band code (band + 1, so that it survives as a sparse nonzero) of each distance
    code_of = (band_of_distance(np.arange(max_d + 1)) + 1).astype(np.float32)
    eye = sp.identity(M, dtype=np.float32, format="csr")
    acc = eye * code_of[0]  # canonical CSR: rows and columns sorted
    prev, cur = sp.csr_matrix((M, M), dtype=np.float32), eye
    for h in range(1, max_d + 1):
        nxt = cur @ A  # neighbours of frontier h-1
        nxt.data[:] = 1.0
        seen = cur + prev
        seen.data[:] = 1.0
        nxt = nxt - nxt.multiply(seen)  # frontier h: exactly distance h
        nxt.eliminate_zeros()
        if nxt.nnz == 0:
            break
        acc = acc + nxt * code_of[h]
        prev, cur = cur, nxt
    acc.sort_indices()
    indptr = acc.indptr.astype(np.int64)
    c = acc.indices.astype(np.int64)
    band = (acc.data - 1).astype(np.uint8)
    return HopBands(torch.from_numpy(indptr).to(device), torch.from_numpy(c).to(device),
                    torch.from_numpy(band).to(device), M, int(l_hop))


def one_ring_bands(edge_index, num_nodes: int) -> HopBands:
    """1-ring + self as a single band (conference DyMeshVAE's hard adjacency mask)."""
    return hop_bands(edge_index, num_nodes, l_hop=0)
