"""What every LightningModule of the project shares (the VAE module and the SGTT module
inherit it): the network under ``self.net``, the optimiser and LR schedule built from
config partials, an EMA of the weights, DDP-safe guards against non-finite losses and
gradients, an evaluation accumulator reduced over ranks, and device moves.

A subclass supplies the task: ``training_step`` (passing its loss through ``guard_loss``),
``eval_keys()`` (the fixed list of metric names) and ``eval_step(batch, stage)`` (calling
``eval_accumulate``). It calls ``self.save_hyperparameters(logger=False,
ignore=HPARAMS_IGNORE)`` in its own ``__init__`` so its own arguments are recorded too.

Gradient clipping is the Trainer's job (``trainer.gradient_clip_val``, conf/trainer).
"""

from __future__ import annotations

import functools
import math
from contextlib import contextmanager
from typing import Iterator, Sequence

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_warn
from torch import nn

from amm_lightning.modules.ema import EMA
from amm_lightning.utils.distributed import all_reduce_sum_, any_rank_true

EMA_CHECKPOINT_KEY = "ema_state_dict"
NONFINITE_CHECKPOINT_KEY = "nonfinite_steps"
# partials and the net stay out of hparams: checkpoints must load with weights_only=True
HPARAMS_IGNORE = ["net", "optimizer", "scheduler"]
# strategies that shard parameters across ranks: the EMA shadow assumes full parameters
_SHARDING_STRATEGIES = ("FSDPStrategy", "DeepSpeedStrategy", "ModelParallelStrategy")


