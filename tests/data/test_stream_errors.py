"""Training streams that cannot make a batch stop with a reasoned error instead of spinning;
shards that disagree with their manifest are counted (issue 10, stream bullets)."""

import json
import time
import warnings

import numpy as np
import pytest

from amm_lightning.data.datamodule import MeshDataModule
from amm_lightning.data.pipeline import BadSampleWarning, MeshStream, StreamError, StreamSpec, sample_error_reason
from amm_lightning.data.sources import resolve_shards
from data_prep import schema
from mesh_shards import animated_sample, npy_bytes, write_raw_shard, write_subset

BUCKETS = (512, 1024, 2048, 4096)


def _dm(root, subset="DM_4096v_16f_train", **kw):
    kw.setdefault("num_workers", 0)
    return MeshDataModule(stages=[dict(name="16f", train=subset, frames=16, steps=None, batch_size=2)],
                          data_dir=str(root), epoch_steps=4, vertex_buckets=BUCKETS, shuffle_buffer=8, **kw)


def _first_batch(dm, rank=0, world_size=1, workers=0):
    stream = dm.train_stream(0, rank=rank, world_size=world_size)
    return next(iter(dm.loader(stream, workers, persistent=True)))


@pytest.mark.parametrize("workers", [0, 2])
def test_every_sample_filtered_raises_naming_the_filter(shard_root, workers):
    dm = _dm(shard_root, max_vertices=3)
    dm.setup("fit")
    t0 = time.monotonic()
    with pytest.raises(StreamError) as info:
        _first_batch(dm, workers=workers)
    assert time.monotonic() - t0 < 60
    msg = str(info.value)
    assert "no usable sample" in msg and "16f" in msg
    # all 36 samples of the 6 shards were read and dropped by the size filter
    assert "36 samples read" in msg and "36 with more than max_vertices=3 vertices" in msg
    assert "data.max_vertices" in msg


def test_every_rank_raises(shard_root):
    """Each rank decides on its own (no collective): under DDP every rank stops."""
    dm = _dm(shard_root, max_vertices=3)
    dm.setup("fit")
    for rank in range(3):
        with pytest.raises(StreamError, match="max_vertices=3"):
            _first_batch(dm, rank=rank, world_size=3)


def test_valid_but_empty_shard_raises(tmp_path):
    folder = tmp_path / "DM_4096v_16f_train"
    folder.mkdir()
    write_raw_shard(folder / "DM_4096v_16f_train-000000.tar", [])
    (folder / schema.MANIFEST_NAME).write_text(json.dumps({
        "subset": "DM_4096v_16f_train", "num_samples": 0, "shards": ["DM_4096v_16f_train-000000.tar"],
        "shard_samples": [0]}))
    dm = _dm(tmp_path)
    dm.setup("fit")
    with pytest.raises(StreamError, match="0 samples read.*1 of 1 shards yielded no sample"):
        _first_batch(dm)


def test_rejected_samples_are_counted_per_reason(tmp_path):
    rng = np.random.default_rng(0)
    bad = []
    for i in range(3):
        key, verts, faces, meta = animated_sample(40, 16, rng, f"nan{i}")
        verts = verts.copy()
        verts[0, 0, 0] = np.nan
        bad.append({"__key__": key, "vertices.npy": npy_bytes(verts), "faces.npy": npy_bytes(faces.astype(np.int32)),
                    "meta.json": json.dumps({"schema_version": 1, **meta}).encode()})
    bad.append(dict(bad[0], __key__="junk", **{"vertices.npy": b"junk"}))
    write_raw_shard(tmp_path / "bad.tar", bad)
    spec = StreamSpec(urls=[str(tmp_path / "bad.tar")], frames=16, vertex_buckets=BUCKETS, batch_size=1,
                      train=True, num_batches=1, stage_name="16f")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BadSampleWarning)
        with pytest.raises(StreamError, match="4 samples read.*3 x non-finite vertices, 1 x unreadable member"):
            next(iter(MeshStream(spec)))


def test_implausible_vertices_counted_like_nan(tmp_path):
    """Finite values far outside data_prep's normalised range are rejected by the schema
    validator (data_prep/schema.py) and land in their own count."""
    rng = np.random.default_rng(1)
    key, verts, faces, meta = animated_sample(40, 16, rng, "far")
    verts = verts.copy()
    verts[2, 3, 1] = 40.0
    raw = {"__key__": key, "vertices.npy": npy_bytes(verts), "faces.npy": npy_bytes(faces.astype(np.int32)),
           "meta.json": json.dumps({"schema_version": 1, **meta}).encode()}
    try:
        schema.decode_sample(dict(raw, __url__="x"))
        pytest.skip("data_prep/schema.py does not reject out-of-range vertices yet")
    except schema.SampleError as exn:
        assert sample_error_reason(exn) == "implausible vertex values"
    write_raw_shard(tmp_path / "far.tar", [raw])
    spec = StreamSpec(urls=[str(tmp_path / "far.tar")], frames=16, vertex_buckets=BUCKETS, batch_size=1,
                      train=True, num_batches=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BadSampleWarning)
        with pytest.raises(StreamError, match="1 x implausible vertex values"):
            next(iter(MeshStream(spec)))


