import json

import numpy as np
import pytest

from data_prep.process import PrepConfig, clean_clip, iter_windows
from data_prep.synthetic import MOTIONS, SHAPES, animate, make_clip, make_shape


def test_reproducible_and_varied():
    a, b = make_clip(7, 3), make_clip(7, 3)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.caption == b.caption and a.synthetic
    clips = [make_clip(0, i) for i in range(60)]
    sizes = [c.num_vertices for c in clips]
    assert min(sizes) < 100 and max(sizes) > 1000
    assert len({c.caption for c in clips}) > 40
    assert len({c.clip for c in clips}) > 25


def test_every_shape_and_motion_gives_windows():
    t = np.arange(40) / 30.0
    for shape in SHAPES:
        v, f, labels = make_shape(shape, 6)
        assert f.min() >= 0 and f.max() < len(v)
        for motion in MOTIONS:
            frames = animate(motion, v, labels, t, 0.8, 1.0, shape)
            assert frames.shape == (40, len(v), 3) and np.isfinite(frames).all()
            from data_prep.types import AnimatedMesh
            clip = clean_clip(AnimatedMesh(frames.astype(np.float32), f, 30.0, "", "x"),
                              PrepConfig(max_face_vertex_ratio=3.0))
            assert np.abs(clip.vertices - clip.vertices[:1]).max() > 0, (shape, motion)


def test_most_clips_pass_the_filters():
    cfg = PrepConfig()
    ok = sum(bool(list(iter_windows(clean_clip(make_clip(1, i), cfg), cfg))) for i in range(40))
    assert ok >= 34


def test_motions_on_a_real_rest_mesh(real_data_dir, tmp_path):
    """--synthetic-meshes: procedural motions on a file's first frame, reproducible, with the
    file's faces, through the whole pipeline into shards."""
    from data_prep.cli import main
    from data_prep.synthetic import mesh_synthetic_sources, read_rest_mesh

    mesh = str(real_data_dir / "CesiumMan.glb")
    rest_v, rest_f = read_rest_mesh(mesh)
    specs = mesh_synthetic_sources([mesh], 6, seed=3)
    assert len({s.source for s in specs}) == 6 and all("mesh-CesiumMan" in s.source for s in specs)
    a, b = make_clip(*specs[0].synthetic[:2], mesh=mesh), make_clip(*specs[0].synthetic[:2], mesh=mesh)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.source == specs[0].source and a.num_vertices == len(rest_v)
    np.testing.assert_array_equal(a.faces, rest_f)
    motions = {make_clip(3, i, mesh=mesh).clip for i in range(6)}
    assert len(motions) >= 3 and all(m.startswith("mesh_") for m in motions)
    # the clip is the rest mesh moved (and similarity-transformed): not the rest pose itself
    assert np.abs(a.vertices - a.vertices[:1]).max() > 0
    out = tmp_path / "shards"
    assert main(["--synthetic-meshes", mesh, "--synthetic-mesh-clips", "3", "--windows", "16",
                 "--out", str(out), "-q"]) == 0
    assert any(out.glob("DM_*_16f_*/*.tar"))
    assert main(["--synthetic-meshes", str(tmp_path / "missing.glb"), "--out", str(out), "-q"]) == 2


def test_upright_clips_keep_up_and_any_turns_it():
    """'upright' (default) turns a clip about +y only: every jump rises along +y; 'any' tilts."""
    import pytest

    from data_prep.synthetic import clip_rotation, clip_spec

    g = np.random.default_rng(0)
    for _ in range(20):
        draws = g.normal(size=4).tolist()
        for mode in ("upright", "any"):
            r = clip_rotation(draws, mode)
            np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
            assert np.isclose(np.linalg.det(r), 1.0)
        np.testing.assert_allclose(clip_rotation(draws, "upright")[:, 1], [0.0, 1.0, 0.0], atol=1e-12)
    tilts = [abs(clip_rotation(g.normal(size=4).tolist(), "any")[1, 1]) for _ in range(20)]
    assert min(tilts) < 0.9  # some "any" rotation moves +y away from up
    with pytest.raises(ValueError, match="orientation"):
        clip_rotation([1.0, 0.0, 0.0, 0.0], "sideways")

    jumps = [i for i in range(200) if clip_spec(0, i)["motion"] == "jump"][:3]
    assert jumps
    for i in jumps:  # the centre's largest displacement is vertical
        clip = make_clip(0, i)
        d = clip.vertices.mean(1) - clip.vertices[0].mean(0)  # (T, 3)
        peak = d[np.abs(d).max(1).argmax()]
        assert abs(peak[1]) > 0.99 * np.abs(peak).max(), (i, peak)


