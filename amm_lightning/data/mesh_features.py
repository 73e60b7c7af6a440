"""Per-sample mesh features the loader computes in its workers: the 1-ring edge list and
frame-0 vertex normals, with the topology-only part cached across the windows of a clip
(the loader must keep up with a GPU step at 4096+ vertices per sample)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from amm_lightning.geometry import one_ring_edges
from amm_lightning.utils.lru import LRUCache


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
        self.edges = one_ring_edges(faces, num_vertices)
        self.incidence = vertex_face_incidence(faces, num_vertices).astype(np.float32)
        f = np.asarray(faces, dtype=np.intp).reshape(-1, 3)
        self._corners = [np.ascontiguousarray(f[:, k]) for k in range(3)]

    def normals(self, vertices: np.ndarray) -> np.ndarray:
        """Area-weighted frame normals (N, 3) float32; vertices without faces get zeros."""
        v = np.asarray(vertices, dtype=np.float32)
        p0, p1, p2 = (v.take(c, axis=0) for c in self._corners)  # (M, 3) each; take: ~4x faster than v[c]
        a, b = p1 - p0, p2 - p0
        # the cross product by components: np.cross is several times slower on (M, 3)
        fn = np.empty_like(a)
        fn[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
        fn[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
        fn[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        vn = self.incidence @ fn  # (N, 3)
        norm = np.sqrt(np.einsum("ij,ij->i", vn, vn))[:, None]
        return np.where(norm > 1e-20, vn / np.maximum(norm, 1e-20), 0.0).astype(np.float32)


class TopologyCache:
    """Small LRU of MeshTopology keyed by a digest of the raw faces member and N. A clip
    is sliced into many overlapping windows with identical faces, so in a stream most
    samples hit; size 0 disables it."""

    def __init__(self, size: int = 64):
        self.lru = LRUCache(size)

    @property
    def hits(self) -> int:
        return self.lru.hits

    @property
    def misses(self) -> int:
        return self.lru.misses

    def get(self, key: tuple | None, faces: np.ndarray, num_vertices: int) -> MeshTopology:
        if key is None or not self.lru.enabled:
            return MeshTopology(faces, num_vertices)
        topo = self.lru.get(key)
        if topo is None:
            topo = MeshTopology(faces, num_vertices)
            self.lru.put(key, topo)
        return topo
