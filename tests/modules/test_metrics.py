"""Exact answers of the metrics on hand-computed tiny meshes, and padding invariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from amm_lightning.geometry import one_ring_edges
from amm_lightning.modules import metrics


def _triangle_case():
    """One triangle, 2 real frames + 1 padded frame, 3 real vertices + 1 padded vertex.

    gt (both frames): (0,0,0), (1,0,0), (0,1,0): edge lengths 01 = 1, 12 = sqrt 2, 20 = 1.
    pred frame 0: vertex 1 at (3,0,0): ratios 01 = 3, 12 = sqrt(10)/sqrt(2) = sqrt 5, 20 = 1.
    pred frame 1: vertex 1 at (0.05,0,0): ratios 0.05, sqrt(1.0025)/sqrt(2) ~ 0.708, 1.
    """
    gt = torch.zeros(1, 3, 4, 3, dtype=torch.float64)
    gt[0, :, 1] = torch.tensor([1.0, 0, 0])
    gt[0, :, 2] = torch.tensor([0.0, 1, 0])
    pred = gt.clone()
    pred[0, 0, 1] = torch.tensor([3.0, 0, 0])
    pred[0, 1, 1] = torch.tensor([0.05, 0, 0])
    # padding: garbage in the padded frame and on the padded vertex must not count
    pred[0, 2] = 100.0
    pred[0, :, 3] = -50.0
    faces = torch.tensor([[[0, 1, 2], [-1, -1, -1]]])
    vmask = torch.tensor([[True, True, True, False]])
    fmask = torch.tensor([[True, True, False]])
    return pred, gt, faces, vmask, fmask


def test_ave_exact():
    pred, gt, _, vmask, fmask = _triangle_case()
    # distances over 2 frames x 3 vertices: frame 0 vertex 1 moved by 2, frame 1 by 0.95
    expected = (2.0 + 0.95) / 6.0
    got = metrics.ave(pred, gt, vmask, fmask)
    assert got.shape == (1,)
    assert got.item() == pytest.approx(expected, abs=1e-7)


def test_ave_per_sample_and_mean():
    gt = torch.zeros(2, 2, 2, 3)
    pred = gt.clone()
    pred[0, 1, 0] = torch.tensor([3.0, 4.0, 0.0])  # |d| = 5 once in 4 pairs -> 1.25
    pred[1, :, :] = torch.tensor([0.0, 0.0, 1.0])  # 1 everywhere on the valid vertex -> 1
    pred[1, :, 1] = 7.0  # padded vertex of sample 1
    vmask = torch.tensor([[True, True], [True, False]])
    got = metrics.ave(pred, gt, vmask, None)
    assert torch.allclose(got, torch.tensor([1.25, 1.0]))
    assert metrics.ave(pred, gt, vmask, None, reduction="mean").item() == pytest.approx(1.125)


def test_rho_abn_exact_faces_and_edge_index_agree():
    pred, gt, faces, vmask, fmask = _triangle_case()
    by_faces = metrics.rho_abn(pred, gt, faces, vmask, fmask, taus=(2, 5, 10))
    # 6 valid (edge, frame) pairs. tau 2: frame 0 edges 01 (3) and 12 (2.236), frame 1 edge 01
    # (0.05) -> 3/6. tau 5 and 10: only the 0.05 edge -> 1/6.
    assert by_faces[2].item() == pytest.approx(3 / 6)
    assert by_faces[5].item() == pytest.approx(1 / 6)
    assert by_faces[10].item() == pytest.approx(1 / 6)
    edge_index = torch.from_numpy(one_ring_edges(faces[0].numpy(), 4))  # directed, both ways
    by_edges = metrics.rho_abn(pred, gt, edge_index, vmask, fmask, taus=(2, 5, 10))
    for tau in (2, 5, 10):
        assert by_edges[tau].item() == pytest.approx(by_faces[tau].item())


def test_rho_abn_zero_length_edge_is_ignored_and_empty_is_zero():
    pred, gt, faces, vmask, fmask = _triangle_case()
    # collapse edge 01 in the ground truth of frame 1: that (edge, frame) has no ratio
    gt[0, 1, 1] = gt[0, 1, 0]
    out = metrics.rho_abn(pred, gt, faces, vmask, fmask, taus=(2,))
    # left: frame 0 (3 pairs, 2 abnormal) + frame 1 edges 12, 20; edge 12 gt length is now 1,
    # pred length |(0.05,0,0)-(0,1,0)| = 1.00125 -> normal; edge 20 normal -> 2 / 5
    assert out[2].item() == pytest.approx(2 / 5)
    assert torch.isfinite(out[2]).all()
    none_valid = metrics.rho_abn(pred, gt, faces, torch.zeros_like(vmask), fmask, taus=(2,))
    assert none_valid[2].item() == 0.0


def test_edges_from_faces_matches_one_ring():
    faces = np.array([[0, 1, 2], [0, 2, 3], [3, 2, 4]])
    ring = one_ring_edges(faces, 5)
    undirected = {tuple(sorted(e)) for e in ring.T.tolist()}
    f = torch.full((2, 4, 3), -1, dtype=torch.int64)
    f[0, :3] = torch.from_numpy(faces)
    f[1, :1] = torch.tensor([0, 1, 2])
    e = metrics.edges_from_faces(f, num_vertices=5)
    got = {tuple(x) for x in e.T.tolist()}
    assert {x for x in got if x[0] < 5} == undirected
    assert {x for x in got if x[0] >= 5} == {(5, 6), (5, 7), (6, 7)}  # sample 1, offset N = 5


def test_amd_exact():
    # vertex 0 moves +1 in x per frame, vertex 1 static, vertex 2 padding, frame 3 padding
    v = torch.zeros(1, 4, 3, 3)
    for t in range(4):
        v[0, t, 0, 0] = float(t)
    v[0, :, 2] = torch.randn(4, 3) * 10
    v[0, 3] = 99.0
    got = metrics.amd(v, torch.tensor([[True, True, False]]), torch.tensor([[True, True, True, False]]))
    assert got.item() == pytest.approx(0.5)  # pairs (0,1),(1,2): vertex 0 moves 1, vertex 1 moves 0


def test_all_padding_gives_zero_not_nan():
    pred = torch.randn(2, 16, 5, 3)
    gt = torch.randn(2, 16, 5, 3)
    vmask = torch.zeros(2, 5, dtype=torch.bool)
    fmask = torch.zeros(2, 16, dtype=torch.bool)
    assert torch.equal(metrics.ave(pred, gt, vmask, fmask), torch.zeros(2))
    assert torch.equal(metrics.amd(pred, vmask, fmask), torch.zeros(2))


def test_perfect_reconstruction():
    gt = torch.randn(1, 16, 6, 3)
    faces = torch.tensor([[[0, 1, 2], [2, 3, 4], [4, 5, 0]]])
    vm = torch.ones(1, 6, dtype=torch.bool)
    assert metrics.ave(gt, gt, vm).item() == 0.0
    assert all(v.item() == 0.0 for v in metrics.rho_abn(gt, gt, faces, vm).values())
    # uniform scaling by 3 breaks every edge at tau 2 but none at tau 5
    r = metrics.rho_abn(gt * 3, gt, faces, vm, taus=(2, 5))
    assert r[2].item() == pytest.approx(1.0) and r[5].item() == 0.0
    assert math.isclose(metrics.amd(gt * 3, vm).item(), 3 * metrics.amd(gt, vm).item(), rel_tol=1e-5)


def test_reconstruction_metrics_names_and_static_baseline():
    """One list of names; static_ave = AVE of holding frame 0: vertex 0 moves by 1 in
    frame 1 and 2 in frame 2, vertex 1 stays (frame 3 padded, garbage) -> (0 + 1 + 2) / 6."""
    gt = torch.zeros(1, 4, 2, 3)
    gt[0, 1, 0, 0], gt[0, 2, 0, 0] = 1.0, 2.0  # vertex 0 slides along x; vertex 1 still
    gt[0, 3] = 77.0
    batch = {"vertices": gt, "vertex_mask": torch.tensor([[True, True]]),
             "frame_mask": torch.tensor([[True, True, True, False]]),
             "edge_index": torch.tensor([[0, 1], [1, 0]])}
    res = metrics.reconstruction_metrics(gt.clone(), batch, taus=(2.0, 5.0))
    assert list(res) == metrics.metric_names((2.0, 5.0)) == [
        "ave", "static_ave", "rho_abn_2", "rho_abn_5", "amd_rec", "amd_gt"]
    # two vertices, three frames: vertex 0 is off by 0, 1, 2; vertex 1 never
    assert res["static_ave"].item() == pytest.approx((0 + 1 + 2) / 6)
    assert res["ave"].item() == 0.0 and res["amd_gt"].item() == pytest.approx((1 + 1) / 4)
    static = metrics.reconstruction_metrics(gt[:, :1].expand_as(gt), batch)
    assert static["ave"].item() == pytest.approx(res["static_ave"].item())
