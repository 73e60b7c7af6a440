"""What a cluster run needs to lose nothing (SLURM requeue, SIGTERM, kills during saves).

- ``AtomicCheckpointIO``: every checkpoint save (ModelCheckpoint's step/last files,
  Lightning's SIGUSR1 ``hpc_ckpt_N.ckpt``, the SIGTERM save) goes to a temp file next to the
  target, is fsynced and renamed over it. Lightning's own path writes a temp file under
  $TMPDIR and moves it, which is a copy when $TMPDIR is on another filesystem: a kill during
  that copy left a 0-byte or partial last.ckpt.
- ``find_resume_checkpoint``: the newest readable checkpoint of a run folder by global step
  (``checkpoints/*.ckpt`` and the ``hpc_ckpt_*.ckpt`` Lightning writes on SIGUSR1), naming
  every unreadable one it skipped.
- ``SigtermCheckpoint``: on SIGTERM Lightning stops the loops with ``SIGTERMException``;
  this callback saves ``checkpoints/interrupted.ckpt`` first (train.py then exits 143).
- ``AppendingCSVLogger``: a resume in the same run folder appends to metrics.csv (Lightning's
  CSVLogger deletes it), dropping only the rows the interrupted attempt logged from the step
  it resumes from on (they are logged again).
- ``run_id_for``: a stable logger run id for a run folder (wandb resumes the same run).
"""

from __future__ import annotations

import csv
import hashlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.utilities import rank_zero_info
from lightning.pytorch.utilities.exceptions import SIGTERMException

from amm_lightning.bundles import CheckpointError, read_checkpoint

SIGTERM_CKPT_NAME = "interrupted.ckpt"
SIGTERM_EXIT_CODE = 143  # 128 + SIGTERM: what a shell reports for a job ended by SIGTERM
_TMP_MARK = ".tmp-"


# ------------------------------------------------------------------------- atomic saves


def _is_local(path: str) -> bool:
    return "://" not in path or path.startswith("file://")


