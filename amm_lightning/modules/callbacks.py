"""Lightning callbacks of the modules package.

LatentStatsCallback: the latent statistics pass at the end of fit, written next to the
checkpoints for SGTT (see latent_stats.py for the maths).
FinalValidation: a validation pass after the last step of a run that does not end on an
epoch boundary (a short run would otherwise end with no val metrics and no previews).
LRScaling: the learning rate scaled with the number of GPUs (data.batch_size is per GPU).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_info

from amm_lightning.modules.latent_stats import write_latent_stats


class LatentStatsCallback(pl.Callback):
    """At the end of fit, runs the module's ``compute_latent_stats`` over a data stream
    (every rank its own part, merged with ``all_gather_merge``) and writes
    ``latent_stats.json`` + ``latent_stats.safetensors`` on rank 0.

    Args:
        dirpath: output folder; None = the ModelCheckpoint folder (next to the
            checkpoints), else the trainer's default_root_dir.
        max_batches: batches per rank (None = the whole stream; the stream must end).
        stream: "val" (the datamodule's val_dataloader) or "train".
        use_ema: use the EMA weights (what export ships, so what SGTT will encode with).
    """

    def __init__(self, dirpath: str | None = None, max_batches: int | None = 64, stream: str = "val",
                 use_ema: bool = True, filename: str = "latent_stats"):
        if stream not in ("val", "train"):
            raise ValueError(f"stream must be 'val' or 'train', got {stream!r}")
        self.dirpath = dirpath
        self.max_batches = max_batches
        self.stream = stream
        self.use_ema = use_ema
        self.filename = filename
        self.last_written: tuple[Path, Path] | None = None

    def _dataloader(self, trainer: pl.Trainer):
        """The stream to encode, or None. Decided from the configuration only, so every rank
        decides the same (a rank that skipped would leave the others in the gather)."""
        dm = trainer.datamodule
        if dm is not None and hasattr(dm, f"{self.stream}_dataloader"):
            loader = getattr(dm, f"{self.stream}_dataloader")()
        else:
            loader = trainer.val_dataloaders if self.stream == "val" else trainer.train_dataloader
        if isinstance(loader, (list, tuple)):  # Lightning allows several loaders: take the first
            loader = loader[0] if loader else None
        return loader

    def _out_dir(self, trainer: pl.Trainer) -> Path:
        if self.dirpath:
            return Path(self.dirpath)
        ckpt = trainer.checkpoint_callback
        if ckpt is not None and getattr(ckpt, "dirpath", None):
            return Path(ckpt.dirpath)
        return Path(trainer.default_root_dir)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or getattr(trainer, "fast_dev_run", False):
            return
        loader = self._dataloader(trainer)
        if loader is None:
            rank_zero_info("[latent_stats] no dataloader for the statistics pass; skipped")
            return
        stats = pl_module.compute_latent_stats(loader, self.max_batches, use_ema=self.use_ema)
        if trainer.is_global_zero:
            meta = {"global_step": int(trainer.global_step), "stream": self.stream,
                    "max_batches_per_rank": self.max_batches, "world_size": int(trainer.world_size),
                    "ema": bool(self.use_ema and getattr(pl_module, "ema", None) is not None),
                    "traj": "posterior samples z = mu + sigma * eps (what SGTT models)",
                    "std": "population (ddof = 0)"}
            self.last_written = write_latent_stats(stats, self._out_dir(trainer), meta, self.filename)
            rank_zero_info(f"[latent_stats] wrote {self.last_written[0]}")
        trainer.strategy.barrier("latent_stats")


class FinalValidation(pl.Callback):
    """Validate after the last training step (trainer.max_steps), also when it falls inside
    an epoch: ``trainer.max_steps=20`` with 50-step epochs otherwise never validates.

    Lightning's training loop validates in the step where ``trainer.should_stop`` is set
    (the early-stopping path), so setting it at the last step is enough; when that step is
    a validation step anyway, it still validates once. ``check_val_every_n_epoch`` > 1 (the
    demo validates every few epochs) would veto that step's validation, so it is set to 1 at
    the last step. fast_dev_run and runs without validation (limit_val_batches=0) are left alone."""

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs, batch,
                           batch_idx: int) -> None:
        max_steps = trainer.max_steps
        if max_steps is None or max_steps < 0 or trainer.global_step < max_steps:
            return
        if trainer.fast_dev_run or trainer.sanity_checking or not trainer.enable_validation:
            return
        trainer.check_val_every_n_epoch = 1  # the run ends here: nothing else reads it
        trainer.should_stop = True


LR_RULES = {"none": lambda k: 1.0, "linear": lambda k: k, "sqrt": math.sqrt}


class LRScaling(pl.Callback):
    """Scale ``model.optimizer.lr`` with the samples per optimizer step. ``data.batch_size``
    is per GPU (each rank batches its own share of the shards), so a run on W ranks with
    ``accumulate_grad_batches`` A takes W x A times the batch the config was tuned for at
    ``reference_world_size`` ranks; the lr is multiplied by rule(k), k = W x A / reference:
    ``sqrt`` (default; the usual rule for Adam-type optimizers), ``linear`` or ``none``.

    Applied once, at fit setup (before the optimizer is built); a resumed run takes the lr
    from its checkpoint's optimizer state, i.e. the one scaled for the run it resumes."""

    def __init__(self, rule: str = "sqrt", reference_world_size: int = 1):
        if rule not in LR_RULES:
            raise ValueError(f"callbacks.lr_scaling.rule must be one of {sorted(LR_RULES)}, got {rule!r}")
        if int(reference_world_size) < 1:
            raise ValueError(f"callbacks.lr_scaling.reference_world_size must be >= 1, got {reference_world_size}")
        self.rule, self.reference = rule, int(reference_world_size)
        self.factor: float | None = None

    def scale(self, world_size: int, accumulate: int = 1) -> float:
        return float(LR_RULES[self.rule](world_size * accumulate / self.reference))

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        factory = getattr(pl_module, "optimizer_factory", None)
        if stage != "fit" or not isinstance(factory, functools.partial) or "lr" not in factory.keywords:
            return
        world, accumulate = int(trainer.world_size), int(trainer.accumulate_grad_batches)
        self.factor = self.scale(world, accumulate)
        if self.factor == 1.0:
            return
        base = float(factory.keywords["lr"])
        pl_module.optimizer_factory = functools.partial(factory.func, *factory.args,
                                                        **{**factory.keywords, "lr": base * self.factor})
        rank_zero_info(f"[lr_scaling] {world} ranks x {accumulate} accumulated batches vs the config's "
                       f"{self.reference}: lr {base:g} -> {base * self.factor:g} ({self.rule} rule)")
