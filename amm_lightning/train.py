"""Training entry point, the same on a laptop CPU and on a SLURM cluster:

    python -m amm_lightning.train +experiment=vae_64f [key=value ...]

Composes conf/train.yaml, instantiates datamodule, LightningModule, callbacks, loggers and
trainer, seeds, fits, optionally tests, and says where everything went.

Nothing is lost on a cluster (amm_lightning/cluster.py):
- ``ckpt_path=last`` (and, under SLURM, ``ckpt_path=null``) resumes from the run folder's
  readable checkpoint with the highest step: ``checkpoints/*.ckpt`` or the ``hpc_ckpt_*.ckpt``
  Lightning writes on SIGUSR1; unreadable ones are skipped and named.
- SIGTERM: ``checkpoints/interrupted.ckpt`` is saved, then the process exits with 143.
- Checkpoints are written to a temp file next to the target and renamed (never a partial file).
- metrics.csv continues across resumes; wandb resumes the same run id; the resolved config is
  logged to every logger as hyperparameters.
Configuration errors (e.g. ``trainer.max_steps=abc``, an unknown override, a constructor
that refuses its arguments), unusable bundles/checkpoints, a data stream that cannot make a
batch (StreamError), refused latent shards (another VAE bundle or text encoder, no or a
foreign manifest: LatentShardError, ConditioningMismatchError), a missing or empty data folder
or subset (DataFolderError), a missing VAE bundle and an export folder that is not empty: one
line naming the key, file, folder or filter (and what to run instead), exit status 2, on every
rank, before training starts where it can be known then.
``debug_traceback=true`` (or HYDRA_FULL_ERROR=1) shows the traceback instead. Any other
exception prints its full traceback and exits 1.
"""

from __future__ import annotations

import os
import signal
import sys
import traceback
import typing
from pathlib import Path

import hydra
import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from amm_lightning.bundles import BundleError, annotation_kinds, json_kind, read_checkpoint
from amm_lightning.cluster import (SIGTERM_EXIT_CODE, AppendingCSVLogger, AtomicCheckpointIO,
                                   SigtermCheckpoint, find_resume_checkpoint,
                                   record_run_id, remove_stale_temp_files, run_id_for)
from amm_lightning.utils.cpu_memory import set_mmap_threshold
from amm_lightning.utils.instantiate import instantiate_callbacks, instantiate_loggers
from amm_lightning.utils.quiet import quiet_lightning
from amm_lightning.utils.seeding import RankSeedCallback

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
PROG = "amm-train"

# no network on compute nodes: never reach a hub, keep wandb offline unless told otherwise
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
quiet_lightning()  # only messages a user can act on (utils/quiet.py)

# ${amm_run_id:${paths.output_dir}}: the logger run id of a run folder (conf/logger/wandb.yaml)
if not OmegaConf.has_resolver("amm_run_id"):
    OmegaConf.register_new_resolver("amm_run_id", lambda run_dir: run_id_for(str(run_dir)))


class ConfigError(ValueError):
    """A configuration value that cannot work; one line naming the key."""


def _on_slurm() -> bool:
    from lightning.fabric.plugins.environments import SLURMEnvironment

    return SLURMEnvironment.detect()


def resolve_ckpt_path(ckpt_path: str | None, output_dir: str) -> tuple[str | None, int]:
    """-> (checkpoint to resume from or None, its global step or -1).
    'last' -> the run folder's newest readable checkpoint by step (hpc_ckpt_* included), else a
    fresh start; under SLURM null means the same (a requeued job resumes by itself);
    a given path must be a readable checkpoint."""
    if ckpt_path is None and not _on_slurm():
        return None, -1
    if ckpt_path is None or str(ckpt_path) == "last":
        choice = find_resume_checkpoint(output_dir)
        for reason in choice.skipped:
            _say(f"resume: skipped unreadable checkpoint {reason}")
        if choice.path is None:
            if choice.candidates:
                _say(f"resume: none of the {choice.candidates} checkpoints in {output_dir} is "
                     "readable; starting from scratch")
            return None, -1
        if choice.skipped:
            _say(f"resume: falling back to the newest readable checkpoint {choice.path} "
                 f"(step {choice.step})")
        else:
            _say(f"resume: from {choice.path} (step {choice.step})")
        return choice.path, choice.step
    ckpt = read_checkpoint(ckpt_path, mmap=True)  # CheckpointError: one line, exit 2
    return str(ckpt_path), int(ckpt.get("global_step", -1))