class AtomicCheckpointIO(TorchCheckpointIO):
    """torch.save into ``.<name>.tmp-<pid>`` in the target's folder, fsync, rename over the
    target: a reader sees the old file or the new one, never a partial one, wherever $TMPDIR is."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        path = str(path)
        if not _is_local(path):  # object stores: Lightning's own transaction
            return super().save_checkpoint(checkpoint, path, storage_options)
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        target = Path(path.removeprefix("file://"))
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}{_TMP_MARK}{os.getpid()}")
        try:
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()
        try:  # the rename itself survives a power cut only once the folder is synced
            fd = os.open(target.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass


# ------------------------------------------------------------------------------ resume


@dataclass
class ResumeChoice:
    path: str | None
    step: int = -1
    skipped: list[str] = field(default_factory=list)  # "file: reason" of unreadable candidates
    candidates: int = 0


def checkpoint_candidates(run_dir: str | Path) -> list[Path]:
    """The run's checkpoints: checkpoints/*.ckpt and Lightning's SIGUSR1 hpc_ckpt_*.ckpt."""
    run_dir = Path(run_dir)
    found = list((run_dir / "checkpoints").glob("*.ckpt")) + list(run_dir.glob("hpc_ckpt_*.ckpt"))
    return sorted(p for p in found if _TMP_MARK not in p.name)


def find_resume_checkpoint(run_dir: str | Path) -> ResumeChoice:
    """The readable checkpoint with the highest global step (ties: the newest file)."""
    cands = checkpoint_candidates(run_dir)
    best: tuple[int, float, Path] | None = None
    skipped = []
    for p in cands:
        try:
            ckpt = read_checkpoint(p, mmap=True)
            step = int(ckpt.get("global_step", -1))
        except (CheckpointError, TypeError, ValueError) as e:
            skipped.append(str(e))
            continue
        key = (step, p.stat().st_mtime, p)
        if best is None or key[:2] > best[:2]:
            best = key
    if best is None:
        return ResumeChoice(None, -1, skipped, len(cands))
    return ResumeChoice(str(best[2]), best[0], skipped, len(cands))


def remove_stale_temp_files(run_dir: str | Path) -> list[Path]:
    """Temp files of saves that a kill interrupted (never read; removed at the next start)."""
    run_dir = Path(run_dir)
    stale = [p for d in (run_dir, run_dir / "checkpoints") if d.is_dir()
             for p in d.glob(f".*.ckpt{_TMP_MARK}*")]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


# ------------------------------------------------------------------------------ SIGTERM


class SigtermCheckpoint(pl.Callback):
    """Save ``<dirpath>/interrupted.ckpt`` when Lightning stops the fit for SIGTERM (every rank
    takes part, as in any save; the file is written by rank 0)."""

    def __init__(self, dirpath: str | None = None):
        self.dirpath = dirpath
        self.saved: str | None = None

    def _target(self, trainer: pl.Trainer) -> str:
        if self.dirpath:
            return os.path.join(self.dirpath, SIGTERM_CKPT_NAME)
        cb = trainer.checkpoint_callback
        folder = getattr(cb, "dirpath", None) or os.path.join(trainer.default_root_dir, "checkpoints")
        return os.path.join(folder, SIGTERM_CKPT_NAME)

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                     exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException) or trainer.state.fn != "fit":
            return
        target = self._target(trainer)
        trainer.save_checkpoint(target)
        self.saved = target
        rank_zero_info(f"[amm_lightning] SIGTERM: saved {target} at step {trainer.global_step}")


# ------------------------------------------------------------------------------ loggers


class _AppendingWriter(ExperimentWriter):
    """Keeps an existing metrics.csv: reads its header (so new rows line up) and drops the rows
    of steps >= ``resume_step``: the interrupted attempt logged them after the checkpoint was
    taken (a training row's step is the optimizer step count *before* its update), and the
    resumed attempt logs them again."""

    def __init__(self, log_dir: str, resume_step: int | None = None):
        self._resume_step = resume_step
        super().__init__(log_dir=log_dir)

    def _check_log_dir_exists(self) -> None:
        path = self.metrics_file_path
        if not os.path.isfile(path):
            return
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            rows = list(reader)
        if self._resume_step is not None and "step" in header:
            kept = [r for r in rows if not _at_or_after(r.get("step"), self._resume_step)]
            if len(kept) != len(rows):
                tmp = path + ".tmp"
                with open(tmp, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=header)
                    w.writeheader()
                    w.writerows(kept)
                os.replace(tmp, path)
        self.metrics_keys = header


def _at_or_after(step: str | None, resume_step: int) -> bool:
    try:
        return int(float(step)) >= resume_step
    except (TypeError, ValueError):
        return False


class AppendingCSVLogger(CSVLogger):
    """CSVLogger that continues metrics.csv across resumes of one run folder.
    ``resume_step``: set by train.py to the step of the checkpoint it resumes from (0 for a
    fresh start, which empties the file; None keeps every row)."""

    resume_step: int | None = None

    @property
    def experiment(self) -> ExperimentWriter:
        if self._experiment is not None:
            return self._experiment
        self._fs.makedirs(self.root_dir, exist_ok=True)
        self._experiment = _AppendingWriter(log_dir=self.log_dir, resume_step=self.resume_step)
        return self._experiment


RUN_ID_FILE = "logger_run_id"


def run_id_for(run_dir: str) -> str:
    """A stable run id for a run folder: the one recorded in ``<run_dir>/logger_run_id`` (an
    earlier attempt wrote it), else a hash of the folder's absolute path. A SLURM requeue reuses
    the folder (slurm/train.sbatch keys it by the job id), so it gets the same id."""
    recorded = Path(run_dir) / RUN_ID_FILE
    if recorded.is_file():
        text = recorded.read_text().strip()
        if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", text):
            return text
    return hashlib.sha1(os.path.abspath(run_dir).encode()).hexdigest()[:16]


def record_run_id(run_dir: str, run_id: str) -> None:
    path = Path(run_dir) / RUN_ID_FILE
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(run_id + "\n")
