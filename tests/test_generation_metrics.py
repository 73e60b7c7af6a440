"""Generation metrics: exact values on hand-made cases."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from amm_lightning.modules import generation_metrics as gm


def _grid(n=6):
    """A flat n x n vertex grid in z = 0, triangulated: (N, 3), (M, 3)."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return v, f


def test_rigid_motion_has_zero_lre_and_rho_and_known_amd():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    rest = np.asarray(sphere.vertices)
    rots = Rotation.from_euler("xyz", np.linspace(0, 1.2, 3 * 5).reshape(5, 3)).as_matrix()
    frames = np.stack([rest @ R.T + np.array([0.1 * t, -0.2, 0.05 * t]) for t, R in enumerate(rots)])
    assert gm.local_rigidity_error(frames, rest, sphere.faces) < 1e-6
    assert gm.rho_abn_vs_rest(frames, rest, sphere.faces) == 0.0
    # AMD: the exact mean step length
    steps = np.linalg.norm(np.diff(frames, axis=0), axis=-1).mean()
    assert gm.amd(frames) == pytest.approx(steps, rel=1e-6)


def test_lre_sees_non_rigid_stretch_and_rho_counts_doubled_edges():
    v, f = _grid(5)
    stretched = v * np.array([3.0, 1.0, 1.0])  # every x edge 3x as long
    frames = np.stack([v, stretched])
    per_vertex = gm.local_rigidity_error(frames, v, f, per_vertex=True)
    assert per_vertex.shape == (2, len(v))
    assert np.abs(per_vertex[0]).max() < 1e-12
    assert per_vertex[1].min() > 1e-3  # every ring is stretched
    # rho: x edges (3x) and diagonals (sqrt(10)/sqrt(2) > 2) are anomalous, y edges are not
    edges = gm.recon_metrics.edges_from_faces(__import__("torch").as_tensor(f)[None], len(v))
    e = edges.numpy()
    d0 = v[e[1]] - v[e[0]]
    ratio = np.linalg.norm(stretched[e[1]] - stretched[e[0]], axis=1) / np.linalg.norm(d0, axis=1)
    expected = (ratio > 2).mean() / 2  # frame 0 contributes only normal edges
    assert gm.rho_abn_vs_rest(frames, v, f) == pytest.approx(expected)


def _two_triangles(z_top):
    """Triangle A flat in z = 0; triangle B vertical (x = 0.25 plane) with its lowest
    point at z_top - 1, so it pierces A's interior when z_top - 1 < 0 < z_top."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                  [0.25, 0.1, z_top], [0.25, 0.6, z_top], [0.25, 0.3, z_top - 1.0]], float)
    return v, np.array([[0, 1, 2], [3, 4, 5]])


def test_exact_triangle_test_cases():
    pierce, f = _two_triangles(0.5)
    apart, _ = _two_triangles(1.5)
    assert gm.triangles_intersect(pierce[f[:1]], pierce[f[1:]]).tolist() == [True]
    assert gm.triangles_intersect(apart[f[:1]], apart[f[1:]]).tolist() == [False]
    assert gm.intersecting_pairs(pierce, f).tolist() == [[0, 1]]
    assert gm.intersecting_pairs(apart, f).tolist() == []


def test_sir_counts_a_pushed_through_pair_and_not_a_separated_one():
    rest, f = _two_triangles(1.5)
    pushed, _ = _two_triangles(0.5)
    frames = np.stack([rest, pushed, rest])
    result = gm.self_intersection_rate(frames, rest, f)
    assert result.new_pairs == 1 and result.rest_pairs == 0
    assert result.frames == [0, 1, 2]
    assert result.sir == pytest.approx(1 / 3)  # one pair of one, in one of three frames
    assert result.sir_faces == pytest.approx(1 / 3)
    # already intersecting at rest: not new
    assert gm.self_intersection_rate(np.stack([pushed, pushed]), pushed, f).new_pairs == 0


def test_adjacent_triangles_are_never_counted():
    # two triangles sharing an edge, folded onto each other and through: adjacent, so no hit
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    folded = v.copy()
    folded[3] = [-0.5, -0.5, 0.3]  # the second triangle swings across the first one
    assert gm.self_intersection_rate(np.stack([v, folded]), v, f).new_pairs == 0
    assert gm.non_adjacent_pair_count(f, 4) == 0
    # one shared vertex only: also adjacent
    f2 = np.array([[0, 1, 2], [0, 3, 4]])
    assert gm.non_adjacent_pair_count(f2, 5) == 0


def test_non_adjacent_pair_count_matches_brute_force():
    v, f = _grid(5)
    brute = sum(1 for i in range(len(f)) for j in range(i + 1, len(f))
                if not set(f[i]) & set(f[j]))
    assert gm.non_adjacent_pair_count(f, len(v)) == brute


def test_broad_phase_matches_brute_force_boxes():
    rng = np.random.default_rng(0)
    centres = rng.uniform(0, 1, (120, 1, 3))
    tri = centres + rng.normal(0, 0.05, (120, 3, 3))
    tri[0] *= 8.0  # one huge face must not blow up the grid
    found = gm.candidate_pairs(tri).tolist()
    pairs = {tuple(p) for p in found}
    assert len(pairs) == len(found) and all(a < b for a, b in found)  # each pair once
    lo, hi = tri.min(1), tri.max(1)
    brute = {(i, j) for i in range(120) for j in range(i + 1, 120)
             if ((lo[i] <= hi[j]) & (lo[j] <= hi[i])).all()}
    assert pairs == brute


def test_generation_metrics_on_a_self_crossing_sheet():
    # a grid folded so its far half passes through its near half: SIR > 0, rest has none
    v, f = _grid(8)
    folded = v.copy()
    far = v[:, 0] > 0.5
    folded[far, 0] = 1.0 - v[far, 0]  # mirror back over the near half ...
    folded[far, 2] = 0.2 * np.sin(9 * v[far, 1])  # ... weaving above and below it
    out = gm.generation_metrics(np.stack([v, folded]), f, rest=v)
    assert set(out) >= {"amd", "rho_abn2", "lre", "sir", "sir_faces"}
    assert out["sir"] > 0 and out["sir_faces"] > 0 and out["lre"] > 0
    table = gm.format_table(out)
    assert "LRE" in table and "0.0037" in table
    static = gm.generation_metrics(np.stack([v, v]), f)
    assert static["sir"] == 0 and static["amd"] == 0 and static["lre"] < 1e-12
