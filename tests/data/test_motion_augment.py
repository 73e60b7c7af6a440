"""data.augment: a rigid motion (random_rigid_motion) or a heading (random_heading) composed onto
a clip, re-normalised; augment_clip applies them in the training stream only."""

import numpy as np
import pytest

from amm_lightning.data.augment import augment_clip, random_heading, random_rigid_motion
from data_prep.process import normalise
from data_prep.synthetic import make_clip


@pytest.fixture(scope="module")
def clip():
    v, center, scale = normalise(make_clip(0, 7).vertices[:16].astype(np.float64))
    return v, center, scale


def _pairwise(frame, idx):
    return np.linalg.norm(frame[idx[:, 0]] - frame[idx[:, 1]], axis=-1)


def test_rigid_on_a_static_clip_and_maps_back(clip):
    v, center, scale = clip
    static = np.repeat(v[:1], 16, 0)  # a static clip: every frame is the rest pose
    for seed in range(6):
        out, c2, s2 = random_rigid_motion(static, center, scale, np.random.default_rng(seed))
        assert out.shape == static.shape and out.dtype == np.float32
        orig_in = static * scale + center
        orig_out = out.astype(np.float64) * s2 + c2
        np.testing.assert_allclose(orig_out[0], orig_in[0], atol=1e-4 * scale)  # frame 0 kept
        idx = np.random.default_rng(0).integers(0, v.shape[1], (200, 2))
        for t in range(16):  # every frame is a rigid copy of the rest pose
            np.testing.assert_allclose(_pairwise(orig_out[t], idx), _pairwise(orig_in[0], idx), atol=1e-4 * scale)
        # data_prep's window rule holds again: frame-0 centroid at 0, everything inside the cube
        np.testing.assert_allclose(out[0].mean(0), 0, atol=1e-5)
        assert np.abs(out).max() == pytest.approx(0.5, abs=1e-5)
    moved = [np.abs(random_rigid_motion(static, center, scale, np.random.default_rng(s))[0] - static).max()
             for s in range(6)]
    assert max(moved) > 0.05  # it does move


def test_keeps_the_clips_own_motion(clip):
    v, center, scale = clip
    out, c2, s2 = random_rigid_motion(v, center, scale, np.random.default_rng(3))
    # the composition is rigid per frame: distances within each frame are the clip's own
    idx = np.random.default_rng(1).integers(0, v.shape[1], (100, 2))
    for t in (0, 7, 15):
        np.testing.assert_allclose(_pairwise(out[t] * s2, idx), _pairwise(v[t] * scale, idx), rtol=1e-4, atol=1e-6)


def test_heading_turns_every_frame_alike_about_up(clip):
    v, center, scale = clip
    orig_in = v * scale + center
    turns = []
    for seed in range(6):
        out, c2, s2 = random_heading(v, center, scale, np.random.default_rng(seed))
        orig_out = out.astype(np.float64) * s2 + c2
        # one rotation about +y about frame 0's centroid, the same in every frame
        c = orig_in[0].mean(0)
        a, b = (orig_in - c).reshape(-1, 3), (orig_out - c).reshape(-1, 3)
        np.testing.assert_allclose(b[:, 1], a[:, 1], atol=1e-4 * scale)  # heights kept
        r = np.linalg.lstsq(a[:, [0, 2]], b[:, [0, 2]], rcond=None)[0]  # (2, 2) x-z map
        np.testing.assert_allclose(r @ r.T, np.eye(2), atol=1e-4)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-4)
        np.testing.assert_allclose(a[:, [0, 2]] @ r, b[:, [0, 2]], atol=1e-4 * scale)
        turns.append(abs(np.arctan2(r[0, 1], r[0, 0])))
        np.testing.assert_allclose(out[0].mean(0), 0, atol=1e-5)  # the window rule again
        assert np.abs(out).max() == pytest.approx(0.5, abs=1e-5)
    assert max(turns) > 0.5  # it does turn


def test_augment_clip_draws_nothing_at_zero(clip):
    v, center, scale = clip
    g = np.random.default_rng(5)
    out, c2, s2 = augment_clip(v, center, scale, g, heading=0.0, motion=0.0)
    assert out is v and s2 == scale
    assert g.random() == np.random.default_rng(5).random()  # the stream's draws are unchanged
    turned = augment_clip(v, center, scale, np.random.default_rng(5), heading=1.0)[0]
    assert not np.allclose(turned, v, atol=1e-3)


def test_stream_applies_it_to_training_only(tmp_path):
    from amm_lightning.data.datamodule import MeshDataModule
    from data_prep.pipeline import prepare
    from data_prep.synthetic import synthetic_sources

    prepare([], tmp_path, sources=synthetic_sources(4, 0), windows=(16,), subset_max_vertices=(4096,))
    name = next(p.name for p in tmp_path.glob("DM_4096v_16f_train"))

    def first_batch(p, split, kind="motion_augment"):
        dm = MeshDataModule(stages=[{"name": "a", "train": name, "val": name, "frames": 16, "batch_size": 2}],
                            data_dir=str(tmp_path), num_workers=0, shuffle_buffer=0, prefetch_factor=None,
                            rank=0, world_size=1, epoch_steps=1, **{kind: p})
        dm.setup("fit")
        stream = dm.train_stream(0) if split == "train" else dm.eval_stream("val", 0)
        return next(iter(stream))

    base, aug = first_batch(0.0, "train"), first_batch(1.0, "train")
    assert base["keys"] == aug["keys"]
    ev0, ev1 = first_batch(0.0, "val"), first_batch(1.0, "val")  # evaluation never augments
    assert ev0["keys"] == ev1["keys"] and (ev0["vertices"] == ev1["vertices"]).all()
    assert not np.allclose(base["vertices"].numpy(), aug["vertices"].numpy(), atol=1e-3)
    assert (aug["vertices"].abs().amax() <= 0.5 + 1e-5).item()
    turned = first_batch(1.0, "train", "heading_augment")
    assert turned["keys"] == base["keys"]
    assert not np.allclose(base["vertices"].numpy(), turned["vertices"].numpy(), atol=1e-3)
    ev2 = first_batch(1.0, "val", "heading_augment")
    assert (ev0["vertices"] == ev2["vertices"]).all()
    with pytest.raises(ValueError, match="motion_augment"):
        MeshDataModule(stages=[{"name": "a", "train": name, "frames": 16, "batch_size": 2}], motion_augment=2.0)
    with pytest.raises(ValueError, match="heading_augment"):
        MeshDataModule(stages=[{"name": "a", "train": name, "frames": 16, "batch_size": 2}], heading_augment=-0.1)
