"""amm_lightning/arap.py: Horn's rotations against the SVD (Kabsch) answer, a rigid motion is a fixed
point, a torn motion comes back near the rigid one, separate parts that touch are linked, memory blocks
change nothing, bad input is refused by name (animate()'s use of it: tests/generator/test_animate.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from amm_lightning import arap as arap_mod
from amm_lightning.arap import ArapProjection, _horn_rotations, arap_project, rigidity_graph
from amm_lightning.modules.generation_metrics import rho_abn_vs_rest


def _box(n=4, offset=(0.0, 0.0, 0.0)):
    from data_prep.synthetic import make_shape

    v, f, _ = make_shape("box", n)
    return np.asarray(v, np.float64) + np.asarray(offset), np.asarray(f, np.int64)


def _rigid(rest, frames=12, turn=3.0):
    R = Rotation.from_euler("y", np.linspace(0.0, turn, frames)[:, None]).as_matrix()  # (T, 3, 3)
    shift = np.linspace(0.0, 0.5, frames)[:, None] * np.array([0.0, 1.0, 0.2])
    return np.einsum("tab,nb->tna", R, rest) + shift[:, None]


def test_horn_rotations_match_kabsch():
    rng = np.random.default_rng(0)
    K = 4000
    true = Rotation.random(K, random_state=1).as_matrix()
    e = rng.normal(size=(K, 6, 3))
    d = np.einsum("kab,knb->kna", true, e) + 0.2 * rng.normal(size=e.shape)
    S = np.einsum("kna,knb->kab", e, d)  # sum e d^T
    U, _, Vt = np.linalg.svd(S)
    sign = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    D = np.ones((K, 3))
    D[:, 2] = sign
    kabsch = np.swapaxes(Vt, 1, 2) @ (D[:, :, None] * np.swapaxes(U, 1, 2))
    R, q = _horn_rotations(S, np.tile([1.0, 0.0, 0.0, 0.0], (K, 1)))
    err = np.abs(R - kabsch).max(axis=(1, 2))
    assert np.quantile(err, 0.99) < 1e-5, np.quantile(err, 0.99)  # float32 power steps
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-5) and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    # where it is not the exact optimum (eigenvalues within 1/1024th power), it is close to it
    assert (np.einsum("kab,kba->k", R, S) >= np.einsum("kab,kba->k", kabsch, S) * 0.99).all()


@pytest.mark.parametrize("rigidity", [0.5, 10.0, 100.0])
def test_rigid_motion_is_a_fixed_point(rigidity):
    rest, f = _box()
    frames = _rigid(rest)
    out = arap_project(frames, rest, f, rigidity=rigidity)
    assert out.dtype == np.float32 and out.shape == frames.shape
    assert np.abs(out - frames).max() < 1e-5


def test_rigidity_zero_returns_the_input():
    rest, f = _box()
    frames = _rigid(rest) + 0.01
    assert np.array_equal(arap_project(frames, rest, f, rigidity=0.0), frames.astype(np.float32))


def test_a_torn_motion_comes_back_near_the_rigid_one():
    rest, f = _box(5)
    clean = _rigid(rest)
    torn = clean + 0.03 * np.random.default_rng(0).normal(size=clean.shape)  # every vertex its own error
    out = arap_project(torn, rest, f, rigidity=10.0)
    before, after = np.abs(torn - clean).mean(), np.abs(out - clean).mean()
    print(f"\nmean error {before:.4f} -> {after:.4f}; rho_abn^2 {rho_abn_vs_rest(torn, rest, f):.4f} -> "
          f"{rho_abn_vs_rest(out, rest, f):.4f}")
    assert after < before / 3
    assert rho_abn_vs_rest(out, rest, f) < rho_abn_vs_rest(torn, rest, f) / 3
    # the motion itself is kept: the turn and the rise of the centre
    assert np.abs(out.mean(1) - clean.mean(1)).max() < 0.01
    weaker = arap_project(torn, rest, f, rigidity=1.0)  # less rigidity, nearer the decoded positions
    assert np.abs(weaker - torn).mean() < np.abs(out - torn).mean()


def test_touching_parts_are_linked_and_distant_ones_not():
    a, fa = _box(3)
    h = np.median(np.linalg.norm(a[fa[:, 0]] - a[fa[:, 1]], axis=1))
    width = a[:, 0].max() - a[:, 0].min()
    for gap, linked in ((0.5 * h, True), (5.0 * h, False)):
        b, fb = _box(3, (width + gap, 0.0, 0.0))
        rest, faces = np.concatenate([a, b]), np.concatenate([fa, fb + len(a)])
        e = rigidity_graph(rest, faces)
        cross = (e[:, 0] < len(a)) & (e[:, 1] >= len(a))
        assert bool(cross.any()) == linked, (gap, int(cross.sum()))
    # many parts in one place (40 copies of the box): each vertex adds at most LINK_NEIGHBOURS links
    copies = 40
    rest = np.concatenate([a] * copies)
    faces = np.concatenate([fa + k * len(a) for k in range(copies)])
    links = len(rigidity_graph(rest, faces)) - len(rigidity_graph(rest, faces, link=0))
    assert 0 < links <= len(rest) * arap_mod.LINK_NEIGHBOURS, links  # all pairs would be ~40 x as many
    # linked: pulling one part away from the other is resisted, the parts' relative offset shrinks
    b, fb = _box(3, (width + 0.5 * h, 0.0, 0.0))
    rest, faces = np.concatenate([a, b]), np.concatenate([fa, fb + len(a)])
    apart = np.repeat(rest[None], 3, 0)
    apart[1:, len(a):, 0] += 0.3
    out = arap_project(apart, rest, faces, rigidity=10.0)
    gap_out = out[2, len(a):, 0].mean() - out[2, :len(a), 0].mean() - (b[:, 0].mean() - a[:, 0].mean())
    assert gap_out < 0.2


def test_memory_blocks_change_nothing(monkeypatch):
    rest, f = _box()
    frames = _rigid(rest) + 0.02 * np.random.default_rng(1).normal(size=(12,) + rest.shape)
    whole = arap_project(frames, rest, f, rigidity=10.0)
    monkeypatch.setattr(arap_mod, "BLOCK_ENTRIES", len(rest) * 5)  # blocks of 5 frames
    assert np.allclose(arap_project(frames, rest, f, rigidity=10.0), whole, atol=1e-6)


def test_bad_input_is_refused_by_name():
    rest, f = _box()
    frames = _rigid(rest, 4)
    with pytest.raises(ValueError, match="NaN"):
        arap_project(np.where(np.arange(3) == 0, np.nan, frames), rest, f)
    with pytest.raises(ValueError, match=r"frames must be \(T, "):
        arap_project(frames[:, :-1], rest, f)
    with pytest.raises(ValueError, match="face indices"):
        arap_project(frames, rest, f + len(rest))
    with pytest.raises(ValueError, match="rigidity"):
        ArapProjection(rest, f, rigidity=-1.0)
    with pytest.raises(ValueError, match="rigidity"):
        ArapProjection(rest, f, rigidity=float("nan"))
    with pytest.raises(ValueError, match="iters"):
        ArapProjection(rest, f, iters=0)



@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmHWM from /proc")
def test_peak_memory_is_within_the_sampling_estimate():
    """arap_bytes (what amm-sample's memory check adds for --rigidity) bounds the real peak: a
    10,242-vertex sphere x 30 frames in a fresh process, VmHWM growth over the projection."""
    code = (
        "import numpy as np, trimesh\n"
        "from amm_lightning.arap import arap_project, arap_bytes\n"
        "m = trimesh.creation.icosphere(5); rest, f = np.asarray(m.vertices), np.asarray(m.faces)\n"
        "q = rest[None] + 0.01 * np.random.default_rng(0).normal(size=(30,) + rest.shape)\n"
        "arap_project(q[:1, :], rest, f)\n"  # warm: imports, first allocations
        "hwm = lambda: int([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]) * 1024\n"
        "before = hwm(); arap_project(q, rest, f); print(hwm() - before, arap_bytes(len(rest), 30))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    used, bound = map(float, out.stdout.split())
    print(f"\npeak growth {used / 2 ** 20:.0f} MiB, estimate {bound / 2 ** 20:.0f} MiB")
    assert used <= bound


def test_the_mesh_units_and_position_do_not_change_the_result():
    """The same motion in other units and at another place projects to the same motion: the links
    between parts (the procedural box is six separate grids) do not depend on rounding at the radius."""
    rest, f = _box(4)
    assert len(rigidity_graph(rest, f)) > len(rigidity_graph(rest, f, link=0))  # it has parts, linked
    q = rest[None] + 0.3 * np.random.default_rng(0).normal(size=(8,) + rest.shape)  # a large, torn motion
    a = arap_project(q, rest, f, rigidity=10.0)
    for scale, shift in ((3.0, 10.0), (1e-3, -5e-3), (250.0, 0.0)):
        b = arap_project(q * scale + shift, rest * scale + shift, f, rigidity=10.0)
        assert np.abs((b - shift) / scale - a).max() < 1e-4, (scale, shift)
