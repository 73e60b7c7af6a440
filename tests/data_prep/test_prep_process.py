"""Unit tests of weld / face cleanup / normalisation / windows / filters / splits."""

import numpy as np
import pytest

from data_prep.splits import assign_splits
from data_prep.process import (DISPLACEMENT_MODES, PrepConfig, Rejected, clean_clip, clean_faces,
                               iter_windows, max_displacement_from_first, max_step_displacement,
                               normalise, subsets_for, weld, window_displacement, window_starts)
from data_prep.readers import read_any
from data_prep.types import AnimatedMesh


def test_weld_merges_only_vertices_equal_in_every_frame():
    v = np.zeros((2, 4, 3), np.float32)
    v[:, 0] = [0, 0, 0]
    v[:, 1] = [1, 0, 0]
    v[:, 2] = [0, 0, 0]  # same as 0 in both frames -> welded
    v[0, 3], v[1, 3] = [1, 0, 0], [2, 0, 0]  # same as 1 only in frame 0 -> kept
    v[:, 2, 2] = -0.0
    faces = np.array([[0, 1, 3], [2, 1, 3]])
    wv, wf = weld(v, faces)
    assert wv.shape == (2, 3, 3)
    np.testing.assert_array_equal(wf, [[0, 1, 2], [0, 1, 2]])


def test_clean_faces_drops_degenerate_and_duplicates_in_order():
    f = np.array([[0, 1, 2], [2, 1, 0], [0, 0, 1], [1, 2, 3], [3, 1, 2]])
    np.testing.assert_array_equal(clean_faces(f), [[0, 1, 2], [1, 2, 3]])


def test_normalise_fits_unit_cube_and_inverts():
    rng = np.random.default_rng(0)
    v = (rng.normal(size=(5, 20, 3)) * 7 + 3).astype(np.float32)
    n, c, s = normalise(v)
    assert np.abs(n).max() == pytest.approx(0.5, abs=1e-6)
    np.testing.assert_allclose(c, v[0].mean(0), rtol=1e-6)
    np.testing.assert_allclose(n * s + c, v, atol=1e-4)


def test_window_starts():
    assert window_starts(38, 16, 8) == [0, 8, 16, 22]
    assert window_starts(38, 16, 8, tail=False) == [0, 8, 16]
    assert window_starts(32, 16, 8) == [0, 8, 16]
    assert window_starts(15, 16, 8) == []


def _mesh(v, f):
    return AnimatedMesh(np.asarray(v, np.float32), np.asarray(f), 30.0, "c", "x")


def _sheet(t=40, amp=0.3, n=6):
    x, y = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    base = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3).astype(np.float32) / n
    idx = np.arange(n * n).reshape(n, n)
    f = np.concatenate([np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:]], -1).reshape(-1, 3),
                        np.stack([idx[:-1, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 3)])
    v = np.repeat(base[None], t, 0)
    v[..., 2] = amp * np.sin(np.linspace(0, 4 * np.pi, t))[:, None] * base[None, :, 0]
    return v, f


def test_clean_clip_rejections():
    v, f = _sheet()
    with pytest.raises(Rejected, match="too short"):
        clean_clip(_mesh(v[:10], f), PrepConfig())
    with pytest.raises(Rejected, match="single frame"):
        clean_clip(_mesh(v[:1], f), PrepConfig())
    with pytest.raises(Rejected, match="static"):
        clean_clip(_mesh(np.repeat(v[:1], 20, 0), f), PrepConfig())
    bad = v.copy()
    bad[2, 3, 0] = np.inf
    with pytest.raises(Rejected, match="NaN/Inf"):
        clean_clip(_mesh(bad, f), PrepConfig())
    with pytest.raises(Rejected, match="out of range"):
        clean_clip(_mesh(v, np.concatenate([f, [[0, 1, 36]]])), PrepConfig())
    with pytest.raises(Rejected, match="too many vertices"):
        clean_clip(_mesh(v, f), PrepConfig(subset_max_vertices=(16,)))
    dense = np.concatenate([f, f[:, [1, 0, 2]] * 0 + f[:, [0, 2, 1]]])  # duplicates vanish
    assert clean_clip(_mesh(v, dense), PrepConfig()).faces.shape == f.shape
    with pytest.raises(Rejected, match="face/vertex ratio"):
        clean_clip(_mesh(v, f), PrepConfig(max_face_vertex_ratio=1.0))
    assert clean_clip(_mesh(v[:250], f), PrepConfig(max_frames=30)).vertices.shape[0] == 30


