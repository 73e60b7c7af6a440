"""LightningModule for DyMeshVAE-Flex (paper Sec. "DyMeshVAE-Flex Decoder", "Implementation
Details"): loss L = L_rec + eta * L_kl, AdamW with warmup + cosine, EMA of the weights,
validation AVE / rho_abn / AMD on valid frames and vertices, and the latent statistics
pass that SGTT needs.

Gradient clipping is the Trainer's job (``trainer.gradient_clip_val``, conf/trainer).
"""

from __future__ import annotations

import functools
import inspect
import math
from typing import Any, Iterable, Sequence

import lightning.pytorch as pl
import torch
import torch.distributed as dist
from lightning.pytorch.utilities import rank_zero_warn
from torch import nn

from amm_lightning.modules import metrics
from amm_lightning.modules.ema import EMA
from amm_lightning.modules.latent_stats import RunningStats, all_gather_merge

CHUNK_FRAMES = 16
EMA_CHECKPOINT_KEY = "ema_state_dict"


def masked_mse(pred: torch.Tensor, target: torch.Tensor, vertex_mask: torch.Tensor,
               frame_mask: torch.Tensor | None) -> torch.Tensor:
    """Mean squared error over the valid (frame, vertex) pairs of the whole batch (each
    valid vertex-frame weighs the same) and the 3 coordinates. float32; 0 for an empty mask."""
    valid = vertex_mask.bool()[:, None, :]
    if frame_mask is not None:
        valid = valid & frame_mask.bool()[:, :, None]
    valid = valid.expand(pred.shape[:3]).to(torch.float32)
    sq = (pred.float() - target.float()).square().sum(dim=-1)  # (B, T, N)
    return (sq * valid).sum() / (3.0 * valid.sum()).clamp(min=1.0)