class BaseLitModule(pl.LightningModule):
    """Shared machinery around ``self.net`` (docs/CONTRACTS.md, "LightningModule base").

    Args:
        net: the network (Hydra instantiates it from ``model.net``).
        optimizer: partial of a torch optimizer without params (``_partial_: true``).
        scheduler: partial of a function (optimizer, total_steps=...) -> LR scheduler, or
            None. Stepped every optimizer step. ``total_steps: null`` in the config means
            the trainer's estimated number of optimizer steps.
        ema_decay: EMA decay; None or 0 disables EMA.
        ema_start_step: before this global step the EMA just copies the weights.
        ema_eval: run validation / test with EMA weights.
        no_decay_1d: no weight decay on 1-d parameters (norm gains, biases, hop gammas).
        compile: torch.compile the network in place at fit start.
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: functools.partial,
        scheduler: functools.partial | None = None,
        ema_decay: float | None = 0.999,
        ema_start_step: int = 0,
        ema_eval: bool = True,
        no_decay_1d: bool = True,
        compile: bool = False,
    ):
        super().__init__()
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.ema = EMA(ema_decay, ema_start_step) if ema_decay else None
        self.ema_eval = bool(ema_eval)
        self.no_decay_1d = bool(no_decay_1d)
        self.compile_net = bool(compile)
        self.nonfinite_steps = 0
        self._eval_acc: torch.Tensor | None = None  # (num keys, [sum, count]) float64
        self._eval_index: dict[str, int] = {}

    # ------------------------------------------------------------ device moves
    def to_device(self, batch):
        """Move a batch (nested dicts/lists of tensors) to this module's device, through the
        trainer's strategy when attached (it knows the precision/device rules)."""
        if self._trainer is not None:
            return self.trainer.strategy.batch_to_device(batch)
        from lightning.fabric.utilities.apply_func import move_data_to_device

        return move_data_to_device(batch, self.device)

    # ------------------------------------------------------------ setup / EMA
    def setup(self, stage: str) -> None:
        if self.ema is not None and self._trainer is not None:
            name = type(self.trainer.strategy).__name__
            if name in _SHARDING_STRATEGIES:
                raise ValueError(f"EMA (model.ema_decay={self.ema.decay}) needs full parameters on every "
                                 f"rank; strategy {name} shards them: use strategy=ddp or set "
                                 "model.ema_decay=null")
        if self.compile_net and stage == "fit":
            self.net.compile()  # in place: parameter names (and EMA keys) stay the same

    def on_fit_start(self) -> None:
        if self.ema is not None and not self.ema.initialized:
            self.ema.init_from(self.net)  # weights are restored (or fresh) by now

    def optimizer_step(self, *args, **kwargs):
        # once per optimizer step (after accumulate_grad_batches micro-batches), so the EMA
        # and global_step advance together
        super().optimizer_step(*args, **kwargs)
        if self.ema is not None:
            self.ema.update(self.net, self.global_step)

    @contextmanager
    def ema_weights(self, enabled: bool = True) -> Iterator[nn.Module]:
        """Run ``self.net`` with the EMA weights inside the block (when EMA is on and
        ``enabled``); the live weights come back on exit, also on an exception."""
        if enabled and self.ema is not None:
            with self.ema.swap_into(self.net):
                yield self.net
        else:
            yield self.net

    def export_state_dict(self) -> dict[str, torch.Tensor]:
        """The net's weights to export: EMA-averaged when EMA is on, else the live ones."""
        if self.ema is not None and self.ema.initialized:
            return self.ema.averaged_state_dict(self.net)
        return {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.ema is not None and self.ema.initialized:
            checkpoint[EMA_CHECKPOINT_KEY] = self.ema.state_dict()
        checkpoint[NONFINITE_CHECKPOINT_KEY] = self.nonfinite_steps

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        if self.ema is not None and EMA_CHECKPOINT_KEY in checkpoint:
            self.ema.load_state_dict(checkpoint[EMA_CHECKPOINT_KEY])
        self.nonfinite_steps = int(checkpoint.get(NONFINITE_CHECKPOINT_KEY, 0))

    # ------------------------------------------------------- non-finite guards
    def guard_loss(self, loss: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """(loss to return from training_step, finite on every rank). A non-finite loss on
        ANY rank zeroes the step on EVERY rank: skipping on one rank only would leave the
        others waiting in the gradient all-reduce. The replacement touches every trainable
        parameter with gradient 0, so DDP's reducer is satisfied and no NaN flows back."""
        if any_rank_true(not bool(torch.isfinite(loss)), loss.device):
            self.nonfinite_steps += 1
            rank_zero_warn(f"non-finite loss at step {self.global_step}; step zeroed on all ranks")
            return sum(p.sum() * 0.0 for p in self.net.parameters() if p.requires_grad), False
        return loss, True

    def log_nonfinite_steps(self) -> None:
        self.log("train/nonfinite_steps", float(self.nonfinite_steps), reduce_fx="max")

    def on_before_optimizer_step(self, optimizer) -> None:
        # A finite loss can still give non-finite gradients (overflow in backward). DDP has
        # already averaged them, so every rank sees the same verdict; zeroing keeps NaN out of
        # the weights (and the EMA). fp16 runs leave this to the GradScaler, which skips the step.
        if str(self.trainer.precision).startswith("16"):
            return
        grads = [p.grad for p in self.net.parameters() if p.grad is not None]
        if grads and not bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()):
            self.nonfinite_steps += 1
            rank_zero_warn(f"non-finite gradients at step {self.global_step}; zeroed")
            for g in grads:
                g.zero_()

    # -------------------------------------------------------------- optimizer
    def parameter_groups(self) -> list[dict]:
        """Trainable parameters of the net: a decayed group (matrices) and, with
        no_decay_1d, a group with weight_decay 0 (1-d: norm gains, biases, gammas)."""
        decay, no_decay = [], []
        for p in self.net.parameters():
            if not p.requires_grad:
                continue
            (no_decay if (self.no_decay_1d and p.ndim < 2) else decay).append(p)
        groups = [{"params": decay}]
        if no_decay:
            groups.append({"params": no_decay, "weight_decay": 0.0})
        return groups

    def configure_optimizers(self):
        optimizer = self.optimizer_factory(params=self.parameter_groups())
        if self.scheduler_factory is None:
            return optimizer
        kwargs = {}
        if getattr(self.scheduler_factory, "keywords", {}).get("total_steps") is None:
            total = self.trainer.estimated_stepping_batches
            if total is None or not math.isfinite(total) or total <= 0:
                raise ValueError("scheduler.total_steps is null and the trainer cannot estimate the "
                                 "number of steps: set trainer.max_steps or scheduler.total_steps")
            kwargs["total_steps"] = int(total)
        scheduler = self.scheduler_factory(optimizer=optimizer, **kwargs)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    # --------------------------------------------------------------- evaluation
    def eval_keys(self) -> Sequence[str]:
        """Every metric name this module may log per evaluation epoch. Fixed up front (from
        the configuration only) so that every DDP rank reduces the same keys."""
        raise NotImplementedError(f"{type(self).__name__} must define eval_keys()")

    def eval_step(self, batch: dict, stage: str) -> None:
        """One validation (stage "val") or test ("test") batch: call eval_accumulate."""
        raise NotImplementedError(f"{type(self).__name__} must define eval_step(batch, stage)")

    def eval_start(self) -> None:
        keys = list(self.eval_keys())
        # [sum, count] per key; summed over ranks at epoch end (sums of per-sample values and
        # sample counts are additive, unlike means)
        self._eval_acc = torch.zeros(len(keys), 2, dtype=torch.float64, device=self.device)
        self._eval_index = {k: i for i, k in enumerate(keys)}
        if self.ema is not None and self.ema_eval:
            self.ema.apply_to(self.net)

    def eval_has_key(self, key: str) -> bool:
        return key in self._eval_index

    def eval_accumulate(self, key: str, values: torch.Tensor) -> None:
        """Add per-sample ``values`` (any shape; each element one sample) to ``key``."""
        acc = self._eval_acc[self._eval_index[key]]
        acc[0] += values.detach().double().sum()
        acc[1] += values.numel()

    def eval_end(self, prefix: str) -> None:
        if self.ema is not None:
            self.ema.restore(self.net)
        sums, self._eval_acc = self._eval_acc, None
        if sums is None:
            return
        all_reduce_sum_(sums)
        # identical on all ranks after the reduction, so logging without sync is safe and
        # every rank sees the monitored value
        for key, i in self._eval_index.items():
            total, count = sums[i]
            if count > 0:
                self.log(f"{prefix}/{key}", (total / count).float(), sync_dist=False)

    def on_validation_epoch_start(self) -> None:
        self.eval_start()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self.eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self.eval_end("val")

    def on_test_epoch_start(self) -> None:
        self.eval_start()

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self.eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self.eval_end("test")
