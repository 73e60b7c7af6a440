"""Mesh geometry shared by the loader, the models and sampling: 1-ring graph and
vertex normals. numpy on the loader side, torch on the model side."""

from __future__ import annotations

import numpy as np
import torch


def one_ring_edges(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Undirected 1-ring graph of a triangle mesh as a directed edge list.

    Returns (2, E) int64, both directions present, no self loops, no duplicates,
    sorted by (source, target). Faces with -1 (padding) are ignored.
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(axis=1)]
    if f.size == 0:
        return np.zeros((2, 0), dtype=np.int64)
    if f.max() >= num_vertices:
        raise ValueError(f"face index {int(f.max())} out of range for {num_vertices} vertices")
    src = f[:, [0, 1, 2, 1, 2, 0]].T.ravel()
    dst = f[:, [1, 2, 0, 0, 1, 2]].T.ravel()
    # one sort of (source, target) codes, then drop repeats: about 2x faster than building
    # a scipy CSR and summing duplicates (the loader does this per new mesh)
    keys = (src * num_vertices + dst)[src != dst]  # degenerate faces give self loops
    keys.sort()
    keep = np.empty(keys.size, dtype=bool)
    keep[:1] = True
    np.not_equal(keys[1:], keys[:-1], out=keep[1:])
    keys = keys[keep]
    return np.stack([keys // num_vertices, keys % num_vertices])


def edges_to_csr(edges: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(2, E) edge list sorted by source -> (indptr (N+1,), indices (E,))."""
    counts = np.bincount(edges[0], minlength=num_vertices)
    indptr = np.zeros(num_vertices + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    return indptr, edges[1].astype(np.int64)


def vertex_normals_np(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (paper Eq. v_norm): sum of face normals scaled by
    face area, normalised. (N, 3) float32; vertices without faces get zeros."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(axis=1)]
    # cross product has norm 2*area and the face normal direction: area-weighted already
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    corner = f.T.ravel()
    weights = np.tile(fn, (3, 1))
    vn = np.stack([np.bincount(corner, weights=weights[:, k], minlength=v.shape[0])
                   for k in range(3)], axis=1)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.where(norm > 1e-20, vn / np.maximum(norm, 1e-20), 0.0).astype(np.float32)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Batched torch version. vertices (B, N, 3), faces (B, M, 3) long with -1 padding.
    Returns (B, N, 3); padded or isolated vertices get zeros (never NaN)."""
    B, N, _ = vertices.shape
    valid = (faces >= 0).all(dim=-1)  # (B, M)
    f = faces.clamp(min=0)
    gather = lambda k: torch.gather(vertices, 1, f[..., k:k + 1].expand(-1, -1, 3))  # noqa: E731
    v0, v1, v2 = gather(0), gather(1), gather(2)  # (B, M, 3)
    fn = torch.cross(v1 - v0, v2 - v0, dim=-1) * valid.unsqueeze(-1)
    vn = torch.zeros_like(vertices)
    for k in range(3):
        vn.scatter_add_(1, f[..., k:k + 1].expand(-1, -1, 3), fn)
    norm = vn.norm(dim=-1, keepdim=True)
    return torch.where(norm > 1e-20, vn / norm.clamp(min=1e-20), torch.zeros_like(vn))


def rest_pose_frame(rest: np.ndarray) -> tuple[np.ndarray, float]:
    """(center (3,) float64, scale) of a rest pose (N, 3): its centroid and twice its largest
    coordinate offset, so (v - center) / scale spans [-0.5, 0.5] on its widest axis. The
    rule sampling uses on the one mesh it has (animate.normalise_rest) and the generator's
    data uses on each clip's first frame (rest_normalise). scale is 0 for a
    rest pose of zero extent."""
    v = np.asarray(rest, dtype=np.float64)
    center = v.mean(axis=0)
    return center, 2.0 * float(np.abs(v - center).max())


def rest_normalise(vertices: np.ndarray, center: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(T, N, 3) clip in data_prep coordinates (original = v * scale + center) -> the clip
    centred on its first frame's centroid and scaled so that frame spans 1 (max |v - c| =
    0.5, rest_pose_frame: the rule animate() applies at sampling), with the composed (center, scale) that still map
    back to the original coordinates. A first frame of zero extent is left as it is."""
    v = vertices.astype(np.float64)
    c, ext = rest_pose_frame(v[0])
    if not ext > 0:
        return vertices, center, scale
    return ((v - c) / ext).astype(np.float32), center + scale * c, scale * ext
