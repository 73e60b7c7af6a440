import json
import warnings

import numpy as np
import pytest
import torch

from amm_lightning.data.bucketing import vertex_bucket
from amm_lightning.data.datamodule import MeshDataModule
from amm_lightning.data.pipeline import BadSampleWarning, MeshStream, StreamError, StreamSpec
from amm_lightning.data.sources import resolve_shards
from data_prep import schema
from mesh_shards import animated_sample, npy_bytes, truncate_file, write_raw_shard, write_subset

BUCKETS = (512, 1024, 2048, 4096)


def _dm(root, frames=32, **kw):
    stage = dict(name=f"{frames}f", train=f"DM_4096v_{frames}f_train", val=f"DM_4096v_{frames}f_val",
                 frames=frames, steps=kw.pop("steps", 10), batch_size=kw.pop("batch_size", 4))
    if "max_tokens" in kw:
        stage["max_tokens"] = kw.pop("max_tokens")
    kw.setdefault("num_workers", 0)
    kw.setdefault("vertex_buckets", BUCKETS)
    kw.setdefault("epoch_steps", 6)
    return MeshDataModule(stages=[stage], data_dir=str(root), **kw)


def _manifest_keys(root, subset):
    keys = []
    for url in resolve_shards(subset, str(root)):
        keys += [s.key for s in _read_all([url])]
    return keys


def _read_all(urls):
    from amm_lightning.data.pipeline import SkipCounter, raw_samples
    return [schema.decode_sample(r) for r in raw_samples(urls, SkipCounter())]


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("val_spec", ["DM_4096v_32f_val", "DM_4096v_32f_val/DM_4096v_32f_val-000000.tar"])
def test_val_ranks_disjoint_and_complete(shard_root, workers, val_spec):
    """2 simulated ranks: the multi-shard split (5 shards) and the one-shard case
    (fewer shards than ranks: split by sample index)."""
    dm = _dm(shard_root, val=val_spec)
    dm.setup("fit")
    per_rank = []
    for rank in range(2):
        loader = dm.loader(dm.eval_stream("val", rank=rank, world_size=2), workers)
        per_rank.append([k for batch in loader for k in batch["keys"]])
    expected = [s.key for s in _read_all(resolve_shards(val_spec, str(shard_root)))]
    a, b = per_rank
    assert a and b
    assert not set(a) & set(b)
    assert sorted(a + b) == sorted(expected)  # each sample exactly once


def test_rank_from_environment(shard_root, monkeypatch):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    dm = _dm(shard_root)
    assert dm.eval_stream("val").spec.rank == 1 and dm.eval_stream("val").spec.world_size == 2


def test_val_is_deterministic_and_uncropped_at_start(shard_root):
    dm = _dm(shard_root, frames=32)
    runs = [[(k, b["vertices"][i]) for b in dm.loader(dm.eval_stream("val"), 0)
             for i, k in enumerate(b["keys"])] for _ in range(2)]
    assert [k for k, _ in runs[0]] == [k for k, _ in runs[1]]
    originals = {s.key: s for s in _read_all(resolve_shards("DM_4096v_32f_val", str(shard_root)))}
    for key, v in runs[0]:
        src = originals[key].vertices
        t = min(src.shape[0], 32)
        torch.testing.assert_close(v[:t, :src.shape[1]], torch.from_numpy(src[:t]))


@pytest.mark.parametrize("frames", [16, 32, 64])
@pytest.mark.parametrize("workers", [0, 2])
def test_train_batches_share_chunks_and_bucket(shard_root, frames, workers):
    dm = _dm(shard_root, frames=frames, shuffle_buffer=8)
    loader = dm.loader(dm.train_stream(0), workers)
    assert len(loader) == 6
    batches = list(loader)
    assert len(batches) == 6
    for b in batches:
        chunks = b["num_chunks"]
        assert (chunks == chunks[0]).all()
        assert b["vertices"].shape[1] == 16 * int(chunks[0]) <= frames
        buckets = {vertex_bucket(int(n), BUCKETS) for n in b["num_vertices"]}
        assert len(buckets) == 1
        # padded to the batch max, not to the bucket edge
        assert b["vertices"].shape[2] == int(b["num_vertices"].max())
        assert b["vertices"].shape[0] <= 4


