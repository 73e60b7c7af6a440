"""fast_dev_run of the VAE LightningModule on shards that data_prep builds from the real
sample meshes (../shared/data/real), read through MeshDataModule."""

import functools
import warnings

import lightning.pytorch as pl
import pytest
import torch

from amm_lightning.data.curriculum import CurriculumCallback
from amm_lightning.data.datamodule import MeshDataModule


@pytest.fixture(scope="module")
def real_shards(real_data_dir, tmp_path_factory):
    prep = pytest.importorskip("data_prep.pipeline")
    out = tmp_path_factory.mktemp("real_shards")
    summary = prep.prepare([str(real_data_dir)], out, windows=(16, 32), subset_max_vertices=(4096,))
    assert summary["subsets"]["DM_4096v_16f_train"] > 0
    return out


def test_real_shards_stream_without_skips(real_shards):
    dm = MeshDataModule(stages=[dict(train="DM_4096v_32f_train", val="DM_4096v_32f_val", frames=32,
                                     steps=3, batch_size=4)], data_dir=str(real_shards), num_workers=0)
    dm.setup("fit")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a BadSampleWarning here would be a schema mismatch
        val = list(dm.val_dataloader())
        train = list(dm.train_dataloader())
    assert len(train) == 3 and val
    assert sum(int(b["skipped"]) for b in train + val) == 0


def test_vae_fast_dev_run_on_real_shards(real_shards, tmp_path):
    vae_module = pytest.importorskip("amm_lightning.modules.vae_module")
    dymesh = pytest.importorskip("amm_lightning.models.dymesh_vae")
    torch.manual_seed(0)
    net = dymesh.DyMeshVAEFlex(preset="tiny")
    model = vae_module.VAELitModule(net=net, optimizer=functools.partial(torch.optim.AdamW, lr=1e-3),
                                    scheduler=None, ema_decay=None)
    dm = MeshDataModule(
        stages=[dict(name="16f", train="DM_4096v_16f_train", val="DM_4096v_16f_val", frames=16, steps=2),
                dict(name="32f", train="DM_4096v_32f_train", val="DM_4096v_32f_val", frames=32, steps=2)],
        data_dir=str(real_shards), batch_size=2, max_tokens=4096, num_workers=1, epoch_steps=2,
        vertex_buckets=(256, 512, 1024, 2048, 4096))
    trainer = pl.Trainer(fast_dev_run=True, accelerator="cpu", devices=1, logger=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         reload_dataloaders_every_n_epochs=1, use_distributed_sampler=False,
                         default_root_dir=str(tmp_path), callbacks=[CurriculumCallback()])
    trainer.fit(model, datamodule=dm)
    assert trainer.state.finished and trainer.global_step == 1
    assert all(torch.isfinite(p).all() for p in model.parameters())