@rank_zero_only
def _say(msg: str) -> None:
    print(f"[amm_lightning] {msg}", flush=True)


# ------------------------------------------------------------------------------ config checks


def check_config(cfg: DictConfig) -> None:
    """Type-check the values that Lightning would otherwise reject deep inside (or misuse):
    every plain value of cfg.trainer against the Trainer's annotations, and a few top keys;
    then what must exist (or must not) before a run starts: the SGTT's VAE bundle, and an
    export folder that would be overwritten."""
    try:
        trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    except Exception as e:
        raise ConfigError(f"trainer: {type(e).__name__}: {' '.join(str(e).split())}") from None
    hints = typing.get_type_hints(pl.Trainer.__init__)
    for key, value in trainer_cfg.items():
        if key.startswith("_") or key not in hints or isinstance(value, dict):
            continue  # _target_, and objects built by Hydra (strategy, profiler, ...)
        kinds = annotation_kinds(hints[key])
        if not kinds or "any" in kinds:
            continue
        kind = json_kind(value)
        if kind in kinds or (kind == "int" and "float" in kinds):
            continue
        raise ConfigError(f"trainer.{key}={value!r} is a {kind}; it must be "
                          f"{' or '.join(sorted(kinds))}")
    for key, kinds in (("seed", ("int",)), ("train", ("bool",)), ("test", ("bool",)),
                       ("export", ("bool",)), ("export_overwrite", ("bool",)), ("ckpt_path", ("str", "null"))):
        if key in cfg and json_kind(cfg[key]) not in kinds:
            raise ConfigError(f"{key}={cfg[key]!r} must be {' or '.join(kinds)}")
    check_vae_bundle(cfg)
    if cfg.get("export", False) is True:  # refused now, not after the training
        from amm_lightning.bundles import check_export_target

        check_export_target(Path(cfg.paths.export_dir) / cfg.task_name, bool(cfg.get("export_overwrite", False)),
                            "pass export_overwrite=true")


def check_vae_bundle(cfg: DictConfig) -> None:
    """SGTT training needs an exported VAE bundle (model.vae_bundle): refuse a missing one
    before anything is built, and say how to make it."""
    bundle = (cfg.get("model") or {}).get("vae_bundle")
    if bundle is None:
        return
    missing = [n for n in ("config.json", "model.safetensors") if not (Path(bundle) / n).is_file()]
    if missing:
        problem = "no such folder" if not Path(bundle).is_dir() else f"not a VAE bundle (no {' or '.join(missing)})"
        raise ConfigError(f"{bundle}: {problem}; train and export the VAE first: python -m amm_lightning.train "
                          f"+experiment=vae_tiny data.data_dir=SHARDS export=true (writes exports/vae_tiny), "
                          f"or python -m amm_lightning.export CKPT --out {bundle}; then pass model.vae_bundle=")


# ------------------------------------------------------------------------------ run


@rank_zero_only
def _save_resolved_config(cfg: DictConfig, output_dir: str) -> Path:
    path = Path(output_dir) / "config_resolved.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, path, resolve=True)
    return path


@rank_zero_only
def _prepare_run_folder(cfg: DictConfig, output_dir: str) -> None:
    for p in remove_stale_temp_files(output_dir):
        _say(f"removed the temp file of an interrupted save: {p}")
    wandb_cfg = (cfg.get("logger") or {}).get("wandb") if cfg.get("logger") else None
    if wandb_cfg is not None and wandb_cfg.get("id"):
        record_run_id(output_dir, str(wandb_cfg.id))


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


