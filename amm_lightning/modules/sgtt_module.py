"""LightningModule for the SGTT rectified-flow generator (paper Sec. "Shape-Guided
Text-to-Trajectory Model", "Diffusion Pipeline", "Implementation Details").

Per training step (flow convention of amm_lightning/flow: Z_t = (1 - t) Z + t eps, t = 1 noise):

    latents   cached latent batch (data.source=latents) or the frozen VAE's encoding of a mesh
              batch (data.source=raw), both through models.vae_batch.encode_mesh_batch
    Z         = mu + sigma * eps_z  (latent_sample="posterior", default: the VAE's latent
              statistics are those of posterior samples, and sampling must produce what the
              decoder saw in training) or mu ("mean")
    normalise Z with the SGTT's own statistics of what is modelled ("traj" for posterior
              samples, "traj_mu" for means), V0^n with its "vertex" statistics: computed
              once at fit start over its own training latents, in its own (rest-pose)
              coordinates, saved in checkpoints and bundles (fit_latent_stats)
    t         ~ logit-tan (timestep_schedule), eps ~ N(0, I)
    text      frozen encoder states (cached in the shards or computed here), replaced by the
              null condition with probability cfg_dropout (0.1)
    loss      || SGTT(Z_t, t, V0^n, text) - (Z - eps) ||^2 over real (chunk, token) rows only

The VAE and the text encoder are frozen, kept outside the module's registered children (so
they are neither trained, nor wrapped by DDP, nor saved in checkpoints): checkpoints record the
VAE bundle hash and the text encoder's name + weights hash, and loading checks both.

Validation (deterministic, comparable between runs): the flow loss at fixed t in
``val_timesteps`` with Z = mu and noise seeded from the batch's sample keys, no CFG dropout.
Every ``sample_every_n_val``-th validation also animates the first ``sample_num`` samples of
the first batches with animate() and logs their AMD next to the AMD of the VAE decoding of the
data latents (``val/sample_amd``, ``val/sample_amd_ref``).
"""

from __future__ import annotations

import functools
import zlib
from typing import Any, Iterable, Sequence

import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch import nn

from amm_lightning.bundles import (ConditioningMismatchError, FrozenVAE, build_text_encoder_from_config,
                                   check_conditioning, load_frozen_vae, select_modelled, text_encoder_id)
from amm_lightning.flow import (cfg_dropout, flow_loss, interpolate, latent_mask, sample_timesteps,
                                velocity_target)
from amm_lightning.models.text_readout import check_ridge
from amm_lightning.models.vae_batch import encode_mesh_batch
from amm_lightning.modules.base import HPARAMS_IGNORE, BaseLitModule
from amm_lightning.modules.caption_bank import CHECKPOINT_KEY as READOUT_CHECKPOINT_KEY
from amm_lightning.modules.caption_bank import DEFAULT_MAX_SIZE as DEFAULT_BANK_SIZE
from amm_lightning.modules.caption_bank import CaptionBank
from amm_lightning.sampling import DEFAULT_GUIDANCE, DEFAULT_GUIDANCE_MAX_T, DEFAULT_RIGIDITY, sampling_defaults

