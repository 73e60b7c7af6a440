"""The training stream covers its subset across short epochs, and debug=overfit holds the
batches fixed (issue 9 item 1)."""

import warnings

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from amm_lightning.data.coverage import simulate_training, source_of
from amm_lightning.data.datamodule import MeshDataModule
from mesh_shards import write_subset

SOURCES, WINDOWS = 24, 8  # 192 samples


@pytest.fixture(scope="module")
def demo_like(tmp_path_factory):
    """Like the demo's DM_4096v_16f_train before data_prep shuffled across shards: every
    source's windows next to each other, in source order, over two shards."""
    root = tmp_path_factory.mktemp("demo_like")
    rng = np.random.default_rng(5)
    keys, sizes = [], []
    for src in range(SOURCES):
        n = int(rng.integers(30, 300))
        for w in range(WINDOWS):
            keys.append(f"src{src:03d}__clip__s{8 * w:05d}_16f")
            sizes.append((n, 16))
    write_subset(root, "DM_4096v_16f_train", sizes, per_shard=96, seed=1, keys=keys)
    return root, set(keys)


def _dm(root, **kw):
    kw.setdefault("shuffle_buffer", 32)
    kw.setdefault("num_workers", 0)
    return MeshDataModule(stages=[dict(name="16f", train="DM_4096v_16f_train", frames=16, steps=None,
                                       batch_size=4)],
                          data_dir=str(root), epoch_steps=kw.pop("epoch_steps", 10),
                          vertex_buckets=(64, 128, 256, 512), **kw)


@pytest.mark.parametrize("workers", [0, 2])
def test_short_epochs_cover_the_whole_subset(demo_like, workers):
    """60 steps of batch 4 in 6 epochs of 10 steps = 240 draws from 192 samples. A stream
    restarted every epoch sees only the first ~10 x 4 + buffer samples (<= 80, ~10 sources)."""
    root, keys = demo_like
    dm = _dm(root, num_workers=workers)
    dm.setup("fit")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cov, batches = simulate_training(dm, 60)
    dm.teardown("fit")
    assert cov.steps == 60 and cov.samples_seen == 240
    assert cov.distinct <= keys
    assert len(cov.distinct) >= 0.9 * len(keys), f"{len(cov.distinct)} of {len(keys)} samples seen"
    assert cov.sources == {source_of(k) for k in keys}
    # consecutive epochs do not replay each other
    assert batches[:10] != batches[10:20]


def test_resumed_stream_is_seeded_by_its_start_step(demo_like):
    root, _ = demo_like
    dm = _dm(root)
    dm.setup("fit")
    first = [b["keys"] for b in dm.loader(dm.train_stream(0), 0)]
    again = [b["keys"] for b in dm.loader(dm.train_stream(0), 0)]
    resumed = [b["keys"] for b in dm.loader(dm.train_stream(20), 0)]
    assert first == again and first != resumed


def test_shard_order_differs_between_ranks_and_workers(tmp_path):
    """8 one-sample shards: the first sample each (rank, worker) reads is the first of its
    own shuffled shard order."""
    write_subset(tmp_path, "DM_4096v_16f_train", [(40, 16)] * 8, per_shard=1, seed=2)
    dm = MeshDataModule(stages=[dict(train="DM_4096v_16f_train", frames=16, steps=None, batch_size=1)],
                        data_dir=str(tmp_path), epoch_steps=8, shuffle_buffer=0, num_workers=0)
    dm.setup("fit")
    orders = {}
    for rank in range(2):
        stream = dm.train_stream(0, rank=rank, world_size=2)
        orders[rank] = [b["keys"][0] for b in dm.loader(stream, 0)]
    # each rank cycles through its own 4 shards, each pass in a new order
    for rank, keys in orders.items():
        assert len(set(keys[:4])) == 4 and set(keys[:4]) == set(keys[4:])
    assert not set(orders[0]) & set(orders[1])
    passes = [orders[r][p * 4:(p + 1) * 4] for r in range(2) for p in range(2)]
    assert len({tuple(p) for p in passes}) > 1  # not the same order every pass / rank


class KeyRecorder(pl.LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.keys: list[list[str]] = []
        self.vertices: list[torch.Tensor] = []

    def training_step(self, batch, batch_idx):
        self.keys.append(list(batch["keys"]))
        self.vertices.append(batch["vertices"].clone())
        batch["vertices"].mul_(0)  # an in-place edit must not leak into the next epoch
        return (self.w - 1) ** 2

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit(dm, tmp_path, max_steps, **trainer_kw):
    model = KeyRecorder()
    trainer = pl.Trainer(max_steps=max_steps, max_epochs=-1, reload_dataloaders_every_n_epochs=1,
                         use_distributed_sampler=False, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         limit_val_batches=0, accelerator="cpu", devices=1, default_root_dir=str(tmp_path),
                         **trainer_kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(model, datamodule=dm)
    return model


@pytest.mark.parametrize("workers", [0, 2])
def test_trainer_epochs_continue_the_stream(demo_like, tmp_path, workers):
    root, keys = demo_like
    model = _fit(_dm(root, num_workers=workers, epoch_steps=5), tmp_path, 60)
    seen = {k.split("@")[0] for b in model.keys for k in b}
    assert len(model.keys) == 60
    assert len(seen) >= 0.9 * len(keys)
    assert model.keys[:5] != model.keys[5:10]


@pytest.mark.parametrize("workers", [0, 2])
def test_overfit_batches_repeat_exactly(demo_like, tmp_path, workers):
    root, _ = demo_like
    model = _fit(_dm(root, num_workers=workers), tmp_path, 8, overfit_batches=2)
    assert len(model.keys) == 8
    assert model.keys[0] != model.keys[1]
    for epoch in range(1, 4):
        assert model.keys[2 * epoch:2 * epoch + 2] == model.keys[:2]
        for i in range(2):
            torch.testing.assert_close(model.vertices[2 * epoch + i], model.vertices[i], rtol=0, atol=0)
    assert model.vertices[0].abs().sum() > 0