def _hparams_with_metrics(trainer: pl.Trainer, hparams: dict, metrics: dict) -> None:
    """TensorBoard's HParams tab shows a run only once hyperparameters come with metrics:
    at the end, the config with the final val/test metrics (as hp/<name>, so the metric
    curves get no extra point)."""
    from lightning.pytorch.loggers import TensorBoardLogger

    final = {f"hp/{k}": float(v) for k, v in metrics.items() if k.startswith(("val/", "test/"))}
    for lg in trainer.loggers:
        if final and isinstance(lg, TensorBoardLogger):
            lg.log_hyperparams(hparams, metrics=final, step=trainer.global_step)
            # fit's end already closed the writer; this record went to a new one that only
            # flushes on a timer: close it now, or the HParams record can miss the file
            lg.finalize("success")


def _kill_other_ranks(trainer: pl.Trainer | None) -> None:
    """After a failure on the launching rank, its child ranks must not wait in a collective."""
    launcher = getattr(getattr(trainer, "strategy", None), "launcher", None)
    procs = getattr(launcher, "procs", None)
    if procs:
        launcher.kill(signal.SIGKILL)


def train(cfg: DictConfig) -> dict:
    check_config(cfg)
    # same seed on every rank for the initial weights; RankSeedCallback then splits streams
    pl.seed_everything(cfg.seed, workers=True)
    set_mmap_threshold(cfg.get("malloc_mmap_threshold_mb"))
    output_dir = cfg.paths.output_dir
    ckpt_path, resume_step = resolve_ckpt_path(cfg.get("ckpt_path"), output_dir)
    _prepare_run_folder(cfg, output_dir)

    datamodule: pl.LightningDataModule = hydra.utils.instantiate(cfg.data, _convert_="object")
    if cfg.get("train", True) and cfg.get("test", False):
        datamodule.setup("test")  # a missing test subset fails now, not after the training
    model: pl.LightningModule = hydra.utils.instantiate(cfg.model, _convert_="object")
    callbacks = instantiate_callbacks(cfg.get("callbacks")) + [RankSeedCallback(cfg.seed),
                                                               SigtermCheckpoint()]
    loggers = instantiate_loggers(cfg.get("logger"))
    for lg in loggers:  # resume: keep the rows before the resumed step; fresh start: none
        if isinstance(lg, AppendingCSVLogger):
            lg.resume_step = resume_step if ckpt_path else 0
    plugins = list(hydra.utils.instantiate(cfg.trainer.get("plugins")) or [])
    plugins.append(AtomicCheckpointIO())
    trainer: pl.Trainer = hydra.utils.instantiate(
        cfg.trainer, callbacks=callbacks, logger=loggers or False, plugins=plugins, _convert_="object")

    _save_resolved_config(cfg, output_dir)
    hparams = OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]),
                                     resolve=True)
    for lg in trainer.loggers:  # rank-zero only inside each logger
        lg.log_hyperparams(hparams)
    metrics: dict = {}
    try:
        if cfg.get("train", True):
            trainer.fit(model, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
            metrics.update(trainer.callback_metrics)
        if cfg.get("test", False):
            trainer.test(model, datamodule=datamodule, weights_only=True)
            metrics.update(trainer.callback_metrics)
    except SIGTERMException:
        _kill_other_ranks(trainer)
        _say(f"stopped by SIGTERM at step {trainer.global_step}; exit {SIGTERM_EXIT_CODE}")
        raise SystemExit(SIGTERM_EXIT_CODE) from None
    except BaseException:
        _kill_other_ranks(trainer)
        raise
    _hparams_with_metrics(trainer, hparams, metrics)
    if trainer.received_sigterm:  # arrived after the loops' last check (e.g. in on_train_end)
        _say(f"SIGTERM received at step {trainer.global_step}; exit {SIGTERM_EXIT_CODE}")
        raise SystemExit(SIGTERM_EXIT_CODE)
    if cfg.get("export", False) and trainer.is_global_zero and not trainer.fast_dev_run:
        from amm_lightning.bundles import export_bundle

        ckpt = trainer.checkpoint_callback.last_model_path if trainer.checkpoint_callback else ""
        if ckpt:
            bundle = export_bundle(ckpt, Path(cfg.paths.export_dir) / cfg.task_name,
                                   overwrite=bool(cfg.get("export_overwrite", False)))
            print(f"[amm_lightning] exported bundle: {bundle}")
    _report(trainer, output_dir, metrics)
    return {k: float(v) for k, v in metrics.items()}


def monitored_metric(cfg: DictConfig, metrics: dict) -> float | None:
    """The value a Hydra sweeper (Optuna, ...) optimises: ``metrics[cfg.optimized_metric]``,
    None when the config names none. A name this run did not log is reported, not fatal
    (the run itself is complete; a sweep goes on with its next job)."""
    name = cfg.get("optimized_metric")
    if not name:
        return None
    if name not in metrics:
        _say(f"optimized_metric={name!r} was not logged by this run (logged: "
             f"{', '.join(sorted(metrics)) or 'nothing'}); returning None")
        return None
    return float(metrics[name])


def user_error_types() -> tuple[type[BaseException], ...]:
    """Errors a user fixes in the command line, the config or the data (reported in one line,
    exit 2), as opposed to bugs (full traceback, exit 1)."""
    from hydra.errors import CompactHydraException  # composition, overrides, instantiate
    from omegaconf.errors import OmegaConfBaseException

    from amm_lightning.data.latent_shards import LatentShardError  # VAEMismatchError included
    from amm_lightning.data.pipeline import StreamError
    from amm_lightning.data.sources import DataFolderError  # missing/empty data folder or subset
    from amm_lightning.bundles import ConditioningMismatchError

    return (ConfigError, BundleError, StreamError, LatentShardError, ConditioningMismatchError,
            CompactHydraException, OmegaConfBaseException, DataFolderError)


def one_line(e: BaseException) -> str:
    """The message of e on one line. An exception re-raised from a DataLoader worker carries
    the worker's traceback in its message: its last line is the original message."""
    from omegaconf.errors import OmegaConfBaseException

    text = str(e)
    if "Original Traceback" in text:
        last = [line for line in text.splitlines() if line.strip()][-1]
        text = last.split(": ", 1)[1] if ": " in last and "Error" in last.split(": ", 1)[0] else last
    cause = e.__cause__
    if isinstance(cause, OmegaConfBaseException) and str(cause).strip() and str(cause) not in text:
        # Hydra's override errors say what failed; OmegaConf's cause says why (its first line)
        text = f"{text.strip()} ({str(cause).strip().splitlines()[0]})"
    return " ".join(text.split())


# the user's own HYDRA_FULL_ERROR (main() sets the variable so that errors reach it; DDP
# child ranks inherit both variables)
_USER_FULL_ERROR = "AMM_USER_HYDRA_FULL_ERROR"
_traceback_requested = False  # debug_traceback=true of the composed config


def _wants_traceback(argv: list[str]) -> bool:
    return (_traceback_requested or os.environ.get(_USER_FULL_ERROR) == "1"
            or bool(os.environ.get("AMM_DEBUG"))
            or any(a.lstrip("+") in ("debug_traceback=true", "debug_traceback=True") for a in argv))


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="train")
def _hydra_main(cfg: DictConfig) -> float | None:
    global _traceback_requested
    _traceback_requested = bool(cfg.get("debug_traceback", False))
    return monitored_metric(cfg, train(cfg))


def normalise_experiment_override(argv: list[str]) -> list[str]:
    """`+experiment=NAME` -> `experiment=NAME`: conf/train.yaml lists `experiment: null` before
    `debug` (so debug settings win over the experiment's), which makes `+` an error in Hydra;
    both spellings keep working."""
    return [a[1:] if a.startswith("+experiment=") else a for a in argv]


def main() -> None:
    sys.argv[1:] = normalise_experiment_override(sys.argv[1:])
    os.environ.setdefault(_USER_FULL_ERROR, os.environ.get("HYDRA_FULL_ERROR", ""))
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra re-raises instead of printing a trimmed trace
    try:
        _hydra_main()  # the task function returns monitored_metric(...) to Hydra's sweeper; main
        # itself returns None (the amm-train console script exits with main()'s value)
    except Exception as e:
        if _wants_traceback(sys.argv[1:]):
            raise
        if isinstance(e, user_error_types()):
            print(f"{PROG}: error: {one_line(e)}", file=sys.stderr, flush=True)
            raise SystemExit(2) from None
        traceback.print_exc()  # a bug: the whole traceback, not Hydra's trimmed one
        sys.stderr.flush()
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
