"""Training entry point, the same on a laptop CPU and on a SLURM cluster:

    python -m amm_lightning.train +experiment=vae_64f [key=value ...]

Composes conf/train.yaml, instantiates datamodule, LightningModule, callbacks, loggers and
trainer, seeds, fits, optionally tests, and says where everything went.
"""

from __future__ import annotations

import os
from pathlib import Path

import hydra
import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from amm_lightning.utils.instantiate import instantiate_callbacks, instantiate_loggers
from amm_lightning.utils.cpu_memory import set_mmap_threshold
from amm_lightning.utils.seeding import RankSeedCallback

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")

# no network on compute nodes: never reach a hub, keep wandb offline unless told otherwise
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")


def resolve_ckpt_path(ckpt_path: str | None, output_dir: str) -> str | None:
    """'last' -> this run dir's checkpoints/last.ckpt when it exists (SLURM requeue with a
    fixed run dir), else start fresh; a given path must exist."""
    if ckpt_path is None:
        return None
    if str(ckpt_path) == "last":
        last = Path(output_dir) / "checkpoints" / "last.ckpt"
        return str(last) if last.is_file() else None
    if not Path(ckpt_path).is_file():
        raise FileNotFoundError(f"ckpt_path={ckpt_path!r} does not exist")
    return str(ckpt_path)


@rank_zero_only
def _save_resolved_config(cfg: DictConfig, output_dir: str) -> Path:
    path = Path(output_dir) / "config_resolved.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, path, resolve=True)
    return path


@rank_zero_only
def _report(trainer: pl.Trainer, output_dir: str, metrics: dict) -> None:
    ckpt_cb = trainer.checkpoint_callback
    print(f"\n[amm_lightning] run folder:  {output_dir}")
    if ckpt_cb is not None and getattr(ckpt_cb, "dirpath", None):
        best = getattr(ckpt_cb, "best_model_path", "") or "-"
        print(f"[amm_lightning] checkpoints: {ckpt_cb.dirpath} (last: {ckpt_cb.last_model_path or '-'}, best: {best})")
    for lg in trainer.loggers:
        print(f"[amm_lightning] logs ({type(lg).__name__}): {lg.log_dir or lg.save_dir}")
    print(f"[amm_lightning] resolved config: {Path(output_dir) / 'config_resolved.yaml'}")
    if metrics:
        shown = {k: round(float(v), 6) for k, v in metrics.items()}
        print(f"[amm_lightning] final metrics: {shown}")


def train(cfg: DictConfig) -> dict:
    # same seed on every rank for the initial weights; RankSeedCallback then splits streams
    pl.seed_everything(cfg.seed, workers=True)
    set_mmap_threshold(cfg.get("malloc_mmap_threshold_mb"))
    output_dir = cfg.paths.output_dir

    datamodule: pl.LightningDataModule = hydra.utils.instantiate(cfg.data, _convert_="object")
    model: pl.LightningModule = hydra.utils.instantiate(cfg.model, _convert_="object")
    callbacks = instantiate_callbacks(cfg.get("callbacks")) + [RankSeedCallback(cfg.seed)]
    loggers = instantiate_loggers(cfg.get("logger"))
    trainer: pl.Trainer = hydra.utils.instantiate(
        cfg.trainer, callbacks=callbacks, logger=loggers or False, _convert_="object")

    _save_resolved_config(cfg, output_dir)
    metrics: dict = {}
    if cfg.get("train", True):
        trainer.fit(model, datamodule=datamodule,
                    ckpt_path=resolve_ckpt_path(cfg.get("ckpt_path"), output_dir),
                    weights_only=True)
        metrics.update(trainer.callback_metrics)
    if cfg.get("test", False):
        trainer.test(model, datamodule=datamodule, weights_only=True)
        metrics.update(trainer.callback_metrics)
    if cfg.get("export", False) and trainer.is_global_zero and not trainer.fast_dev_run:
        from amm_lightning.export import export_bundle

        ckpt = trainer.checkpoint_callback.last_model_path if trainer.checkpoint_callback else ""
        if ckpt:
            bundle = export_bundle(ckpt, Path(cfg.paths.export_dir) / cfg.task_name)
            print(f"[amm_lightning] exported bundle: {bundle}")
    _report(trainer, output_dir, metrics)
    return {k: float(v) for k, v in metrics.items()}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