def test_displacement_filters_and_reverse_copies():
    v, f = _sheet(t=40, amp=0.3)
    clip = clean_clip(_mesh(v, f), PrepConfig())
    windows = list(iter_windows(clip, PrepConfig(reverse=True, windows=(16,))))
    assert len(windows) == 2 * len(window_starts(40, 16, 8))
    fwd = [w for w in windows if not w.reversed][0]
    rev = [w for w in windows if w.reversed and w.start == fwd.start][0]
    np.testing.assert_allclose(rev.vertices * rev.scale + rev.center,
                               (fwd.vertices * fwd.scale + fwd.center)[::-1], atol=1e-5)
    # a wobble far below 1% of the box is effectively static in either mode
    for mode in DISPLACEMENT_MODES:
        slow = clean_clip(_mesh(_sheet(t=40, amp=0.0003)[0], f), PrepConfig())
        assert list(iter_windows(slow, PrepConfig(displacement_mode=mode))) == []
        assert any("< 0.01" in k for k in slow.filtered)
    jumpy = v.copy()
    # a vertex flying across the whole box between frames 20 and 21 (a glitch)
    jumpy[20, 0], jumpy[21, 0] = [10, 10, 10], [-10, -10, -10]
    cfg = PrepConfig(windows=(16,), displacement_mode="consecutive")
    clip = clean_clip(_mesh(jumpy, f), cfg)
    kept = [w.start for w in iter_windows(clip, cfg)]
    assert kept and all(s + 16 <= 21 or s > 20 for s in kept)
    assert any("inter-frame displacement > 1.0" in k for k in clip.filtered)


def test_displacement_is_measured_from_the_first_frame_by_default():
    v = np.zeros((5, 2, 3), np.float32)
    v[:, 1, 0] = [0.0, 0.1, 0.2, 0.3, 0.4]  # steady drift: small steps, large total
    assert PrepConfig().displacement_mode == "from_first"
    assert max_displacement_from_first(v) == pytest.approx(0.4)
    assert max_step_displacement(v) == pytest.approx(0.1)
    assert window_displacement(v, "from_first") == pytest.approx(0.4)
    assert window_displacement(v, "consecutive") == pytest.approx(0.1)
    with pytest.raises(ValueError, match="displacement_mode"):
        PrepConfig(displacement_mode="per_frame")


def test_exploding_sequence_is_rejected_by_the_upper_bound():
    # from frame 12 the sheet bursts: every vertex teleports to a random other vertex's
    # place (a scrambled sequence), so vertices near one corner land near the opposite one,
    # further than the whole cube (> 1.0) from frame 0. (A pure outward explosion from a
    # compact start cannot exceed sqrt(3)/2 once the window is fitted into the cube; the
    # upper bound catches vertices that cross it.)
    v, f = _sheet(t=40, amp=0.2)
    rng = np.random.default_rng(0)
    exploding = v.copy()
    for t in range(12, 40):
        exploding[t] = v[t][rng.permutation(v.shape[1])]
    cfg = PrepConfig(windows=(16, 32))
    clip = clean_clip(_mesh(exploding, f), cfg)
    assert list(iter_windows(clip, cfg)) == []
    assert any(k.startswith("max displacement from first frame > 1.0") for k in clip.filtered)
    calm = clean_clip(_mesh(v, f), cfg)
    assert len(list(iter_windows(calm, cfg))) == len(window_starts(40, 16, 8)) + len(
        window_starts(40, 32, 16))


def test_slow_real_clip_passes_from_first_and_fails_consecutive(real_data_dir):
    # RiggedFigure walks at 30 fps with per-frame steps of ~0.007 of the box, but the limbs
    # move ~0.1 over a 16-frame window: real motion the consecutive measure throws away
    mesh = read_any(real_data_dir / "RiggedFigure.glb")[0]
    default = PrepConfig(windows=(16, 32))
    kept = list(iter_windows(clean_clip(mesh, default), default))
    assert kept and all(0.01 <= w.max_from_first <= 1.0 for w in kept)
    assert all(w.max_step < 0.01 for w in kept)
    consecutive = PrepConfig(windows=(16, 32), displacement_mode="consecutive")
    clip = clean_clip(mesh, consecutive)
    assert list(iter_windows(clip, consecutive)) == []
    assert any("inter-frame displacement < 0.01" in k for k in clip.filtered)


def test_subsets_cumulative_and_exclusive():
    assert subsets_for(3000, PrepConfig()) == [4096, 8192, 50000]
    assert subsets_for(5000, PrepConfig(cumulative_subsets=False)) == [8192]
    assert subsets_for(60000, PrepConfig()) == []


def test_splits_deterministic_forced_and_min_counts():
    ids = [f"src{i}" for i in range(200)]
    cfg = PrepConfig()
    a = assign_splits(ids, cfg)
    assert a == assign_splits(list(reversed(ids)), cfg)
    counts = {s: sum(1 for v in a.values() if v == s) for s in ("train", "val", "test")}
    assert 0 < counts["val"] < 30 and 0 < counts["test"] < 30
    tiny = assign_splits(["a", "b", "c"], cfg)
    assert sorted(tiny.values()) == ["test", "train", "val"]
    assert assign_splits(["a"], cfg) == {"a": "train"}
    forced = assign_splits(ids, PrepConfig(val_sources=("src7",), test_sources=("src8",)))
    assert forced["src7"] == "val" and forced["src8"] == "test"
