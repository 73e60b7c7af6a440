"""Per-sample mesh features the loader computes in its workers: the 1-ring edge list and
frame-0 vertex normals. Same results as amm_lightning.geometry.one_ring_edges /
vertex_normals_np (tests compare them), about 3x faster: the loader must keep up with a
GPU step at 4096+ vertices per sample, and np.unique / np.add.at were most of its time."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def one_ring_edges_fast(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(2, E) int64, both directions, no self loops or duplicates, sorted by (source, target)."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(axis=1)]
    if f.size == 0:
        return np.zeros((2, 0), dtype=np.int64)
    src = f[:, [0, 1, 2, 1, 2, 0]].T.ravel()
    dst = f[:, [1, 2, 0, 0, 1, 2]].T.ravel()
    keep = src != dst  # degenerate faces
    src, dst = src[keep], dst[keep]
    # CSR construction buckets by row in O(E); sum_duplicates sorts and merges within rows
    adj = sp.csr_matrix((np.ones(src.size, dtype=np.int32), (src, dst)),
                        shape=(num_vertices, num_vertices))
    adj.sum_duplicates()
    rows = np.repeat(np.arange(num_vertices, dtype=np.int64), np.diff(adj.indptr))
    return np.stack([rows, adj.indices.astype(np.int64)])


def vertex_normals_fast(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (N, 3) float32; vertices without faces get zeros."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(axis=1)]
    n = v.shape[0]
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # norm = 2 * area
    corner = f.T.ravel()
    weights = np.tile(fn, (3, 1))
    vn = np.stack([np.bincount(corner, weights=weights[:, k], minlength=n) for k in range(3)], 1)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(norm > 1e-20, vn / np.maximum(norm, 1e-20), 0.0).astype(np.float32)


def vertex_face_incidence(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """(N, M) sparse matrix with a 1 where vertex i is a corner of face j (x 3 corners).
    Normals are then incidence @ face_normals: one sparse product per sample once the
    topology is cached."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    rows = f.T.ravel()
    cols = np.tile(np.arange(f.shape[0], dtype=np.int64), 3)
    return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(num_vertices, f.shape[0]))


class MeshTopology:
    """What depends only on (faces, N): shared by every window of a clip."""

    def __init__(self, faces: np.ndarray, num_vertices: int):
        self.faces = faces
        self.edges = one_ring_edges_fast(faces, num_vertices)
        self.incidence = vertex_face_incidence(faces, num_vertices)

    def normals(self, vertices: np.ndarray) -> np.ndarray:
        tri = np.asarray(vertices, dtype=np.float32)[self.faces]  # (M, 3 corners, 3)
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        vn = self.incidence @ fn.astype(np.float64)
        norm = np.linalg.norm(vn, axis=1, keepdims=True)
        return np.where(norm > 1e-20, vn / np.maximum(norm, 1e-20), 0.0).astype(np.float32)


class TopologyCache:
    """Small LRU of MeshTopology keyed by a digest of the raw faces member and N. A clip
    is sliced into many overlapping windows with identical faces, so in a stream most
    samples hit; size 0 disables it."""

    def __init__(self, size: int = 64):
        from collections import OrderedDict

        self.size = int(size)
        self.entries: "OrderedDict[tuple, MeshTopology]" = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key: tuple | None, faces: np.ndarray, num_vertices: int) -> MeshTopology:
        if self.size <= 0 or key is None:
            return MeshTopology(faces, num_vertices)
        topo = self.entries.get(key)
        if topo is not None:
            self.hits += 1
            self.entries.move_to_end(key)
            return topo
        self.misses += 1
        topo = self.entries[key] = MeshTopology(faces, num_vertices)
        if len(self.entries) > self.size:
            self.entries.popitem(last=False)
        return topo
