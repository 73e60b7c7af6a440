"""VAELitModule on CUDA (marker gpu: skipped where CUDA is absent, tests/conftest.py):
bf16-mixed fit on padded batches, CUDA == CPU reconstruction metrics for the same weights,
EMA shadow on the device in float32, and the latent statistics pass on the device."""

from __future__ import annotations

import functools

import lightning.pytorch as pl
import pytest
import torch

from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.modules.optim import warmup_cosine
from amm_lightning.modules.vae_module import VAELitModule
from module_test_utils import DEMO_DECODER, ListDataModule, padded_batch

pytestmark = pytest.mark.gpu


def _module(net_kw: dict | None = None, **kw) -> VAELitModule:
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2, **(net_kw or {}))
    return VAELitModule(net, functools.partial(torch.optim.AdamW, lr=1e-3),
                        functools.partial(warmup_cosine, warmup_steps=2, total_steps=None), **kw)


def _trainer(tmp_path, **kw) -> pl.Trainer:
    return pl.Trainer(default_root_dir=tmp_path, accelerator="gpu", devices=1, logger=False,
                      enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                      enable_checkpointing=False, gradient_clip_val=1.0, **kw)


@pytest.mark.parametrize("precision,net_kw", [("bf16-mixed", None), ("32-true", None), ("bf16-mixed", DEMO_DECODER)])
def test_cuda_fit_on_padded_batches_is_finite(tmp_path, precision, net_kw):
    m = _module(net_kw, ema_decay=0.9)
    batches = [padded_batch((16, 11)), padded_batch((32, 20))]
    trainer = _trainer(tmp_path, precision=precision, max_steps=4)
    trainer.fit(m, datamodule=ListDataModule(batches))
    cm = trainer.callback_metrics
    for key in ("train/loss", "val/ave", "val/static_ave", "val/rho_abn_2", "val/ave_32f"):
        assert key in cm and torch.isfinite(cm[key]), key
    assert m.nonfinite_steps == 0
    assert all(p.device.type == "cuda" for p in m.net.parameters())
    shadow = m.ema.shadow
    assert all(s.device.type == "cuda" and s.dtype == torch.float32 for s in shadow.values())


def test_bf16_autocast_training_step_gives_finite_gradients():
    m = _module(ema_decay=None).cuda()
    batch = m.to_device(padded_batch((16, 11)))
    with torch.autocast("cuda", dtype=torch.bfloat16):
        loss = m.training_step(batch, 0)
    assert torch.isfinite(loss) and loss.dtype == torch.float32  # the loss is reduced in float32
    loss.backward()
    grads = [p.grad for p in m.net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_cuda_and_cpu_reconstruction_metrics_agree():
    m = _module(ema_decay=None).eval()
    batch = padded_batch((32, 20))
    with torch.no_grad():
        cpu = m.evaluation_metrics(batch, m(batch, sample_posterior=False))
        m.cuda()
        gb = m.to_device(batch)
        gpu = m.evaluation_metrics(gb, m(gb, sample_posterior=False))
    for name, value in cpu.items():
        torch.testing.assert_close(gpu[name].cpu(), value, rtol=1e-3, atol=1e-5, msg=name)


def test_latent_stats_on_cuda():
    m = _module(ema_decay=0.9).cuda()
    m.ema.init_from(m.net)
    stats = m.compute_latent_stats([padded_batch((16, 11))], use_ema=True)
    assert stats["traj"].mean.device.type == "cuda" and float(stats["traj"].count) > 0
    assert torch.isfinite(stats["traj"].std).all()
