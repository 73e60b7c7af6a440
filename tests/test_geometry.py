"""1-ring edges and vertex normals against brute-force references on a real mesh."""

import numpy as np
import trimesh

from amm_lightning.data.mesh_features import MeshTopology
from amm_lightning.geometry import one_ring_edges, vertex_normals_np


def _welded(path):
    m = trimesh.load(path, force="mesh", process=False)
    v, inv = np.unique(np.asarray(m.vertices), axis=0, return_inverse=True)
    return v.astype(np.float32), inv.reshape(-1)[np.asarray(m.faces)]


def test_one_ring_edges_match_brute_force(real_data_dir):
    v, f = _welded(real_data_dir / "static" / "dragon.glb")
    f = np.concatenate([f, [[0, 0, 1]], [[-1, -1, -1]]])  # a degenerate face and a padding row
    e = one_ring_edges(f, len(v))
    ref = set()
    for tri in f[(f >= 0).all(1)]:
        for a in range(3):
            i, j = int(tri[a]), int(tri[(a + 1) % 3])
            if i != j:
                ref |= {(i, j), (j, i)}
    assert e.dtype == np.int64 and e.shape == (2, len(ref))
    assert set(map(tuple, e.T.tolist())) == ref
    codes = e[0] * len(v) + e[1]
    assert (np.diff(codes) > 0).all()  # sorted by (source, target), no duplicates


def test_loader_normals_match_reference(real_data_dir):
    v, f = _welded(real_data_dir / "static" / "dragon.glb")
    v = v * np.array([1.0, 2.0, 0.5], np.float32)
    ref = vertex_normals_np(v, f)
    got = MeshTopology(f, len(v)).normals(v)
    assert np.abs(got - ref).max() < 1e-4
    assert np.allclose(np.linalg.norm(got[np.linalg.norm(ref, axis=1) > 0], axis=1), 1.0, atol=1e-5)
