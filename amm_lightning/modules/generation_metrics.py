"""Generation metrics on one generated animation against its own rest pose (paper,
"Animation Metrics" and "Local Rigidity and Self-Intersection Metrics").

None of them needs ground-truth motion: each compares the generated frames with the
static input mesh (the rest pose) they were generated from.

- AMD: Average Moving Distance, mean inter-frame vertex displacement (motion magnitude).
- rho_abn^2: Anomalous Edge Ratio at tau = 2 with the rest pose as the reference, i.e. the
  fraction of (edge, frame) pairs whose length is more than 2x or less than 1/2 its rest
  length.
- LRE: Local Rigidity Error, an ARAP residual (Sorkine & Alexa 2007). For vertex i in frame
  t, R_it = argmin_R sum_j |e_ij^t - R e_ij^0|^2 over the 1-ring edges e_ij = p_j - p_i
  (Kabsch / SVD, det(R) = +1), and the residual is the mean of |e_ij^t - R_it e_ij^0|^2 over
  the ring; LRE is the mean over vertices and frames (squared length units).
- SIR: Self-Intersection Rate, the fraction of non-adjacent triangle pairs (pairs that share
  no vertex) that intersect in a frame although they do not intersect in the rest pose,
  averaged over the evaluated frames. The paper's supplement, which has the formal
  definitions, is not available; this is the literal reading of the main text. We also
  report ``sir_faces``, the fraction of faces that take part in such a new intersection.

The paper's values are in the normalised unit-cube coordinates of data_prep; so are ours:
``generation_metrics`` maps the rest pose into [-0.5, 0.5]^3 (centre and scale of the rest
pose) and applies the same map to every frame before measuring.

Shapes: vertices (T, N, 3) generated frames, rest (N, 3), faces (M, 3) int. numpy float64
inside; AMD and rho_abn reuse modules/metrics.py (torch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from amm_lightning.geometry import one_ring_edges
from amm_lightning.modules import metrics as recon_metrics

# Table 1 of the paper, AnimateAnyMesh++ row (16 frames).
PAPER_REFERENCE = {"amd": 0.0043, "rho_abn2": 0.0050, "lre": 2.7e-5, "sir": 0.0037}

# Frames evaluated for SIR by default: the broad + narrow phase costs ~O(M) per frame,
# a few evenly spaced frames bound the cost for 50K-vertex meshes.
SIR_MAX_FRAMES = 8

# Relative tolerance of the segment-triangle test: touching at a shared boundary point
# is not an intersection.
_EPS = 1e-12


# --------------------------------------------------------------------------- helpers

def _check(vertices: np.ndarray, rest: np.ndarray, faces: np.ndarray):
    v = np.asarray(vertices, np.float64)
    if v.ndim == 2:
        v = v[None]
    r = np.asarray(rest, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if v.ndim != 3 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (T, N, 3), got {np.shape(vertices)}")
    if r.shape != v.shape[1:]:
        raise ValueError(f"rest pose must be (N, 3) = {v.shape[1:]}, got {r.shape}")
    if len(f) and (f.min() < 0 or f.max() >= v.shape[1]):
        raise ValueError(f"face index out of range [0, {v.shape[1]})")
    return v, r, f


def normalise_to_rest(vertices: np.ndarray, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map rest into [-0.5, 0.5]^3 (centre on its centroid, scale by 2 * max |offset|, as
    data_prep.process.normalise does for frame 0) and apply the same map to all frames."""
    r = np.asarray(rest, np.float64)
    center = r.mean(axis=0)
    scale = 2.0 * float(np.abs(r - center).max())
    if not scale > 0:
        raise ValueError("rest pose has zero spatial extent")
    return (np.asarray(vertices, np.float64) - center) / scale, (r - center) / scale


# --------------------------------------------------------------------------- AMD / rho

def amd(vertices) -> float:
    """Average Moving Distance of one animation (T, N, 3); see modules/metrics.amd."""
    v = torch.as_tensor(np.asarray(vertices, np.float64))[None]  # (1, T, N, 3)
    mask = torch.ones(v.shape[:1] + v.shape[2:3], dtype=torch.bool)
    return float(recon_metrics.amd(v, mask)[0])