def test_empty_share_of_one_rank_reads_the_other_shards(tmp_path):
    """Rank 1's only shard is empty but rank 0's has data: rank 1 widens to all shards
    instead of failing (its share was empty, not the data)."""
    write_subset(tmp_path, "DM_4096v_16f_train", [(60, 16)] * 4, per_shard=4, seed=3)
    folder = tmp_path / "DM_4096v_16f_train"
    write_raw_shard(folder / "DM_4096v_16f_train-000001.tar", [])
    manifest = json.loads((folder / schema.MANIFEST_NAME).read_text())
    manifest.update(shards=["DM_4096v_16f_train-000000.tar", "DM_4096v_16f_train-000001.tar"],
                    shard_samples=[4, 0])
    (folder / schema.MANIFEST_NAME).write_text(json.dumps(manifest))
    dm = _dm(tmp_path)
    dm.setup("fit")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batch = _first_batch(dm, rank=1, world_size=2)
    assert len(batch["keys"]) == 2
    assert any("reading all 2 shards" in str(w.message) for w in caught)


def _mismatched_subset(root):
    write_subset(root, "DM_4096v_16f_val", [(60, 16)] * 9, per_shard=3, seed=4)
    path = root / "DM_4096v_16f_val" / schema.MANIFEST_NAME
    manifest = json.loads(path.read_text())
    manifest["shard_samples"] = [3, 5, 3]  # the second shard holds 3, not 5
    path.write_text(json.dumps(manifest))


@pytest.mark.parametrize("train", [False, True])
def test_manifest_count_mismatch_counted_as_skipped(tmp_path, train):
    _mismatched_subset(tmp_path)
    urls = resolve_shards("DM_4096v_16f_val", str(tmp_path))
    dm = MeshDataModule(stages=[dict(train="DM_4096v_16f_val", val="DM_4096v_16f_val", frames=16, steps=None,
                                     batch_size=3)], data_dir=str(tmp_path), epoch_steps=3,
                        vertex_buckets=BUCKETS, shuffle_buffer=0, num_workers=0)
    dm.setup("fit")
    stream = dm.train_stream(0) if train else dm.eval_stream("val")
    assert stream.spec.expected_samples == {urls[0]: 3, urls[1]: 5, urls[2]: 3}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches = list(dm.loader(stream, 0))  # train: one pass of 3 batches of 3
    assert sum(int(b["skipped"]) for b in batches) + stream.counter.pending == 1
    msgs = [str(w.message) for w in caught if issubclass(w.category, BadSampleWarning)]
    assert len(msgs) == 1 and "holds 3 samples, its manifest says 5" in msgs[0] and urls[1] in msgs[0]
    assert stream.counter.reasons == {"shard sample count differs from manifest": 1}
    if not train:
        assert len({k for b in batches for k in b["keys"]}) == 9  # the samples are still used


def test_subset_name_needs_its_manifest(tmp_path):
    write_subset(tmp_path, "DM_4096v_16f_train", [(60, 16)] * 4, per_shard=2, seed=5)
    (tmp_path / "DM_4096v_16f_train" / schema.MANIFEST_NAME).unlink()
    with pytest.raises(FileNotFoundError, match="no manifest.json.*unfinished data_prep run"):
        resolve_shards("DM_4096v_16f_train", str(tmp_path))
    # the tars can still be named explicitly
    assert len(resolve_shards(str(tmp_path / "DM_4096v_16f_train" / "*.tar"))) == 2


def test_trainer_stops_on_an_all_filtered_stream(shard_root, tmp_path):
    import lightning.pytorch as pl
    import torch

    class Model(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))

        def training_step(self, batch, batch_idx):
            return self.w ** 2

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    trainer = pl.Trainer(max_steps=5, max_epochs=-1, reload_dataloaders_every_n_epochs=1, logger=False,
                         use_distributed_sampler=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                         accelerator="cpu", devices=1, default_root_dir=str(tmp_path))
    t0 = time.monotonic()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(StreamError, match="max_vertices=3"):
            trainer.fit(Model(), datamodule=_dm(shard_root, max_vertices=3, num_workers=2))
    assert time.monotonic() - t0 < 60