def test_fixed_orientation_keeps_the_shapes_own_frame():
    """'fixed' does not turn a clip: a sway of a shape stays in its x-y plane (its rest pose is
    the shape's own, up to the clip's scale and shift), whatever the clip's rotation draws."""
    from data_prep.synthetic import clip_rotation, clip_spec, make_shape

    np.testing.assert_array_equal(clip_rotation([0.3, -1.2, 0.5, 2.0], "fixed"), np.eye(3))
    sways = [i for i in range(200) if clip_spec(0, i)["motion"] == "sway"][:3]
    assert sways
    for i in sways:
        s = clip_spec(0, i)
        clip, turned = make_clip(0, i, orientation="fixed"), make_clip(0, i)
        v, _, _ = make_shape(s["shape"], s["res"])
        np.testing.assert_allclose((clip.vertices[0] - clip.vertices[0].mean(0)) / s["scale"],
                                   v - v.mean(0), atol=1e-5)
        d = clip.vertices - clip.vertices[:1]  # (T, N, 3): a sway is a rotation about z
        assert np.abs(d[..., 2]).max() < 1e-4 * np.abs(d).max(), i
        assert np.abs((turned.vertices - turned.vertices[:1])[..., 2]).max() > 1e-2 * np.abs(d).max()


def _pairwise(x):
    return np.linalg.norm(x[:, None] - x[None], axis=-1)


def test_stretch_makes_new_proportions_and_keeps_rigid_motions_rigid():
    """--synthetic-stretch S: the rest pose scaled per axis by exp(S u), u in [-1, 1], before
    the motion: the same draws otherwise, a spin still rigid, a jointed shape keeps its height."""
    from data_prep.synthetic import clip_spec, stretch_rest

    spin = next(i for i in range(200) if clip_spec(0, i)["motion"] == "spin"
                and clip_spec(0, i)["shape"] not in ("limb", "figure"))
    plain, wide = make_clip(0, spin), make_clip(0, spin, stretch=0.5)
    assert plain.caption == wide.caption and plain.num_frames == wide.num_frames
    assert plain.vertices.shape == wide.vertices.shape
    # rigid: every pairwise distance of every frame equals frame 0's (200 vertices bound the N^2)
    v = wide.vertices[:, :200].astype(np.float64)
    d0 = _pairwise(v[0])
    for t in (5, len(v) - 1):
        np.testing.assert_allclose(_pairwise(v[t]), d0, atol=1e-4 * d0.max())
    # not the same shape up to a similarity: the ratio of the two rest poses' distances varies
    ratio = _pairwise(v[0])[np.triu_indices(len(v[0]), 1)] / np.maximum(
        _pairwise(plain.vertices[0, :200].astype(np.float64))[np.triu_indices(len(v[0]), 1)], 1e-9)
    assert ratio.max() / ratio.min() > 1.05
    assert np.exp(-0.5) - 1e-6 <= ratio.min() and ratio.max() <= np.exp(0.5) + 1e-6
    # the factors themselves, about the bounding-box centre; a jointed shape's height is kept
    rest = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 4.0]])
    out = stretch_rest(rest, [1.0, -1.0, 0.0], 0.5, "box")
    np.testing.assert_allclose(out.max(0) - out.min(0), [2 * np.exp(0.5), np.exp(-0.5), 4.0])
    np.testing.assert_allclose((out.max(0) + out.min(0)) / 2, [1.0, 0.5, 2.0])
    fig = stretch_rest(rest, [1.0, -1.0, 0.0], 0.5, "figure")
    assert fig[:, 1].tolist() == rest[:, 1].tolist()
    np.testing.assert_array_equal(stretch_rest(rest, [1.0, -1.0, 0.0], 0.0, "box"), rest)


def test_stretch_is_an_option_of_the_run(tmp_path):
    from data_prep.cli import main

    with pytest.raises(ValueError, match="synthetic_stretch"):
        PrepConfig(synthetic_stretch=-0.1)
    # part of the resume cache key: a stretched run does not reuse plain clips
    assert PrepConfig(synthetic_stretch=0.4).processing_json() != PrepConfig().processing_json()
    out = tmp_path / "shards"
    assert main(["--synthetic", "3", "--synthetic-stretch", "0.4", "--windows", "16", "--out", str(out), "-q"]) == 0
    manifest = json.loads(next(out.glob("DM_*_16f_train/manifest.json")).read_text())
    assert manifest["prep_config"]["synthetic_stretch"] == 0.4  # the shards record it