def rho_abn_vs_rest(vertices, rest, faces, tau: float = 2.0) -> float:
    """Anomalous Edge Ratio of the generated frames against the rest pose's edge lengths
    (modules/metrics.rho_abn with the rest pose as the reference in every frame)."""
    v, r, f = _check(vertices, rest, faces)
    pred = torch.as_tensor(v)[None]  # (1, T, N, 3)
    ref = torch.as_tensor(r)[None, None].expand_as(pred)
    mask = torch.ones(1, v.shape[1], dtype=torch.bool)
    out = recon_metrics.rho_abn(pred, ref, torch.as_tensor(f)[None], mask, taus=(tau,))
    return float(out[tau][0])


# --------------------------------------------------------------------------- LRE

def local_rigidity_error(vertices, rest, faces, per_vertex: bool = False):
    """Mean ARAP residual of each vertex's 1-ring against its best-fit rotation.

    Returns a float (mean over vertices with a ring and all frames), or with
    per_vertex=True the (T, N) residuals (0 for isolated vertices).
    """
    v, r, f = _check(vertices, rest, faces)
    T, N, _ = v.shape
    src, dst = one_ring_edges(f, N)  # both directions: every vertex sees its whole ring
    deg = np.bincount(src, minlength=N).astype(np.float64)  # (N,)
    e0 = r[dst] - r[src]  # (E, 3) rest edges
    out = np.zeros((T, N))
    for t in range(T):
        e = v[t, dst] - v[t, src]  # (E, 3)
        # covariance S_i = sum_j e0_ij e_ij^T, scattered per source vertex
        outer = (e0[:, :, None] * e[:, None, :]).reshape(-1, 9)  # (E, 9)
        cov = np.stack([np.bincount(src, outer[:, k], minlength=N) for k in range(9)], 1)
        u, _, vt = np.linalg.svd(cov.reshape(N, 3, 3))
        # Kabsch: R = V diag(1, 1, det(V U^T)) U^T maps rest edges onto deformed ones
        d = np.sign(np.linalg.det(np.einsum("nji,nkj->nik", vt, u)))
        d[d == 0] = 1.0
        vt_fixed = vt * np.stack([np.ones(N), np.ones(N), d], axis=1)[:, :, None]
        rot = np.einsum("nji,nkj->nik", vt_fixed, u)  # (N, 3, 3) = V' U^T
        res = e - np.einsum("eij,ej->ei", rot[src], e0)  # (E, 3)
        out[t] = np.bincount(src, (res * res).sum(axis=1), minlength=N)
    out = out / np.maximum(deg, 1.0)[None]
    if per_vertex:
        return out
    has_ring = deg > 0
    return float(out[:, has_ring].mean()) if has_ring.any() else 0.0


# --------------------------------------------------------------------------- SIR

