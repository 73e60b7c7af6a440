"""Issue #5 "done when": the tiny VAE (conf/model/vae_tiny.yaml), trained on CPU for a few
hundred steps on shards prepared from the real sample files, reaches a clearly lower AVE
than at step 0. Shards: data_prep.prepare on greenman.glb (skinned, 180 vertices after
welding) and AnimatedMorphCube.glb (morph targets, 8 vertices), 16-frame windows."""

from __future__ import annotations

import time

import hydra
import lightning.pytorch as pl
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from amm_lightning.data.datamodule import MeshDataModule
from amm_lightning.modules.callbacks import LatentStatsCallback
from amm_lightning.modules.metrics import ave
from amm_lightning.train import CONF_DIR
from data_prep.pipeline import prepare

STEPS = 300


@pytest.fixture(scope="module")
def real_shards(tmp_path_factory, real_data_dir):
    out = tmp_path_factory.mktemp("real_shards")
    summary = prepare([real_data_dir / "greenman.glb", real_data_dir / "AnimatedMorphCube.glb"], out, windows=(16,))
    assert summary["samples_written"] > 0, summary
    return out


def tiny_module(**overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["model=vae_tiny"] + [f"model.{k}={v}" for k, v in overrides.items()])
    GlobalHydra.instance().clear()
    return hydra.utils.instantiate(cfg.model, _convert_="object")


def test_tiny_vae_ave_drops_on_real_shards(real_shards, tmp_path):
    pl.seed_everything(0, workers=True)
    # every window of every split: this checks that training fits the data (reconstruction
    # error on the clips it trains on), not generalisation from two identities
    shards = str(real_shards / "DM_4096v_16f_*" / "*.tar")
    dm = MeshDataModule(stages=[{"name": "16f", "frames": 16, "train": shards, "val": shards}],
                        batch_size=2, epoch_steps=50, num_workers=0, shuffle_buffer=16,
                        vertex_buckets=[64, 256, 512], max_vertices=512, seed=0)
    model = tiny_module()
    stats = LatentStatsCallback(dirpath=str(tmp_path / "stats"), max_batches=None)
    trainer = pl.Trainer(default_root_dir=tmp_path, accelerator="cpu", devices=1, max_steps=STEPS,
                         max_epochs=-1, limit_val_batches=0, num_sanity_val_steps=0,
                         reload_dataloaders_every_n_epochs=1, gradient_clip_val=1.0,
                         enable_checkpointing=False, logger=False, enable_progress_bar=False,
                         enable_model_summary=False, callbacks=[stats])
    evaluator = pl.Trainer(default_root_dir=tmp_path, accelerator="cpu", devices=1, logger=False,
                           enable_progress_bar=False, enable_model_summary=False)
    before = evaluator.validate(model, datamodule=dm, verbose=False)[0]
    t0 = time.perf_counter()
    trainer.fit(model, datamodule=dm)
    seconds = time.perf_counter() - t0
    after_ema = evaluator.validate(model, datamodule=dm, verbose=False)[0]
    model.ema_eval = False
    after_live = evaluator.validate(model, datamodule=dm, verbose=False)[0]
    # reference: a "reconstruction" that keeps the rest pose in every frame
    static = [ave(b["vertices"][:, :1].expand_as(b["vertices"]), b["vertices"], b["vertex_mask"], b["frame_mask"])
              for b in dm.val_dataloader()]
    static_ave = float(torch.cat(static).mean())
    print(f"\n[AVE] static rest pose: {static_ave:.5f}; step 0: {before['val/ave']:.5f}  step {trainer.global_step}: "
          f"{after_ema['val/ave']:.5f} (EMA weights), {after_live['val/ave']:.5f} (live weights); "
          f"rho_abn_2 {before['val/rho_abn_2']:.4f} -> {after_ema['val/rho_abn_2']:.4f}; "
          f"fit {seconds:.1f} s")
    assert trainer.global_step == STEPS
    # the output head is zero-initialised: step 0 IS the rest pose (no motion), so "clearly
    # lower than step 0" means clearly better than not moving at all
    assert abs(before["val/ave"] - static_ave) < 1e-4 * max(1.0, static_ave)
    assert after_ema["val/ave"] < 0.75 * before["val/ave"]
    assert after_live["val/ave"] < 0.75 * before["val/ave"]
    assert (tmp_path / "stats" / "latent_stats.json").is_file()
