"""Subprocess runner for the cluster-reliability tests (the way users and SLURM run training)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def train_cmd(data_root: Path, run_dir: Path, *overrides: str) -> list[str]:
    return [sys.executable, "-m", "amm_lightning.train", "+experiment=vae_tiny",
            f"paths.data_dir={data_root}", f"hydra.run.dir={run_dir}", *overrides]


def train_env(run_dir: Path, **extra: str) -> dict:
    """Offline, one thread, $TMPDIR on another filesystem than the run folder (tmpfs)."""
    env = {**os.environ, "AMM_RUNS_DIR": str(run_dir.parent), "WANDB_MODE": "offline",
           "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
           "TMPDIR": "/dev/shm" if Path("/dev/shm").is_dir() else os.environ.get("TMPDIR", "/tmp")}
    for k in [k for k in env if k.startswith("SLURM_")]:
        del env[k]
    env.update(extra)
    return env


def run_train(repo_root: Path, data_root: Path, run_dir: Path, *overrides: str, timeout: float = 300,
              env: dict | None = None) -> subprocess.CompletedProcess:
    out = subprocess.run(train_cmd(data_root, run_dir, *overrides), cwd=repo_root,
                         env=env or train_env(run_dir), capture_output=True, text=True, timeout=timeout)
    out.log = out.stdout + out.stderr
    return out


def pace(seconds: float, progress: Path) -> list[str]:
    """Overrides adding the StepPace callback (tests/reliability/pace_callback.py)."""
    return ["+callbacks.pace._target_=pace_callback.StepPace", f"+callbacks.pace.seconds={seconds}",
            f"+callbacks.pace.progress_file={progress}"]