def _pairs_within_groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs of entries that share a key: (first, second) entry indices (P,), P pairs."""
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    sizes = np.diff(np.r_[starts, len(k)])
    group_end = np.repeat(starts + sizes, sizes)  # (K,) end of each entry's group
    after = group_end - np.arange(len(k)) - 1  # entries following in the same group
    total = int(after.sum())
    if total == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty
    first = np.repeat(np.arange(len(k)), after)
    run_start = np.repeat(np.cumsum(after) - after, after)
    second = first + 1 + (np.arange(total) - run_start)
    return order[first], order[second]


def candidate_pairs(tri: np.ndarray, max_cells_per_face: float = 32.0) -> np.ndarray:
    """Broad phase: pairs (a < b) of triangles (M, 3, 3) whose bounding boxes overlap.

    A uniform grid over the boxes: each triangle goes into every cell its box touches and
    pairs sharing a cell are candidates. A pair whose boxes overlap shares every cell of the
    overlap box; it is kept only in the cell holding the overlap's lower corner, so each
    pair comes out once (no sort/unique of pair lists) and non-overlapping pairs drop out.
    The cell size starts at twice the median box size and doubles while the grid would hold more
    than max_cells_per_face entries per triangle (a few huge faces): memory stays O(M).
    """
    M = len(tri)
    if M < 2:
        return np.zeros((0, 2), np.int64)
    lo, hi = tri.min(axis=1), tri.max(axis=1)  # (M, 3)
    origin = lo.min(axis=0)
    extent = (hi - lo).max(axis=1)
    cell = 2.0 * float(np.median(extent))  # measured: fewer entries, same pairs
    if not cell > 0:
        cell = float(extent.max()) or 1.0
    while True:
        ilo = np.floor((lo - origin) / cell).astype(np.int64)
        ihi = np.floor((hi - origin) / cell).astype(np.int64)
        span = ihi - ilo + 1  # (M, 3)
        counts = span.prod(axis=1)
        if counts.sum() <= max_cells_per_face * M:
            break
        cell *= 2.0
    dims = ihi.max(axis=0) + 1
    face = np.repeat(np.arange(M), counts)
    # the k-th cell of a face's box, k = (x * sy + y) * sz + z inside the box
    k = np.arange(len(face)) - np.repeat(np.cumsum(counts) - counts, counts)
    sy, sz = span[face, 1], span[face, 2]
    cells = np.stack([ilo[face, 0] + k // (sy * sz), ilo[face, 1] + (k // sz) % sy,
                      ilo[face, 2] + k % sz], axis=1)  # (K, 3)
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    e1, e2 = _pairs_within_groups(key)
    a, b = face[e1], face[e2]
    overlap = ((lo[a] <= hi[b]) & (lo[b] <= hi[a])).all(axis=1)
    corner = np.floor((np.maximum(lo[a], lo[b]) - origin) / cell).astype(np.int64)
    keep = overlap & (corner == cells[e1]).all(axis=1)
    pairs = np.stack([np.minimum(a, b)[keep], np.maximum(a, b)[keep]], axis=1)
    return pairs


def _segments_hit_triangles(p0, p1, tri) -> np.ndarray:
    """Möller-Trumbore for segments p0->p1 (P, 3) against triangles tri (P, 3, 3):
    True where the open segment crosses the triangle's interior or boundary."""
    d = p1 - p0
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    det = (e1 * h).sum(axis=1)
    scale = (np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1)
             * np.linalg.norm(e2, axis=1))
    ok = np.abs(det) > _EPS * np.maximum(scale, 1e-300)  # parallel / coplanar: no crossing
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - tri[:, 0]
    u = (s * h).sum(axis=1) * inv
    q = np.cross(s, e1)
    w = (d * q).sum(axis=1) * inv
    t = (e2 * q).sum(axis=1) * inv
    return ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0) & (t < 1)


