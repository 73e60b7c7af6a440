"""Real rest-pose meshes for model tests (trimesh + welding by position; no data_prep)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from amm_lightning.geometry import one_ring_edges, vertex_normals_np

MESHES = {
    "CesiumMan": "CesiumMan.glb",
    "RiggedFigure": "RiggedFigure.glb",
    "robot": "robot.glb",
    "AnimatedMorphSphere": "AnimatedMorphSphere/AnimatedMorphSphere.gltf",
    "greenman": "greenman.glb",
}


def load_rest_mesh(path):
    import trimesh

    m = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.faces, dtype=np.int64)
    _, first, inv = np.unique(v, axis=0, return_index=True, return_inverse=True)  # weld by position
    order = np.argsort(first)  # keep first-occurrence order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    v = v[first[order]]
    f = rank[inv.reshape(-1)][f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    v = v - v.mean(0)
    v = v / (np.abs(v).max() * 2)
    return v.astype(np.float32), f


@pytest.fixture(scope="session")
def real_meshes(real_data_dir):
    out = {}
    for name, rel in MESHES.items():
        v, f = load_rest_mesh(real_data_dir / rel)
        out[name] = dict(v=v, f=f, edges=one_ring_edges(f, len(v)), normals=vertex_normals_np(v, f))
    return out
