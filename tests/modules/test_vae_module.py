"""VAELitModule with the real DyMeshVAEFlex at a tiny size: loss masking, non-finite guard,
fit under fp32 and bf16-mixed, validation keys per frame count, EMA in checkpoints and
resume, the latent statistics callback, the scheduler wiring, and the model configs."""

from __future__ import annotations

import functools
import json

import lightning.pytorch as pl
import pytest
import torch

from amm_lightning.modules.callbacks import LatentStatsCallback
from amm_lightning.modules.optim import warmup_cosine
from amm_lightning.modules.vae_module import EMA_CHECKPOINT_KEY, VAELitModule
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from module_test_utils import DEMO_DECODER, ListDataModule, StandInVAE, padded_batch


def tiny_net(**kw) -> DyMeshVAEFlex:
    return DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, dec_blocks=2, **kw)


def make_module(**kw) -> VAELitModule:
    torch.manual_seed(0)
    kw.setdefault("optimizer", functools.partial(torch.optim.AdamW, lr=1e-3, weight_decay=0.01))
    kw.setdefault("scheduler", functools.partial(warmup_cosine, warmup_steps=2, total_steps=None))
    return VAELitModule(net=kw.pop("net", None) or tiny_net(), **kw)


def make_trainer(tmp_path, **kw) -> pl.Trainer:
    kw.setdefault("max_steps", 4)
    return pl.Trainer(default_root_dir=tmp_path, accelerator="cpu", devices=1, logger=False,
                      enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                      gradient_clip_val=1.0, **kw)


def test_training_step_on_padded_batch_is_finite():
    m = make_module()
    loss = m.training_step(padded_batch(), 0)
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in m.net.parameters() if p.grad is not None)


def test_nonfinite_loss_is_zeroed_with_zero_grads():
    m = make_module()
    b = padded_batch()
    b["vertices"][0, 3, 0, 0] = float("nan")
    loss = m.training_step(b, 0)
    assert loss.item() == 0.0 and m.nonfinite_steps == 1
    loss.backward()
    for p in m.net.parameters():
        assert p.grad is not None and torch.count_nonzero(p.grad) == 0


def test_nonfinite_gradients_are_zeroed_before_the_step():
    m = make_module()
    m.trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False)
    b = padded_batch()
    m.losses(b, m(b))["loss"].backward()
    next(m.net.parameters()).grad[0] = float("inf")
    m.on_before_optimizer_step(None)
    assert m.nonfinite_steps == 1
    assert all(torch.count_nonzero(p.grad) == 0 for p in m.net.parameters() if p.grad is not None)
    m.losses(b, m(b))["loss"].backward()  # finite gradients are left alone
    m.on_before_optimizer_step(None)
    assert m.nonfinite_steps == 1


# demo: the decoder options vae_demo trains with (MLS head, chunk role), which once failed under bf16-mixed
@pytest.mark.parametrize("precision,demo", [("32-true", False), ("bf16-mixed", False), ("bf16-mixed", True)])
def test_fit_logs_metrics_per_frame_count_and_saves_ema(tmp_path, precision, demo):
    one_chunk, two_chunks = padded_batch((16, 11)), padded_batch((32, 20))
    m = make_module(ema_decay=0.9, net=tiny_net(**(DEMO_DECODER if demo else {})))
    ckpt = pl.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    trainer = make_trainer(tmp_path, precision=precision, callbacks=[ckpt], max_steps=6)
    trainer.fit(m, datamodule=ListDataModule([one_chunk, two_chunks], [one_chunk, two_chunks]))
    cm = trainer.callback_metrics
    for key in ("val/ave", "val/ave_16f", "val/ave_32f", "val/rho_abn_2", "val/rho_abn_5", "val/rho_abn_10",
                "val/rho_abn_2_32f", "val/amd_rec", "val/loss", "train/loss"):
        assert key in cm and torch.isfinite(cm[key]), key
    assert "val/ave_64f" not in cm  # no 64-frame batch: key not logged
    # every sample weighs the same: overall = mean of the two per-frame-count means (2 + 2 samples)
    assert cm["val/ave"].item() == pytest.approx((cm["val/ave_16f"].item() + cm["val/ave_32f"].item()) / 2, rel=1e-5)
    assert m.ema.num_updates == 6  # initialised at fit start, then one update per optimizer step
    state = torch.load(ckpt.last_model_path, weights_only=True)  # train.py resumes with weights_only
    assert EMA_CHECKPOINT_KEY in state
    shadow = state[EMA_CHECKPOINT_KEY]["shadow"]
    assert set(shadow) == {n for n, _ in m.net.named_parameters()}
    assert any(not torch.equal(shadow[n], p.detach()) for n, p in m.net.named_parameters())


