"""Two CPU processes (gloo, ddp_spawn): the module's collective paths under DDP.

Rank 0 sees 16-frame batches, rank 1 32-frame batches, and rank 1's second training batch
holds a NaN. Must hold: no hang (a skip on one rank only would leave rank 0 waiting in
the gradient all-reduce); the non-finite step is counted on both ranks; per-frame-count
metrics from either rank reach the log; the latent statistics merge both ranks' data."""

from __future__ import annotations

import functools
import json
from datetime import timedelta

import lightning.pytorch as pl
import torch
from lightning.pytorch.strategies import DDPStrategy

from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.modules.callbacks import LatentStatsCallback
from amm_lightning.modules.optim import warmup_cosine
from amm_lightning.modules.vae_module import VAELitModule
from module_test_utils import PerRankDataModule, padded_batch


def test_ddp_two_ranks_nonfinite_metrics_and_latent_stats(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # spawned ranks: one thread each on a 2-core box
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2)
    model = VAELitModule(net, functools.partial(torch.optim.AdamW, lr=1e-3),
                         functools.partial(warmup_cosine, warmup_steps=1, total_steps=None), ema_decay=0.9)
    r0 = [padded_batch((16, 11)), padded_batch((16, 16))]
    broken = padded_batch((32, 20))
    broken["vertices"][1, 5, 2, 0] = float("nan")
    r1 = [padded_batch((32, 20)), broken]
    val = [[padded_batch((16, 11))], [padded_batch((32, 20)), padded_batch((32, 32))]]
    dm = PerRankDataModule([r0, r1], val)
    trainer = pl.Trainer(
        default_root_dir=tmp_path, accelerator="cpu", devices=2, max_steps=4,
        # a hang turns into an error after a minute instead of blocking the suite
        strategy=DDPStrategy(start_method="spawn", process_group_backend="gloo", timeout=timedelta(seconds=60)),
        logger=False, enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
        enable_checkpointing=False, use_distributed_sampler=False, gradient_clip_val=1.0,
        callbacks=[LatentStatsCallback(dirpath=str(tmp_path / "stats"), max_batches=None)])
    trainer.fit(model, datamodule=dm)
    cm = trainer.callback_metrics
    assert cm["train/nonfinite_steps"].item() == 2.0  # the broken batch came twice (2 epochs)
    for key in ("val/ave", "val/ave_16f", "val/ave_32f", "val/rho_abn_2_32f"):
        assert key in cm and torch.isfinite(cm[key]), key
    # every rank's latents are in the file: count = valid tokens over both ranks' val data
    doc = json.loads((tmp_path / "stats" / "latent_stats.json").read_text())
    n_vertex = 0
    with torch.no_grad():
        for b in val[0] + val[1]:
            n_vertex += int(model(b, sample_posterior=False).token_mask.sum())
    assert doc["vertex"]["count"] == n_vertex
    assert doc["meta"]["world_size"] == 2