def triangles_intersect(ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """Exact test for triangle pairs ta, tb (P, 3, 3) -> (P,) bool.

    Two non-coplanar triangles intersect iff an edge of one crosses the other (the
    intersection segment's ends lie on edges), so six segment-triangle tests decide it.
    Coplanar overlapping pairs are not counted (measure zero for generated motion).
    """
    hit = np.zeros(len(ta), bool)
    for i in range(3):
        j = (i + 1) % 3
        hit |= _segments_hit_triangles(ta[:, i], ta[:, j], tb)
        hit |= _segments_hit_triangles(tb[:, i], tb[:, j], ta)
    return hit


def intersecting_pairs(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Non-adjacent (no shared vertex) intersecting triangle pairs of one frame, (P, 2)
    with a < b. positions (N, 3), faces (M, 3)."""
    tri = positions[faces]  # (M, 3, 3)
    pairs = candidate_pairs(tri)
    if len(pairs) == 0:
        return pairs
    fa, fb = faces[pairs[:, 0]], faces[pairs[:, 1]]
    shares = (fa[:, :, None] == fb[:, None, :]).any(axis=(1, 2))
    pairs = pairs[~shares]
    hit = triangles_intersect(tri[pairs[:, 0]], tri[pairs[:, 1]])
    return pairs[hit]


def non_adjacent_pair_count(faces: np.ndarray, num_vertices: int) -> int:
    """Number of face pairs sharing no vertex: all pairs minus those sharing a vertex
    (inclusion-exclusion: sum over vertices C(deg, 2) counts an edge-sharing pair twice,
    sum over edges C(k, 2) once). Duplicate faces must be removed first."""
    m = len(faces)
    deg_v = np.bincount(faces.reshape(-1), minlength=num_vertices).astype(np.int64)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, k_e = np.unique(e[:, 0] * num_vertices + e[:, 1], return_counts=True)
    sharing = int((deg_v * (deg_v - 1) // 2).sum() - (k_e * (k_e - 1) // 2).sum())
    return m * (m - 1) // 2 - sharing


@dataclass
class SelfIntersection:
    sir: float  # new intersecting pairs / non-adjacent pairs not intersecting at rest
    sir_faces: float  # fraction of faces in at least one new intersection
    new_pairs: int  # summed over the evaluated frames
    rest_pairs: int  # intersecting pairs already in the rest pose (excluded)
    frames: list[int]


def self_intersection_rate(vertices, rest, faces, frames=None,
                           max_frames: int = SIR_MAX_FRAMES) -> SelfIntersection:
    """SIR over the given frame indices, or max_frames evenly spaced ones (all if fewer)."""
    v, r, f = _check(vertices, rest, faces)
    T, N, _ = v.shape
    if frames is None:
        frames = (list(range(T)) if T <= max_frames
                  else np.unique(np.linspace(0, T - 1, max_frames).round().astype(int)).tolist())
    rest_hits = intersecting_pairs(r, f)
    M = len(f)
    rest_codes = rest_hits[:, 0] * M + rest_hits[:, 1]
    denom = non_adjacent_pair_count(f, N) - len(rest_hits)
    rates, face_rates, total = [], [], 0
    for t in frames:
        hits = intersecting_pairs(v[t], f)
        new = hits[~np.isin(hits[:, 0] * M + hits[:, 1], rest_codes)]
        total += len(new)
        rates.append(len(new) / denom if denom > 0 else 0.0)
        face_rates.append(len(np.unique(new)) / M if M else 0.0)
    return SelfIntersection(float(np.mean(rates)) if rates else 0.0,
                            float(np.mean(face_rates)) if face_rates else 0.0,
                            total, len(rest_hits), [int(t) for t in frames])


# --------------------------------------------------------------------------- all

def generation_metrics(vertices, faces, rest=None, normalise: bool = True,
                       sir_max_frames: int = SIR_MAX_FRAMES) -> dict[str, float]:
    """All generation metrics of one animation (T, N, 3) as a flat dict.

    rest: the static input mesh (N, 3); defaults to frame 0. normalise: measure in the
    rest pose's unit-cube coordinates (as the paper's values are).
    """
    v = np.asarray(vertices, np.float64)
    r = v[0] if rest is None else np.asarray(rest, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if normalise:
        v, r = normalise_to_rest(v, r)
    sir = self_intersection_rate(v, r, f, max_frames=sir_max_frames)
    return {"amd": amd(v), "rho_abn2": rho_abn_vs_rest(v, r, f),
            "lre": local_rigidity_error(v, r, f), "sir": sir.sir, "sir_faces": sir.sir_faces,
            "sir_new_pairs": float(sir.new_pairs)}


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    """Average of per-animation metric dicts (every animation weighs the same)."""
    if not rows:
        return {}
    return {k: float(np.mean([row[k] for row in rows])) for k in rows[0]}


def format_table(values: dict[str, float]) -> str:
    """A plain-text table: metric, ours, the paper's AnimateAnyMesh++ value."""
    names = {"amd": "AMD (up)", "rho_abn2": "rho_abn^2 (down)", "lre": "LRE (down)",
             "sir": "SIR (down)", "sir_faces": "SIR faces (down)"}
    lines = [f"{'metric':<18}{'ours':>12}{'paper':>12}"]
    for key, label in names.items():
        if key in values:
            ref = PAPER_REFERENCE.get(key)
            lines.append(f"{label:<18}{values[key]:>12.4g}"
                         + (f"{ref:>12.4g}" if ref is not None else f"{'-':>12}"))
    return "\n".join(lines)