def _any_rank_true(flag: bool, device: torch.device) -> bool:
    """True on every rank if it is True on any rank (a no-op without a process group)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def run_vae(net: nn.Module, batch: dict, sample_posterior: bool = True, accepts: set[str] | None = None):
    """net(batch) with the optional inputs its forward accepts (``accepts``: its parameter
    names, computed once by the caller; None = inspect now)."""
    if accepts is None:
        accepts = set(inspect.signature(net.forward).parameters)
    kwargs: dict[str, Any] = {"frame_mask": batch["frame_mask"], "sample_posterior": sample_posterior}
    if "normals" in batch and "normals" in accepts:
        kwargs["normals"] = batch["normals"]
    if "faces" in accepts:  # lets the net compute normals itself when absent
        kwargs["faces"] = batch["faces"]
    if "hop" in batch and "hop" in accepts:  # hop bands precomputed by the loader
        kwargs["hop"] = batch["hop"]
    return net(batch["vertices"], batch["vertex_mask"], batch["edge_index"], **kwargs)


class VAELitModule(pl.LightningModule):
    """Trains a DyMeshVAEFlex (or any net with its interface, docs/CONTRACTS.md).

    Args:
        net: the network (Hydra instantiates it from ``model.net``).
        optimizer: partial of a torch optimizer without params (``_partial_: true``).
        scheduler: partial of a function (optimizer, total_steps=...) -> LR scheduler, or
            None. Stepped every optimizer step. ``total_steps: null`` in the config means
            the trainer's estimated number of optimizer steps.
        kl_weight: eta of the paper (1e-6).
        ema_decay: EMA decay; None or 0 disables EMA.
        ema_start_step: before this global step the EMA just copies the weights.
        ema_eval: run validation / test (and the latent statistics pass) with EMA weights.
        no_decay_1d: no weight decay on 1-d parameters (norm gains, biases, hop gammas).
        compile: torch.compile the network in place at fit start.
        rho_taus: thresholds of rho_abn.
        val_frame_counts: frame counts that get their own metric keys (val/ave_16f ...).
            The key set is fixed up front so that every DDP rank reduces the same keys.
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: functools.partial,
        scheduler: functools.partial | None = None,
        kl_weight: float = 1e-6,
        ema_decay: float | None = 0.999,
        ema_start_step: int = 0,
        ema_eval: bool = True,
        no_decay_1d: bool = True,
        compile: bool = False,
        rho_taus: Sequence[float] = (2.0, 5.0, 10.0),
        val_frame_counts: Sequence[int] = (16, 32, 48, 64),
    ):
        super().__init__()
        # partials and the net stay out of hparams: checkpoints must load with weights_only=True
        self.save_hyperparameters(logger=False, ignore=["net", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.kl_weight = float(kl_weight)
        self.ema = EMA(ema_decay, ema_start_step) if ema_decay else None
        self.ema_eval = bool(ema_eval)
        self.rho_taus = tuple(float(t) for t in rho_taus)
        self.val_frame_counts = tuple(int(f) for f in val_frame_counts)
        self.nonfinite_steps = 0
        self._eval_acc: torch.Tensor | None = None  # (num keys, [sum, count]) float64
        self._eval_index: dict[str, int] = {}
        self._net_accepts = set(inspect.signature(net.forward).parameters)

    # ------------------------------------------------------------------ forward
    def forward(self, batch: dict, sample_posterior: bool = True):
        return run_vae(self.net, batch, sample_posterior, self._net_accepts)

    def losses(self, batch: dict, out) -> dict[str, torch.Tensor]:
        rec = masked_mse(out.vertices_rec, batch["vertices"], batch["vertex_mask"], batch["frame_mask"])
        kl = self.net.kl_loss(out).float().mean()
        return {"rec": rec, "kl": kl, "loss": rec + self.kl_weight * kl}

    # ----------------------------------------------------------------- training
    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self(batch, sample_posterior=True)
        losses = self.losses(batch, out)
        loss = losses["loss"]
        # A non-finite loss anywhere zeroes the step on EVERY rank: skipping on one rank only
        # leaves the others waiting in the gradient all-reduce (DESIGN sec. 9). The replacement
        # loss touches every trainable parameter with gradient 0, so DDP's reducer is
        # satisfied and no NaN flows back through the network.
        if _any_rank_true(not bool(torch.isfinite(loss)), loss.device):
            self.nonfinite_steps += 1
            rank_zero_warn(f"non-finite loss at step {self.global_step}; step zeroed on all ranks")
            loss = sum(p.sum() * 0.0 for p in self.net.parameters() if p.requires_grad)
        else:
            bs = batch["vertices"].shape[0]
            self.log("train/loss", loss, prog_bar=True, batch_size=bs)
            self.log("train/rec", losses["rec"], batch_size=bs)
            self.log("train/kl", losses["kl"], batch_size=bs)
        self.log("train/nonfinite_steps", float(self.nonfinite_steps), reduce_fx="max")
        if "skipped" in batch:  # samples the loader dropped as unreadable since the last batch
            self.log("data/skipped", batch["skipped"].float(), reduce_fx="sum", on_step=False, on_epoch=True,
                     batch_size=1)
        return loss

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

    def optimizer_step(self, *args, **kwargs):
        super().optimizer_step(*args, **kwargs)
        if self.ema is not None:
            self.ema.update(self.net, self.global_step)

    def on_fit_start(self) -> None:
        if self.ema is not None and not self.ema.initialized:
            self.ema.init_from(self.net)  # weights are restored (or fresh) by now

    def setup(self, stage: str) -> None:
        if self.hparams.compile and stage == "fit":
            self.net.compile()  # in place: parameter names (and EMA keys) stay the same

    # --------------------------------------------------------------- evaluation
    def _metric_keys(self) -> list[str]:
        names = ["loss", "rec", "kl", "ave", "amd_rec", "amd_gt"] + [self._rho_name(t) for t in self.rho_taus]
        return names + [f"{n}_{f}f" for n in ("ave", *[self._rho_name(t) for t in self.rho_taus])
                        for f in self.val_frame_counts]

    @staticmethod
    def _rho_name(tau: float) -> str:
        return f"rho_abn_{tau:g}"

    def _eval_start(self) -> None:
        keys = self._metric_keys()
        # [sum, count] per key; summed over ranks at epoch end (sums of per-sample values and
        # sample counts are additive, unlike means)
        self._eval_acc = torch.zeros(len(keys), 2, dtype=torch.float64, device=self.device)
        self._eval_index = {k: i for i, k in enumerate(keys)}
        if self.ema is not None and self.ema_eval:
            self.ema.apply_to(self.net)

    def _accumulate(self, key: str, values: torch.Tensor) -> None:
        acc = self._eval_acc[self._eval_index[key]]
        acc[0] += values.double().sum()
        acc[1] += values.numel()

    @torch.no_grad()
    def evaluation_metrics(self, batch: dict, out) -> dict[str, torch.Tensor]:
        """Per-sample metrics of one batch: {name: (B,)}, all on valid frames/vertices."""
        pred, gt = out.vertices_rec.float(), batch["vertices"].float()
        vm, fm = batch["vertex_mask"], batch["frame_mask"]
        res = {
            "ave": metrics.ave(pred, gt, vm, fm),
            "amd_rec": metrics.amd(pred, vm, fm),
            "amd_gt": metrics.amd(gt, vm, fm),
        }
        rho = metrics.rho_abn(pred, gt, batch["edge_index"], vm, fm, taus=self.rho_taus)
        for tau, v in rho.items():
            res[self._rho_name(tau)] = v
        return res

    def _eval_step(self, batch: dict) -> None:
        out = self(batch, sample_posterior=False)  # posterior mean: a deterministic reconstruction
        losses = self.losses(batch, out)
        for k in ("loss", "rec", "kl"):
            self._accumulate(k, losses[k].detach().reshape(1))
        per_sample = self.evaluation_metrics(batch, out)
        frames = int(batch["frame_mask"].shape[1])  # 16 * num_chunks, one per batch
        for name, v in per_sample.items():
            self._accumulate(name, v)
            key = f"{name}_{frames}f"
            if key in self._eval_index:
                self._accumulate(key, v)

    def _eval_end(self, prefix: str) -> None:
        if self.ema is not None:
            self.ema.restore(self.net)
        sums, self._eval_acc = self._eval_acc, None
        if sums is None:
            return
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            dist.all_reduce(sums, op=dist.ReduceOp.SUM)
        # identical on all ranks after the reduction, so logging without sync is safe and
        # every rank sees the monitored value
        for key, i in self._eval_index.items():
            total, count = sums[i]
            if count > 0:
                self.log(f"{prefix}/{key}", (total / count).float(), sync_dist=False)

    def on_validation_epoch_start(self) -> None:
        self._eval_start()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch)

    def on_validation_epoch_end(self) -> None:
        self._eval_end("val")

    def on_test_epoch_start(self) -> None:
        self._eval_start()

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch)

    def on_test_epoch_end(self) -> None:
        self._eval_end("test")

    # ---------------------------------------------------------- latent stats
    @torch.no_grad()
    def latent_batch(self, batch: dict) -> dict[str, torch.Tensor]:
        """Valid latent vectors of one batch, each (K, 32):
        ``vertex``  the deterministic shape latent V0^n (valid tokens);
        ``traj``    the posterior sample Z = mu + sigma * eps (valid tokens, valid chunks):
                    what SGTT is trained on and must generate, so its normalisation uses
                    these statistics;
        ``traj_mu`` the posterior mean, for reference (with eta = 1e-6 sigma is small and
                    the two nearly agree)."""
        out = self(batch, sample_posterior=True)
        tok = out.token_mask.bool()  # (B, n)
        chunk_ok = getattr(out, "chunk_mask", None)  # (B, K) chunks with a valid frame
        if chunk_ok is None:
            K, fm = out.mu.shape[1], batch["frame_mask"].bool()
            chunk_ok = torch.stack([fm[:, k * CHUNK_FRAMES:(k + 1) * CHUNK_FRAMES].any(dim=1) for k in range(K)], 1)
        traj_mask = chunk_ok.bool()[:, :, None] & tok[:, None, :]  # (B, K, n)
        return {
            "vertex": out.v0_latent[tok].float(),
            "traj": out.z[traj_mask].float(),
            "traj_mu": out.mu[traj_mask].float(),
        }

    @torch.no_grad()
    def compute_latent_stats(self, dataloader: Iterable, max_batches: int | None = None,
                             use_ema: bool = True) -> dict[str, RunningStats]:
        """One pass over ``dataloader`` (this rank's part of the stream), merged over all
        ranks. Call on every rank. Returns {"vertex", "traj", "traj_mu": RunningStats}."""
        was_training = self.net.training
        self.net.eval()
        stats: dict[str, RunningStats] = {}
        if use_ema and self.ema is not None:
            self.ema.apply_to(self.net)
        try:
            for i, batch in enumerate(dataloader):
                if max_batches is not None and i >= max_batches:
                    break
                batch = self._to_device(batch)
                for name, x in self.latent_batch(batch).items():
                    if name not in stats:
                        stats[name] = RunningStats.empty(x.shape[-1], device=self.device)
                    stats[name].update(x)
        finally:
            if self.ema is not None:
                self.ema.restore(self.net)
            self.net.train(was_training)
        # a rank that saw no batch still joins the gather with empty stats of the right width
        width = int(getattr(self.net, "latent_dim", 0) or 0) or next(
            (s.mean.numel() for s in stats.values()), 0)
        width = self._max_over_ranks(width)
        for name in ("vertex", "traj", "traj_mu"):
            stats.setdefault(name, RunningStats.empty(width, device=self.device))
            stats[name] = all_gather_merge(stats[name])
        return stats

    def _to_device(self, batch: dict) -> dict:
        if self._trainer is not None:
            return self.trainer.strategy.batch_to_device(batch)
        from lightning.fabric.utilities.apply_func import move_data_to_device

        return move_data_to_device(batch, self.device)

    def _max_over_ranks(self, value: int) -> int:
        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return value
        t = torch.tensor([value], device=self.device, dtype=torch.int64)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return int(t.item())

    # ------------------------------------------------------------- checkpoint
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.ema is not None and self.ema.initialized:
            checkpoint[EMA_CHECKPOINT_KEY] = self.ema.state_dict()
        checkpoint["nonfinite_steps"] = self.nonfinite_steps

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        if self.ema is not None and EMA_CHECKPOINT_KEY in checkpoint:
            self.ema.load_state_dict(checkpoint[EMA_CHECKPOINT_KEY])
        self.nonfinite_steps = int(checkpoint.get("nonfinite_steps", 0))

    def export_state_dict(self) -> dict[str, torch.Tensor]:
        """The net's weights to export: EMA-averaged when EMA is on, else the live ones."""
        if self.ema is not None and self.ema.initialized:
            return self.ema.averaged_state_dict(self.net)
        return {k: v.detach().clone() for k, v in self.net.state_dict().items()}

    # -------------------------------------------------------------- optimizer
    def configure_optimizers(self):
        decay, no_decay = [], []
        for name, p in self.net.named_parameters():
            if not p.requires_grad:
                continue
            (no_decay if (self.hparams.no_decay_1d and p.ndim < 2) else decay).append(p)
        groups = [{"params": decay}]
        if no_decay:
            groups.append({"params": no_decay, "weight_decay": 0.0})
        optimizer = self.optimizer_factory(params=groups)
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
