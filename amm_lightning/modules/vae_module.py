"""LightningModule for DyMeshVAE-Flex (paper Sec. "DyMeshVAE-Flex Decoder", "Implementation
Details"): loss L = L_rec + eta * L_kl, validation AVE / rho_abn / AMD on valid frames and
vertices, and the latent statistics pass that SGTT needs. Optimiser, schedule, EMA,
non-finite guards and the DDP-reduced evaluation accumulator come from BaseLitModule
(modules/base.py); the batch -> network call is models/vae_batch.run_vae.
"""

from __future__ import annotations

import functools
from typing import Iterable, Sequence

import torch
from torch import nn

from amm_lightning.models.vae_batch import run_vae
from amm_lightning.modules.base import EMA_CHECKPOINT_KEY, HPARAMS_IGNORE, BaseLitModule
from amm_lightning.modules.latent_stats import RunningStats, all_gather_merge
from amm_lightning.modules.losses import (KL_REDUCTIONS, REC_LOSSES, check_choice, edge_loss, gaussian_kl,
                                          reconstruction_loss)
from amm_lightning.modules.metrics import metric_names, reconstruction_metrics, rho_name
from amm_lightning.modules.previews import (DEFAULT_PREVIEW_FRAMES, DEFAULT_PREVIEW_SIZE, log_validation_preview,
                                            preview_due, preview_loggers)
from amm_lightning.utils.distributed import max_over_ranks

__all__ = ["EMA_CHECKPOINT_KEY", "VAELitModule", "run_vae"]

# metrics that also get one key per frame count (val/ave_16f, val/rho_abn_2_64f ...)
PER_FRAME_COUNT = ("ave", "rho_abn")