CONDITIONING_CHECKPOINT_KEY = "sgtt_conditioning"
STATS_CHECKPOINT_KEY = "sgtt_latent_stats"
DEFAULT_VAL_TIMESTEPS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def _randn(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    """Normal noise drawn on the generator's device (CPU generator: same numbers anywhere)."""
    gen_device = generator.device if generator is not None else device
    return torch.randn(tuple(shape), generator=generator, device=gen_device).to(device)


def _trim_text(tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Drop the trailing columns that are padding in every sample (encoders pad to 77): the
    keys are masked anyway, so the result is the same, and the joint attention is shorter."""
    keep = int(mask.any(0).nonzero().max()) + 1 if mask.any() else 1
    return tokens[:, :keep], mask[:, :keep]


def noisy_text(text: torch.Tensor, mask: torch.Tensor, scale: float,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """text (B, L, D) + scale * RMS(token) * N(0, 1) on the real tokens (mask (B, L)); padding
    stays as it is (its keys are masked anyway)."""
    rms = text.float().pow(2).mean(-1, keepdim=True).sqrt()  # (B, L, 1)
    noise = _randn(text.shape, generator, text.device).to(text.dtype)
    return text + (scale * rms * noise * mask[..., None]).to(text.dtype)


class SGTTLitModule(BaseLitModule):
    """Trains an SGTT (models/sgtt.py) on the latents of a frozen DyMeshVAE-Flex bundle.

    Args (besides BaseLitModule's net / optimizer / scheduler / ema_* / no_decay_1d / compile):
        vae_bundle: folder of the exported VAE bundle (config.json, model.safetensors,
            latent_stats.json). Its hash is recorded in hparams and checkpoints.
        text_encoder: name or {name, **kwargs} for models.text_encoder.build_text_encoder.
        cfg_dropout: probability of the null text condition in training (paper 0.1).
        text_noise: in training only, Gaussian noise of this many times each token state's RMS
            added to the caption's text states (not the null condition's): conditioning
            augmentation (StackGAN's idea), so a prompt near but not at a training caption
            lands where the SGTT was trained. 0: off (the paper).
        timestep_schedule: "logit_tan" (paper) | "uniform" | "logit_normal".
        latent_sample: "posterior" (Z = mu + sigma eps) or "mean" (Z = mu) in training.
        val_timesteps / val_seed: the fixed validation timesteps and noise seed.
        sample_every_n_val: animate every n-th validation (0: never); sample_num samples per
            rank, sample_steps ODE steps, sample_guidance CFG scale (only for t <= sample_guidance_max_t),
            sample_sampler. sample_guidance / sample_guidance_max_t are also recorded in the
            exported bundle as its default sampling (amm-sample, Animator, the benchmark).
        sample_rigidity: recorded as the bundle's default ARAP projection of each decoded
            animation (amm_lightning/arap.py; 0: none, the paper). Validation samples are not
            projected: they measure the networks' own output.
        preview_size: the first animated sample (rank 0) is also logged as a video + contact
            sheet, VAE decoding of its data latents | generation, to TensorBoard / wandb
            (modules/previews.py), at this many pixels per panel; null or 0: no preview.
        stats_max_batches: bound on the training batches the latent statistics are computed
            over at fit start (all training latents when fewer; split over the stages).
        text_readout_ridge: null (the paper) or the ridge with which export replaces the pooled text
            MLP by its linear read-out over the training captions (models/text_readout.py), which
            training collects (at most text_readout_bank distinct ones; modules/caption_bank.py).
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: functools.partial,
        scheduler: functools.partial | None = None,
        vae_bundle: str = "exports/vae_tiny",
        text_encoder: Any = "minilm",
        cfg_dropout: float = 0.1,
        text_noise: float = 0.0,
        timestep_schedule: str = "logit_tan",
        latent_sample: str = "posterior",
        val_timesteps: Sequence[float] = DEFAULT_VAL_TIMESTEPS,
        val_seed: int = 1234,
        sample_every_n_val: int = 1,
        sample_num: int = 2,
        sample_steps: int = 16,
        sample_guidance: float = DEFAULT_GUIDANCE,
        sample_guidance_max_t: float = DEFAULT_GUIDANCE_MAX_T,
        sample_sampler: str = "euler",
        sample_rigidity: float = DEFAULT_RIGIDITY,
        preview_size: int | None = 128,
        stats_max_batches: int | None = 256,
        text_readout_ridge: float | None = None,
        text_readout_bank: int = DEFAULT_BANK_SIZE,
        ema_decay: float | None = 0.999,
        ema_start_step: int = 0,
        ema_eval: bool = True,
        no_decay_1d: bool = True,
        compile: bool = False,
    ):
        super().__init__(net, optimizer, scheduler, ema_decay, ema_start_step, ema_eval, no_decay_1d, compile)
        self.save_hyperparameters(logger=False, ignore=HPARAMS_IGNORE)
        if latent_sample not in ("posterior", "mean"):
            raise ValueError(f"model.latent_sample must be 'posterior' or 'mean', got {latent_sample!r}")
        if not 0.0 <= cfg_dropout < 1.0:
            raise ValueError(f"model.cfg_dropout must be in [0, 1), got {cfg_dropout}")
        self.cfg_dropout_p = float(cfg_dropout)
        if not 0.0 <= float(text_noise) <= 10.0:
            raise ValueError(f"model.text_noise must be in [0, 10] (x the token states' RMS), got {text_noise}")
        self.text_noise = float(text_noise)
        self.timestep_schedule = str(timestep_schedule)
        self.latent_sample = latent_sample
        self.val_timesteps = tuple(float(t) for t in val_timesteps)
        self.val_seed = int(val_seed)
        self.sample_every_n_val = int(sample_every_n_val)
        self.sample_num = int(sample_num)
        self.sample_steps = int(sample_steps)
        # checked by the function that reads the exported record back (a bundle must load)
        self.sampling = sampling_defaults({"guidance": sample_guidance, "guidance_max_t": sample_guidance_max_t,
                                           "rigidity": sample_rigidity},
                                          "model.sample_guidance / sample_guidance_max_t / sample_rigidity")
        self.sample_guidance, self.sample_guidance_max_t = self.sampling["guidance"], self.sampling["guidance_max_t"]
        self.sample_sampler = str(sample_sampler)
        self.preview_size = int(preview_size or 0)
        # frozen parts live in a plain dict: not children, so not in state_dict, not under
        # DDP. Loaded on first use (setup at the latest), so composing a config costs nothing.
        self.vae_bundle = str(vae_bundle)
        self.text_encoder_config = text_encoder
        self._frozen: dict[str, Any] | None = None
        self._val_count = 0
        self._samples_left = 0
        self.stats_max_batches = None if stats_max_batches is None else int(stats_max_batches)
        self._own_stats: dict | None = None  # plain {name: {count, mean, std}} (fit_latent_stats)
        self._own_tensors: dict | None = None
        self._warned_stats = False
        self.text_readout_ridge = check_ridge(text_readout_ridge)
        if self.text_readout_ridge is not None and not getattr(getattr(net, "cfg", None), "text_pooled", False):
            raise ValueError("model.text_readout_ridge needs the pooled text path: model.net.text_pooled=true")
        self.caption_bank = CaptionBank(text_readout_bank) if self.text_readout_ridge is not None else None

    # ------------------------------------------------------------ frozen parts
    def _load_frozen(self) -> dict[str, Any]:
        if self._frozen is None:
            vae = load_frozen_vae(self.vae_bundle)
            encoder = build_text_encoder_from_config(self.text_encoder_config)
            text_dim = getattr(self.net, "text_dim", None)
            if encoder is not None and text_dim is not None and int(encoder.dim) != int(text_dim):
                raise ValueError(f"model.net.text_dim={text_dim} but text encoder {encoder.name!r} gives {encoder.dim}")
            text_id = text_encoder_id(encoder)
            if text_id is not None:  # how to build it again (bundles): the config, plain values only
                cfg = self.text_encoder_config
                text_id["config"] = cfg if isinstance(cfg, str) else dict(cfg)
            self._frozen = {"vae": vae, "text": encoder, "device": torch.device("cpu"),
                            "conditioning": {"vae_bundle": self.vae_bundle, "vae_bundle_hash": vae.hash,
                                             "text_encoder": text_id, "latent_sample": self.latent_sample,
                                             "sampling": dict(self.sampling)}}
            self.hparams["conditioning"] = self._frozen["conditioning"]
        if self._frozen["device"] != self.device:
            self._frozen["vae"].net.to(self.device)
            if self._frozen["text"] is not None:
                self._frozen["text"].to(self.device)
            self._frozen["device"] = self.device
        return self._frozen

    @property
    def conditioning(self) -> dict:
        """{"vae_bundle", "vae_bundle_hash", "text_encoder": {name, weights_hash, config}}."""
        return self._load_frozen()["conditioning"]

    @property
    def vae(self) -> FrozenVAE:
        return self._load_frozen()["vae"]

    @property
    def text_encoder(self):
        return self._load_frozen()["text"]

    def setup(self, stage: str) -> None:
        super().setup(stage)
        self._load_frozen()  # a missing bundle or encoder fails here, before any step

    @property
    def latent_stats(self) -> dict[str, dict[str, torch.Tensor]]:
        """{"vertex", "traj"} statistics as animate() takes them; "traj" is the statistics of
        what this module models (posterior samples, or the means with latent_sample="mean").
        The module's own (fit_latent_stats); before those exist, the VAE bundle's, with a warning."""
        if self._own_stats is not None:
            return select_modelled(self._own_tensors, self.latent_sample)
        if not self._warned_stats:
            self._warned_stats = True
            rank_zero_warn("SGTT latent statistics not computed yet (fit_latent_stats runs at fit start): "
                           "using the VAE bundle's, which describe its own validation data")
        return select_modelled(self.vae.latent_stats, self.latent_sample)

    def set_latent_stats(self, plain: dict) -> None:
        """Install statistics {name: {count, mean, std}} (from fit_latent_stats or a checkpoint)."""
        from amm_lightning.modules.latent_stats import plain_to_tensors

        tensors = plain_to_tensors(plain)
        missing = {"vertex", "traj"} - set(tensors)
        if missing:
            raise ValueError(f"SGTT latent statistics lack {sorted(missing)}")
        self._own_stats, self._own_tensors = dict(plain), tensors

    @torch.no_grad()
    def fit_latent_stats(self, batches: Iterable[dict], max_batches: int | None = None) -> dict:
        """Statistics of this module's training latents (latent or mesh batches, encoded as in
        training), merged over DDP ranks; installed and returned as plain lists."""
        from amm_lightning.modules.latent_stats import SGTTStatsAccumulator, stats_to_plain

        acc = SGTTStatsAccumulator()
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            if "mu" in batch:
                lat = {k: batch[k].to(self.device) for k in ("shape_latent", "mu", "logvar", "token_mask",
                                                              "chunk_mask")}
            else:
                lat = encode_mesh_batch(self.vae.net, self.to_device(batch))
            acc.update(lat)
        plain = stats_to_plain(acc.result(int(getattr(self.vae.net, "latent_dim", 32)), device=self.device))
        self.set_latent_stats(plain)
        rank_zero_info(f"[sgtt] latent statistics over {plain['traj']['count']} training latent rows: "
                       f"traj std {sum(plain['traj']['std']) / len(plain['traj']['std']):.3f}, "
                       f"vertex std {sum(plain['vertex']['std']) / len(plain['vertex']['std']):.3f}")
        return plain

    def _stats(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        s = self.latent_stats[name]
        return s["mean"].to(self.device), s["std"].to(self.device)

    # ----------------------------------------------------------------- latents
    def latents_of(self, batch: dict, generator: torch.Generator | None = None,
                   sample: bool | None = None) -> dict[str, torch.Tensor]:
        """Normalised training latents of a latent or mesh batch:
        z (B, C, n, D), shape (B, n, D), token_mask (B, n), chunk_mask (B, C), mu (raw), and
        token_pos (B, n, 3) or None (latents encoded before token positions were stored)."""
        if "mu" in batch:
            lat = {k: batch[k] for k in ("shape_latent", "mu", "logvar", "token_mask", "chunk_mask")}
            lat["token_pos"] = batch.get("token_pos")
        elif "vertices" in batch:
            lat = encode_mesh_batch(self.vae.net, batch)
        else:
            raise KeyError(f"batch has neither latents ('mu') nor meshes ('vertices'): keys {sorted(batch)}")
        mu, logvar = lat["mu"].float(), lat["logvar"].float()
        if sample if sample is not None else self.latent_sample == "posterior":
            z = mu + torch.exp(0.5 * logvar) * _randn(mu.shape, generator, mu.device)
        else:
            z = mu
        tm, cm = lat["token_mask"].bool(), lat["chunk_mask"].bool()
        m_traj, s_traj = self._stats("traj")
        m_v, s_v = self._stats("vertex")
        real = (cm[:, :, None] & tm[:, None, :])[..., None]  # (B, C, n, 1)
        z = torch.where(real, (z - m_traj) / s_traj, torch.zeros((), device=z.device))
        shape = torch.where(tm[..., None], (lat["shape_latent"].float() - m_v) / s_v, torch.zeros((), device=z.device))
        return {"z": z, "shape": shape, "token_mask": tm, "chunk_mask": cm, "mu": mu, "token_pos": lat["token_pos"]}

    def text_of(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens (B, L, D), mask (B, L)) of the captions: cached in the batch or encoded now."""
        if "text" in batch:
            return _trim_text(batch["text"].float(), batch["text_mask"].bool())
        enc = self.text_encoder
        if enc is None:
            raise ValueError("the batch has no cached text states and model.text_encoder is null")
        with torch.no_grad():
            states = enc(list(batch["captions"]))
        return _trim_text(states.tokens.float().to(self.device), states.mask.bool().to(self.device))

    def null_text(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        enc = self.text_encoder
        if enc is None:
            raise ValueError("CFG needs the null condition: set model.text_encoder")
        states = enc.null(batch_size)
        return states.tokens.float().to(self.device), states.mask.bool().to(self.device)

    # -------------------------------------------------------------------- loss
    def flow_losses(self, batch: dict, generator: torch.Generator | None = None,
                    t: torch.Tensor | None = None, dropout: float | None = None,
                    sample: bool | None = None, reduction: str = "mean") -> dict[str, torch.Tensor]:
        """The rectified-flow loss of one batch. Random draws, in this order, from
        ``generator`` (None: the global RNG): posterior noise, t, eps, text noise (training with
        ``text_noise`` > 0 only), CFG dropout."""
        lat = self.latents_of(batch, generator, sample)
        z = lat["z"]
        B = z.shape[0]
        if t is None:
            t = sample_timesteps(B, self.timestep_schedule, generator=generator, device=z.device)
        t = torch.as_tensor(t, dtype=torch.float32, device=z.device).expand(B)
        eps = _randn(z.shape, generator, z.device)
        z_t = interpolate(z, eps, t)
        target = velocity_target(z, eps)
        text, text_mask = self.text_of(batch)
        bank = self.caption_bank if self.training and "captions" in batch else None
        new = bank.missing(batch["captions"]) if bank is not None else []
        if new:  # the read-out's captions: pooled only for those the bank does not hold yet
            with torch.no_grad():
                pooled = self.net.pool_text(text[new], self.net.text_norm(text[new]), text_mask[new])  # (b, D)
            bank.add([batch["captions"][i] for i in new], pooled)
        if self.training and self.text_noise > 0:
            text = noisy_text(text, text_mask, self.text_noise, generator)
        null, null_mask = self.null_text(1)
        p = self.cfg_dropout_p if dropout is None else float(dropout)
        text, text_mask, dropped = cfg_dropout(text, text_mask, null, null_mask, p, generator)
        v = self.net(z_t, t, lat["shape"], text, token_mask=lat["token_mask"], chunk_mask=lat["chunk_mask"],
                     text_mask=text_mask, token_pos=lat["token_pos"])
        mask = latent_mask(lat["token_mask"], lat["chunk_mask"])
        loss = flow_loss(v, target, mask, reduction=reduction)
        return {"loss": loss, "dropped": dropped.float().mean(), "t": t}

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        out = self.flow_losses(batch)
        loss, finite = self.guard_loss(out["loss"])
        if finite:
            bs = int(out["t"].shape[0])
            self.log("train/loss", loss, prog_bar=True, batch_size=bs)
            self.log("train/cfg_dropped", out["dropped"], batch_size=bs)
        self.log_nonfinite_steps()
        if "skipped" in batch:
            self.log("data/skipped", batch["skipped"].float(), reduce_fx="sum", on_step=False, on_epoch=True,
                     batch_size=1)
        return loss

    # -------------------------------------------------------------- evaluation
    def eval_keys(self) -> list[str]:
        return ["loss", *[f"loss_t{t:g}" for t in self.val_timesteps], "sample_amd", "sample_amd_ref"]

    def _batch_seed(self, batch: dict) -> int:
        # from the sample keys: the same samples get the same noise whatever the batch order,
        # worker count or rank layout
        return (zlib.crc32("|".join(map(str, batch.get("keys", []))).encode()) ^ self.val_seed) & 0x7FFFFFFF

    def on_validation_epoch_start(self) -> None:
        super().on_validation_epoch_start()
        sampling = (self.sample_every_n_val > 0 and not self.trainer.sanity_checking
                    and self._val_count % self.sample_every_n_val == 0)
        self._samples_left = self.sample_num if sampling else 0
        self._val_count += 1

    def latent_batch(self, batch: dict) -> dict:
        """A mesh batch encoded once by the frozen VAE (a latent batch passes through), with
        its text states, so repeated losses on it (validation) encode nothing again."""
        if "mu" in batch:
            out = dict(batch)
        else:
            out = {k: batch[k] for k in ("captions", "keys", "num_chunks") if k in batch}
            out.update(encode_mesh_batch(self.vae.net, batch))
        if "text" not in out:
            out["text"], out["text_mask"] = self.text_of(batch)
        return out

    @torch.no_grad()
    def eval_step(self, batch: dict, stage: str) -> None:
        lat = self.latent_batch(batch)
        g = torch.Generator().manual_seed(self._batch_seed(batch))
        per_t = []
        for t in self.val_timesteps:
            out = self.flow_losses(lat, generator=g, t=torch.tensor(t), dropout=0.0, sample=False,
                                   reduction="per_sample")
            self.eval_accumulate(f"loss_t{t:g}", out["loss"])
            per_t.append(out["loss"])
        self.eval_accumulate("loss", torch.stack(per_t).mean(0))
        if stage == "val" and self._samples_left > 0:
            self._sampling_run(batch, lat)

    @torch.no_grad()
    def _sampling_run(self, batch: dict, lat: dict) -> None:
        """Animate up to ``_samples_left`` rest poses of this batch from their captions; log
        their AMD and, as the reference, the AMD of the VAE decoding of their data latents."""
        from amm_lightning.animate import animate, mesh_latents
        from amm_lightning.modules import metrics

        vae = self.vae
        count = min(len(batch["captions"]), self._samples_left)
        for b in range(count):
            if "rest_vertices" in batch:
                rest, faces = batch["rest_vertices"][b], batch["rest_faces"][b]
                frames = int(batch["num_frames"][b])
            else:
                nv = int(batch["num_vertices"][b])
                rest, faces = batch["vertices"][b, 0, :nv], batch["faces"][b]
                faces = faces[(faces >= 0).all(-1)]
                frames = int(batch["frame_mask"][b].sum())
            gen = animate(vae.net, self.net, self.text_encoder, rest, faces, [batch["captions"][b]], frames,
                          latent_stats=self.latent_stats, steps=self.sample_steps, guidance=self.sample_guidance,
                          guidance_max_t=self.sample_guidance_max_t, sampler=self.sample_sampler,
                          seed=self._batch_seed(batch) + b, device=self.device)
            # FPS depends on the rest pose only, so its encoding (in the shard's coordinates, as
            # in training) has this sample's tokens
            shape, _ = mesh_latents(vae.net, rest, faces, self.device)
            k, C = int(lat["token_mask"][b].sum()), int(lat["chunk_mask"][b].sum())
            ref = vae.net.decode(shape, lat["mu"][b:b + 1, :C, :k].float(), frames)  # (1, T, N, 3)
            if self.preview_size and b == 0 and self._samples_left == self.sample_num:
                from amm_lightning.modules.previews import log_validation_preview

                log_validation_preview(self, "val/preview_generated", [("VAE decoding", ref[0]),
                                                                       ("generated", gen[0])],
                                       faces, size=self.preview_size)  # never raises
            self.eval_accumulate("sample_amd", metrics.amd(gen, torch.ones(1, gen.shape[2], dtype=torch.bool)))
            self.eval_accumulate("sample_amd_ref", metrics.amd(ref.float().cpu(),
                                                               torch.ones(1, ref.shape[2], dtype=torch.bool)))
        self._samples_left -= count

    # -------------------------------------------------------------- checkpoint
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        super().on_save_checkpoint(checkpoint)
        checkpoint[CONDITIONING_CHECKPOINT_KEY] = dict(self.conditioning)
        if self._own_stats is not None:
            checkpoint[STATS_CHECKPOINT_KEY] = dict(self._own_stats)
        if self.caption_bank is not None:
            checkpoint[READOUT_CHECKPOINT_KEY] = self.caption_bank.state(self.text_readout_ridge)

    def on_fit_start(self) -> None:
        super().on_fit_start()
        # cached text states in latent shards must come from this model's encoder
        ours = self.conditioning.get("text_encoder")
        dm = getattr(self.trainer, "datamodule", None)
        for m in getattr(dm, "manifests", None) or []:
            cached = m.get("text_encoder")
            if cached and ours and cached.get("weights_hash") != ours.get("weights_hash"):
                from amm_lightning.data.latent_shards import text_mismatch

                raise ConditioningMismatchError(text_mismatch(m, ours, self.vae_bundle))
            if getattr(getattr(self.net, "cfg", None), "token_pos_bands", 0) and \
                    not (m.get("encode_settings") or {}).get("token_idx"):
                from amm_lightning.data.latent_shards import encode_command

                raise ConditioningMismatchError(
                    f"{m.get('folder', m.get('subset'))}: latents without token positions (encoded before "
                    f"token_idx.npy was stored), but model.net.token_pos_bands={self.net.cfg.token_pos_bands} "
                    f"needs them (re-encode: {encode_command(m.get('folder', '.'), self.vae_bundle, m)})")
            if m.get("normalise", "rest") != "rest":
                raise ConditioningMismatchError(
                    f"latent shards {m.get('subset')!r} were encoded in {m.get('normalise')!r} coordinates; "
                    "sampling normalises by the rest pose: re-encode with encode_latents --normalise rest")
        if getattr(dm, "normalise", "rest") != "rest":
            raise ConditioningMismatchError(
                f"data.normalise={dm.normalise!r}: the SGTT must train in the rest-pose coordinates sampling "
                "uses (data.normalise=rest, the SGTTDataModule default)")
        # a resumed run keeps the statistics of its checkpoint (restored before this hook)
        if self._own_stats is None and hasattr(dm, "latent_stats_batches"):
            self.fit_latent_stats(dm.latent_stats_batches(self.stats_max_batches))

    def on_train_start(self) -> None:
        super().on_train_start()
        loader = getattr(self.trainer, "train_dataloader", None)
        if self._own_stats is None and loader is not None:  # no datamodule: the loader Lightning set up
            self.fit_latent_stats(loader, self.stats_max_batches)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        super().on_load_checkpoint(checkpoint)
        check_conditioning(checkpoint.get(CONDITIONING_CHECKPOINT_KEY), self.conditioning, "checkpoint")
        if checkpoint.get(STATS_CHECKPOINT_KEY):
            self.set_latent_stats(checkpoint[STATS_CHECKPOINT_KEY])
        if self.caption_bank is not None and READOUT_CHECKPOINT_KEY in checkpoint:  # a resumed run keeps its captions
            self.caption_bank.load_state(checkpoint[READOUT_CHECKPOINT_KEY])
