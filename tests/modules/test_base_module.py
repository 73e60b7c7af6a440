"""BaseLitModule on its own, through a minimal subclass (a linear regression): what a new
task module (SGTT) gets by inheriting it. The DDP paths are covered by
test_vae_module_ddp.py; here the single-process behaviour and the refusals."""

from __future__ import annotations

import functools

import lightning.pytorch as pl
import pytest
import torch
from torch import nn

from amm_lightning.modules.base import BaseLitModule
from amm_lightning.utils import distributed


class Regression(BaseLitModule):
    def __init__(self, **kw):
        kw.setdefault("optimizer", functools.partial(torch.optim.SGD, lr=0.1, weight_decay=0.01))
        super().__init__(net=nn.Linear(3, 1), **kw)
        self.save_hyperparameters(logger=False, ignore=["net", "optimizer", "scheduler"])

    def training_step(self, batch, batch_idx):
        x, y = batch
        loss, _ = self.guard_loss((self.net(x) - y).square().mean())
        return loss

    def eval_keys(self):
        return ["mse", "never_logged"]

    def eval_step(self, batch, stage):
        x, y = batch
        self.eval_accumulate("mse", (self.net(x) - y).square().mean(dim=1))


def _batches(n=4):
    g = torch.Generator().manual_seed(0)
    return [(torch.randn(5, 3, generator=g), torch.randn(5, 1, generator=g)) for _ in range(n)]


def _loader(items):
    return torch.utils.data.DataLoader(items, batch_size=None)


def _trainer(tmp_path, **kw):
    return pl.Trainer(default_root_dir=tmp_path, accelerator="cpu", devices=1, logger=False,
                      enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False,
                      num_sanity_val_steps=0, **kw)


def test_distributed_helpers_are_identity_without_a_process_group():
    assert not distributed.dist_ready() and distributed.world_size() == 1
    assert distributed.any_rank_true(True, "cpu") and not distributed.any_rank_true(False, "cpu")
    assert distributed.max_over_ranks(7, "cpu") == 7
    t = torch.tensor([1.5])
    assert distributed.all_reduce_sum_(t) is t and t.item() == 1.5
    assert distributed.all_gather_tensors(t) == [t]


def test_guard_loss_replaces_nonfinite_loss_with_zero_gradient():
    m = Regression(ema_decay=None)
    loss, ok = m.guard_loss(torch.tensor(float("nan")))
    assert not ok and m.nonfinite_steps == 1 and loss.item() == 0.0
    loss.backward()
    assert all(torch.count_nonzero(p.grad) == 0 for p in m.net.parameters())
    real = torch.tensor(2.0)
    assert m.guard_loss(real) == (real, True) and m.nonfinite_steps == 1


def test_parameter_groups_split_1d_parameters():
    groups = Regression(ema_decay=None).parameter_groups()
    assert [len(g["params"]) for g in groups] == [1, 1] and groups[1]["weight_decay"] == 0.0
    assert len(Regression(ema_decay=None, no_decay_1d=False).parameter_groups()) == 1


def test_eval_accumulator_means_per_sample_and_skips_empty_keys(tmp_path):
    m = Regression(ema_decay=None)
    batches = _batches(3)
    trainer = _trainer(tmp_path)
    trainer.validate(m, dataloaders=_loader(batches), verbose=False)
    with torch.no_grad():
        per_sample = torch.cat([(m.net(x) - y).square().mean(dim=1) for x, y in batches])
    assert trainer.callback_metrics["val/mse"].item() == pytest.approx(per_sample.mean().item(), rel=1e-5)
    assert "val/never_logged" not in trainer.callback_metrics


def test_accumulate_grad_batches_with_ema_updates_once_per_optimizer_step(tmp_path):
    m = Regression(ema_decay=0.5)
    trainer = _trainer(tmp_path, max_steps=3, accumulate_grad_batches=2, limit_val_batches=0)
    trainer.fit(m, train_dataloaders=_loader(_batches(6)))
    assert trainer.global_step == 3 and m.ema.num_updates == 3
    # the shadow is a real average: not the live weights after 3 steps at decay 0.5
    assert not torch.equal(m.ema.shadow["weight"], m.net.weight.detach())


def test_ema_with_a_sharding_strategy_is_refused(tmp_path):
    m = Regression(ema_decay=0.9)
    m.trainer = _trainer(tmp_path)
    # a strategy class named like Lightning's FSDP one (FSDP itself needs CUDA)
    m.trainer.strategy.__class__ = type("FSDPStrategy", (type(m.trainer.strategy),), {})
    with pytest.raises(ValueError, match="EMA .* needs full parameters .*FSDPStrategy.*ema_decay=null"):
        m.setup("fit")
    Regression(ema_decay=None).setup("fit")  # without EMA nothing is refused


def test_ema_weights_context_swaps_and_restores():
    m = Regression(ema_decay=0.9)
    m.ema.init_from(m.net)
    with torch.no_grad():
        m.net.weight.add_(1.0)
    live = m.net.weight.detach().clone()
    with m.ema_weights():
        assert torch.equal(m.net.weight, m.ema.shadow["weight"])
    assert torch.equal(m.net.weight, live)
    with m.ema_weights(enabled=False):
        assert torch.equal(m.net.weight, live)