def test_resume_restores_ema_and_validation_uses_it(tmp_path):
    batches = [padded_batch()]
    m = make_module(ema_decay=0.5)
    ckpt = pl.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    make_trainer(tmp_path, callbacks=[ckpt], max_steps=3, limit_val_batches=0).fit(
        m, datamodule=ListDataModule(batches))
    saved = {k: v.clone() for k, v in m.ema.shadow.items()}

    m2 = make_module(ema_decay=0.5)
    state = torch.load(ckpt.last_model_path, weights_only=True)
    m2.on_load_checkpoint(state)
    assert all(torch.equal(m2.ema.shadow[k], saved[k]) for k in saved)
    # validation with ema_eval swaps the EMA weights in and the live ones back
    m2.load_state_dict(state["state_dict"])
    live = {n: p.detach().clone() for n, p in m2.net.named_parameters()}
    m2.eval_start()
    assert all(torch.equal(p.detach(), saved[n]) for n, p in m2.net.named_parameters())
    m2.ema.restore(m2.net)
    assert all(torch.equal(p.detach(), live[n]) for n, p in m2.net.named_parameters())
    # export takes the EMA weights
    assert all(torch.equal(m2.export_state_dict()[n], saved[n]) for n in saved)
    # and resuming a fit from the checkpoint runs on
    t = make_trainer(tmp_path, max_steps=5, limit_val_batches=0)
    t.fit(m2, datamodule=ListDataModule(batches), ckpt_path=ckpt.last_model_path, weights_only=True)
    assert t.global_step == 5


def test_ema_disabled():
    m = make_module(ema_decay=None)
    assert m.ema is None
    m.on_save_checkpoint(ck := {})
    assert EMA_CHECKPOINT_KEY not in ck
    assert set(m.export_state_dict()) == set(m.net.state_dict())


def test_scheduler_total_steps_from_trainer_and_no_decay_groups(tmp_path):
    m = make_module()
    trainer = make_trainer(tmp_path, max_steps=10, limit_val_batches=0)
    trainer.fit(m, datamodule=ListDataModule([padded_batch()]))
    sched = trainer.lr_scheduler_configs[0]
    assert sched.interval == "step"
    opt = trainer.optimizers[0]
    assert [g["weight_decay"] for g in opt.param_groups] == [0.01, 0.0]
    assert all(p.ndim >= 2 for p in opt.param_groups[0]["params"])
    assert opt.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-9)  # cosine reached the end of 10 steps


def test_latent_stats_callback_writes_next_to_checkpoints(tmp_path):
    batches = [padded_batch((16, 11)), padded_batch((32, 20))]
    m = make_module()
    ckpt = pl.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt")
    cb = LatentStatsCallback(max_batches=None)
    make_trainer(tmp_path, callbacks=[ckpt, cb], max_steps=2, limit_val_batches=0).fit(
        m, datamodule=ListDataModule(batches))
    doc = json.loads((tmp_path / "ckpt" / "latent_stats.json").read_text())
    assert (tmp_path / "ckpt" / "latent_stats.safetensors").is_file()
    # counts: valid tokens (vertex latent) and valid tokens x valid chunks (trajectory latent)
    n_vertex = n_traj = 0
    with torch.no_grad():
        for b in batches:
            out = m(b, sample_posterior=False)
            n_vertex += int(out.token_mask.sum())
            n_traj += int((out.token_mask[:, None, :] & out.chunk_mask[:, :, None]).sum())
    assert doc["vertex"]["count"] == n_vertex and doc["traj"]["count"] == n_traj == doc["traj_mu"]["count"]
    assert n_traj > n_vertex  # the 32-frame batch has 2 chunks
    assert len(doc["traj"]["mean"]) == 32 and all(s > 0 for s in doc["traj"]["std"])
    assert doc["meta"]["ema"] is True
    # the file equals a direct pass with the EMA weights (vertex latent: deterministic)
    direct = m.compute_latent_stats(ListDataModule(batches).val_dataloader(), use_ema=True)
    assert direct["vertex"].mean.tolist() == pytest.approx(doc["vertex"]["mean"], abs=1e-9)


def test_minimal_stand_in_net(tmp_path):
    """Any net with the CONTRACTS call signature works (the stand-in ignores faces/hop)."""
    m = make_module(net=StandInVAE())
    make_trainer(tmp_path, max_steps=2, limit_val_batches=1).fit(m, datamodule=ListDataModule([padded_batch()]))
    stats = m.compute_latent_stats([padded_batch()])
    assert float(stats["traj"].count) == 2 * 4  # stand-in: 4 tokens, 1 chunk, 2 samples


@pytest.mark.parametrize("option", ["vae_tiny", "vae", "ablation/baseline", "ablation/m3_flex_plta_vnor"])
def test_model_configs_instantiate(option, tmp_path):
    import hydra
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from amm_lightning.train import CONF_DIR

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"model={option}"])
    GlobalHydra.instance().clear()
    m = hydra.utils.instantiate(cfg.model, _convert_="object")
    assert isinstance(m, VAELitModule) and isinstance(m.net, DyMeshVAEFlex)
    assert m.kl_weight == 1e-6 and m.optimizer_factory.keywords["lr"] > 0
    assert m.scheduler_factory.keywords["total_steps"] is None
    # issue 9 defaults: conference loss convention and the 512-token floor
    assert (m.rec_loss, m.kl_reduction, m.net.min_tokens) == ("l2", "mean", 512)
    if option == "vae":
        assert (m.net.width, len(m.net.dec), m.net.latent_dim) == (256, 8, 32)
        assert m.optimizer_factory.keywords["lr"] == 2e-4 and m.ema.decay == 0.999