class VAELitModule(BaseLitModule):
    """Trains a DyMeshVAEFlex (or any net with its interface, docs/CONTRACTS.md).

    Args (besides BaseLitModule's net, optimizer, scheduler, ema_decay, ema_start_step,
    ema_eval, no_decay_1d, compile; ema_eval also covers the latent statistics pass):
        kl_weight: eta of the paper (1e-6).
        rec_loss: "l2" (mean L2 distance per valid vertex-frame, the conference code) or
            "mse" (mean squared error per coordinate, the paper's text); modules/losses.py.
        kl_reduction: "mean" (KL averaged over latent channels and valid positions, the
            conference code) or "sum" (summed over channels, averaged over positions).
            Defaults: the conference convention, which learns better on held-out data
            (bench/vae_learning_bench.py).
        edge_weight: weight of the 1-ring edge-vector error (modules/losses.edge_loss) added
            to the loss; 0 (default, the paper's loss) skips it.
        rho_taus: thresholds of rho_abn.
        val_frame_counts: frame counts that get their own metric keys (val/ave_16f ...).
            The key set is fixed up front so that every DDP rank reduces the same keys.
        preview_every_n_val: every n-th validation (not the sanity check; the first one
            included) logs ground truth | reconstruction of the first sample of its first
            batch as a video + contact sheet to TensorBoard / wandb (modules/previews.py);
            null or 0: never. preview_size: pixels per panel; preview_frames: at most this
            many evenly spaced frames.
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: functools.partial,
        scheduler: functools.partial | None = None,
        kl_weight: float = 1e-6,
        rec_loss: str = "l2",
        kl_reduction: str = "mean",
        edge_weight: float = 0.0,
        ema_decay: float | None = 0.999,
        ema_start_step: int = 0,
        ema_eval: bool = True,
        no_decay_1d: bool = True,
        compile: bool = False,
        rho_taus: Sequence[float] = (2.0, 5.0, 10.0),
        val_frame_counts: Sequence[int] = (16, 32, 48, 64),
        preview_every_n_val: int | None = 1,
        preview_size: int = DEFAULT_PREVIEW_SIZE,
        preview_frames: int = DEFAULT_PREVIEW_FRAMES,
    ):
        super().__init__(net, optimizer, scheduler, ema_decay=ema_decay, ema_start_step=ema_start_step,
                         ema_eval=ema_eval, no_decay_1d=no_decay_1d, compile=compile)
        self.save_hyperparameters(logger=False, ignore=HPARAMS_IGNORE)
        self.kl_weight = float(kl_weight)
        self.rec_loss = check_choice("rec_loss", rec_loss, REC_LOSSES)
        self.kl_reduction = check_choice("kl_reduction", kl_reduction, KL_REDUCTIONS)
        self.edge_weight = float(edge_weight)
        if not self.edge_weight >= 0.0:
            raise ValueError(f"edge_weight must be a number >= 0, got {edge_weight!r}")
        self.rho_taus = tuple(float(t) for t in rho_taus)
        self.val_frame_counts = tuple(int(f) for f in val_frame_counts)
        self.preview_every_n_val = int(preview_every_n_val or 0)
        self.preview_size = int(preview_size)
        self.preview_frames = int(preview_frames)
        self._val_count = 0  # validations run so far (sanity check not counted)
        self._preview_pending = False

    # ------------------------------------------------------------------ forward
    def forward(self, batch: dict, sample_posterior: bool = True):
        return run_vae(self.net, batch, sample_posterior=sample_posterior)

    def losses(self, batch: dict, out) -> dict[str, torch.Tensor]:
        """{"rec", "kl", "loss"} scalars under the configured conventions (rec_loss,
        kl_reduction), plus "edge" when edge_weight > 0; the KL is per sample over its valid
        (chunk, token) positions, then averaged over the batch."""
        rec = reconstruction_loss(out.vertices_rec, batch["vertices"], batch["vertex_mask"], batch["frame_mask"],
                                  self.rec_loss)
        kl = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask, self.kl_reduction).mean()
        res = {"rec": rec, "kl": kl, "loss": rec + self.kl_weight * kl}
        if self.edge_weight > 0:
            res["edge"] = edge_loss(out.vertices_rec, batch["vertices"], batch["edge_index"], batch["vertex_mask"],
                                    batch["frame_mask"])
            res["loss"] = res["loss"] + self.edge_weight * res["edge"]
        return res

    # ----------------------------------------------------------------- training
    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self(batch, sample_posterior=True)
        losses = self.losses(batch, out)
        loss, finite = self.guard_loss(losses["loss"])
        if finite:
            bs = batch["vertices"].shape[0]
            self.log("train/loss", loss, prog_bar=True, batch_size=bs)
            self.log("train/rec", losses["rec"], batch_size=bs)
            self.log("train/kl", losses["kl"], batch_size=bs)
            if "edge" in losses:
                self.log("train/edge", losses["edge"], batch_size=bs)
        self.log_nonfinite_steps()
        if "skipped" in batch:  # samples the loader dropped as unreadable since the last batch
            self.log("data/skipped", batch["skipped"].float(), reduce_fx="sum", on_step=False, on_epoch=True,
                     batch_size=1)
        return loss

    # --------------------------------------------------------------- evaluation
    def eval_keys(self) -> list[str]:
        per_count = [n for n in metric_names(self.rho_taus) if n.startswith(PER_FRAME_COUNT)]
        return (["loss", "rec", "kl", *metric_names(self.rho_taus)]
                + [f"{n}_{f}f" for n in per_count for f in self.val_frame_counts])

    @staticmethod
    def _rho_name(tau: float) -> str:
        return rho_name(tau)

    @torch.no_grad()
    def evaluation_metrics(self, batch: dict, out) -> dict[str, torch.Tensor]:
        """Per-sample metrics of one batch: {name: (B,)}, all on valid frames/vertices."""
        return reconstruction_metrics(out.vertices_rec, batch, self.rho_taus)

    def on_validation_epoch_start(self) -> None:
        super().on_validation_epoch_start()
        if self.trainer.sanity_checking:
            return
        self._preview_pending = (preview_due(self.preview_every_n_val, self._val_count)
                                 and self.trainer.is_global_zero and bool(preview_loggers(self.trainer)))
        self._val_count += 1

    def log_val_preview(self, batch: dict, out) -> bool:
        """Ground truth | reconstruction of sample 0 (valid frames / vertices) as a preview."""
        n, t = int(batch["num_vertices"][0]), int(batch["frame_mask"][0].sum())
        faces = batch["faces"][0]
        faces = faces[(faces >= 0).all(dim=-1)]
        return log_validation_preview(self, "val/preview", [("ground truth", batch["vertices"][0, :t, :n]),
                                                            ("reconstruction", out.vertices_rec[0, :t, :n])],
                                      faces, self.preview_size, self.preview_frames)

    def eval_step(self, batch: dict, stage: str) -> None:
        out = self(batch, sample_posterior=False)  # posterior mean: a deterministic reconstruction
        if stage == "val" and self._preview_pending:  # the first validation batch only
            self._preview_pending = False
            self.log_val_preview(batch, out)
        losses = self.losses(batch, out)
        for k in ("loss", "rec", "kl"):
            self.eval_accumulate(k, losses[k].reshape(1))
        frames = int(batch["frame_mask"].shape[1])  # 16 * num_chunks, one per batch
        for name, v in self.evaluation_metrics(batch, out).items():
            self.eval_accumulate(name, v)
            if self.eval_has_key(key := f"{name}_{frames}f"):
                self.eval_accumulate(key, v)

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
        traj_mask = out.chunk_mask.bool()[:, :, None] & tok[:, None, :]  # (B, K, n) valid chunk x token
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
        try:
            with self.ema_weights(use_ema):
                for i, batch in enumerate(dataloader):
                    if max_batches is not None and i >= max_batches:
                        break
                    batch = self.to_device(batch)
                    for name, x in self.latent_batch(batch).items():
                        if name not in stats:
                            stats[name] = RunningStats.empty(x.shape[-1], device=self.device)
                        stats[name].update(x)
        finally:
            self.net.train(was_training)
        # a rank that saw no batch still joins the gather with empty stats of the right width
        width = int(getattr(self.net, "latent_dim", 0) or 0) or next(
            (s.mean.numel() for s in stats.values()), 0)
        width = max_over_ranks(width, self.device)
        for name in ("vertex", "traj", "traj_mu"):
            stats.setdefault(name, RunningStats.empty(width, device=self.device))
            stats[name] = all_gather_merge(stats[name])
        return stats