def test_token_budget_respected(shard_root):
    budget = 6000
    dm = _dm(shard_root, frames=64, batch_size=None, max_tokens=budget, steps=30, epoch_steps=30)
    sizes = []
    for b in dm.loader(dm.train_stream(0), 0):
        B, T, N, _ = b["vertices"].shape
        slots = B * N * (T // 16)
        sizes.append(B)
        assert slots <= budget or B == 1  # a single oversized sample still goes alone
    assert max(sizes) > 1


def test_seeds_reproducible_and_distinct(shard_root):
    dm = _dm(shard_root, frames=32, shuffle_buffer=8)

    def keys(**kw):
        return [k for b in dm.loader(dm.train_stream(0, **kw), 0) for k in b["keys"]]

    assert keys(epoch=0, rank=0, world_size=2) == keys(epoch=0, rank=0, world_size=2)
    assert keys(epoch=0, rank=0, world_size=2) != keys(epoch=1, rank=0, world_size=2)
    assert keys(epoch=0, rank=0, world_size=2) != keys(epoch=0, rank=1, world_size=2)


def test_train_ranks_resample_disjoint_shards(shard_root):
    dm = _dm(shard_root, frames=16)
    urls = [set(b["keys"]) for r in range(2) for b in dm.loader(dm.train_stream(0, rank=r, world_size=2), 0)]
    rank0 = set().union(*urls[:6])
    rank1 = set().union(*urls[6:])
    strip = lambda ks: {k.split("@")[0] for k in ks}  # noqa: E731
    assert not strip(rank0) & strip(rank1)  # 6 shards over 2 ranks: node splitter first


def test_crop_windows_are_contiguous_slices(tmp_path):
    key, verts, faces, meta = animated_sample(100, 80, np.random.default_rng(1), "long")
    subset = tmp_path / "long.tar"
    write_raw_shard(subset, [schema.encode_sample(key, verts, faces, meta)])
    spec = StreamSpec(urls=[str(subset)], frames=32, vertex_buckets=BUCKETS, batch_size=1,
                      train=True, num_batches=8)
    starts = set()
    for b in MeshStream(spec):
        k = b["keys"][0]
        start = int(k.split("@")[1]) if "@" in k else 0
        starts.add(start)
        assert b["frame_mask"].all() and b["vertices"].shape[1] == 32
        torch.testing.assert_close(b["vertices"][0], torch.from_numpy(verts[start:start + 32]))
        # normals are those of the crop's first frame
        from amm_lightning.geometry import vertex_normals_np
        torch.testing.assert_close(b["normals"][0], torch.from_numpy(vertex_normals_np(verts[start], faces)),
                                   atol=1e-5, rtol=1e-5)
    assert len(starts) > 1 and all(0 <= s <= 48 for s in starts)


def test_short_sequence_padded_with_frame_mask(tmp_path):
    key, verts, faces, meta = animated_sample(50, 20, np.random.default_rng(2), "short")
    path = tmp_path / "short.tar"
    write_raw_shard(path, [schema.encode_sample(key, verts, faces, meta)])
    spec = StreamSpec(urls=[str(path)], frames=64, vertex_buckets=BUCKETS, batch_size=1, train=False)
    (b,) = list(MeshStream(spec))
    assert b["vertices"].shape[1] == 32 and int(b["num_chunks"][0]) == 2
    assert b["frame_mask"][0, :20].all() and not b["frame_mask"][0, 20:].any()
    assert (b["vertices"][0, 20:] == 0).all()


def _bad_members(tmp_path):
    rng = np.random.default_rng(3)
    good = [schema.encode_sample(*animated_sample(80, 16, rng, f"good{i}")) for i in range(4)]
    key, verts, faces, meta = animated_sample(80, 16, rng, "nan")
    nan_verts = verts.copy()
    nan_verts[3, 5, 1] = np.nan
    nan_sample = {"__key__": "nan", "vertices.npy": npy_bytes(nan_verts),
                  "faces.npy": npy_bytes(faces.astype(np.int32)),
                  "meta.json": json.dumps({"schema_version": 1, **meta}).encode()}
    shape_sample = dict(nan_sample, __key__="shape", **{"vertices.npy": npy_bytes(verts[:, :, :2].copy())})
    junk_sample = dict(nan_sample, __key__="junk", **{"vertices.npy": b"not an npy file"})
    write_raw_shard(tmp_path / "bad-000000.tar", [good[0], nan_sample, good[1], shape_sample, junk_sample, good[2]])
    write_subset(tmp_path, "DM_4096v_16f_test", [(200, 16)] * 12, per_shard=12)
    big = tmp_path / "DM_4096v_16f_test" / "DM_4096v_16f_test-000000.tar"
    truncate_file(big, 0.5)
    return [str(tmp_path / "bad-000000.tar"), str(big)]


def test_bad_samples_skipped_with_counted_warning(tmp_path):
    urls = _bad_members(tmp_path)
    spec = StreamSpec(urls=urls, frames=16, vertex_buckets=BUCKETS, batch_size=2, train=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches = list(MeshStream(spec))
    keys = [k for b in batches for k in b["keys"]]
    skipped = sum(int(b["skipped"]) for b in batches)
    bad_warnings = [w for w in caught if issubclass(w.category, BadSampleWarning)]
    assert {"good0", "good1", "good2"} <= set(keys)
    assert not {"nan", "shape", "junk"} & set(keys)
    # 3 bad members + the truncated tar (and maybe its last partial sample)
    assert skipped >= 4 and skipped == len(bad_warnings)
    msgs = " ".join(str(w.message) for w in bad_warnings)
    assert "NaN" in msgs and "(T, N, 3)" in msgs and "unreadable" in msgs


def test_bad_samples_counted_across_workers(tmp_path):
    urls = _bad_members(tmp_path)
    spec = StreamSpec(urls=urls, frames=16, vertex_buckets=BUCKETS, batch_size=2, train=False)
    loader = torch.utils.data.DataLoader(MeshStream(spec), batch_size=None, num_workers=2)
    batches = list(loader)
    assert sum(int(b["skipped"]) for b in batches) >= 4
    assert {"good0", "good1", "good2"} <= {k for b in batches for k in b["keys"]}


def test_unreadable_everything_fails_instead_of_spinning(tmp_path):
    spec = StreamSpec(urls=[str(tmp_path / "gone.tar")], frames=16, vertex_buckets=BUCKETS,
                      batch_size=2, train=True, num_batches=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(StreamError, match="no usable sample.*1 x unreadable shard"):
            next(iter(MeshStream(spec)))


def test_missing_pattern_fails_at_setup(shard_root):
    dm = MeshDataModule(stages=[dict(train="DM_4096v_16f_train", frames=16, steps=5, batch_size=2),
                                dict(train="DM_8192v_32f_train", frames=32, steps=5, batch_size=2)],
                        data_dir=str(shard_root))
    with pytest.raises(FileNotFoundError, match="DM_8192v_32f_train"):
        dm.setup("fit")


def test_max_vertices_filter(shard_root):
    dm = _dm(shard_root, frames=16, max_vertices=1000)
    for b in dm.loader(dm.train_stream(0), 0):
        assert int(b["num_vertices"].max()) <= 1000


def test_rest_normalise_scales_by_the_first_frame_and_maps_back(shard_root):
    """normalise="rest" (the generator's data): every clip's first frame is centred on its
    centroid with max |v| = 0.5, later frames may leave the cube, and (center, scale) still
    map each vertex back to the same original position as data_prep's coordinates do."""
    from amm_lightning.geometry import rest_normalise

    def stream(mode):
        urls = resolve_shards("DM_4096v_32f_val", str(shard_root))
        return MeshStream(StreamSpec(urls=urls, frames=32, vertex_buckets=BUCKETS, batch_size=4, train=False,
                                     normalise=mode))

    seen = 0
    for prep, rest in zip(stream("prep"), stream("rest")):
        assert prep["keys"] == rest["keys"]
        for b in range(len(prep["keys"])):
            n, t = int(prep["num_vertices"][b]), int(prep["frame_mask"][b].sum())
            vp, vr = prep["vertices"][b, :t, :n].double(), rest["vertices"][b, :t, :n].double()
            v0 = vr[0]
            assert v0.mean(0).abs().max() < 1e-5 and abs(v0.abs().max().item() - 0.5) < 1e-5
            orig_p = vp * prep["scale"][b].double() + prep["center"][b].double()
            orig_r = vr * rest["scale"][b].double() + rest["center"][b].double()
            assert (orig_p - orig_r).abs().max() <= 1e-5 * max(1.0, orig_p.abs().max().item())
            assert torch.allclose(prep["normals"][b, :n], rest["normals"][b, :n], atol=1e-5)  # scale-free
            seen += 1
    assert seen >= 10
    flat = np.zeros((2, 5, 3), np.float32)  # zero extent: left as it is
    v, c, s = rest_normalise(flat, np.ones(3), 2.0)
    assert v is flat and s == 2.0
    with pytest.raises(ValueError, match="data.normalise"):
        _dm(shard_root, normalise="bbox")
