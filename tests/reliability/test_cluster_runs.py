"""Nothing lost on a cluster (issue 10): SLURM requeue via SIGUSR1, SIGTERM, kill -9 during a
save with $TMPDIR on another filesystem, resume fallbacks, metrics history, debug-over-experiment,
configuration errors. Training runs are subprocesses on tiny shards, with timeouts."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from amm_lightning.bundles import read_checkpoint
from amm_lightning.cluster import AtomicCheckpointIO, find_resume_checkpoint, remove_stale_temp_files, run_id_for
from reliability_helpers import pace, run_train, train_cmd, train_env

FAST = ["trainer.limit_val_batches=1", "data.batch_size=2", "data.epoch_steps=1000",
        "trainer.log_every_n_steps=1", "callbacks.latent_stats.max_batches=1"]
SLURM = {"SLURM_JOB_ID": "4242", "SLURM_NTASKS": "1", "SLURM_JOB_NAME": "amm-train",
         "SLURM_NODELIST": "localhost", "SLURM_PROCID": "0", "SLURM_LOCALID": "0", "SLURM_NODEID": "0"}


def _step(path: Path) -> int:
    return int(read_checkpoint(path)["global_step"])


def _wait_for(cond, what: str, proc: subprocess.Popen, timeout: float = 240.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = cond()
        if value:
            return value
        if proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            raise AssertionError(f"training exited ({proc.returncode}) before {what}:\n{out[-4000:]}")
        time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"timed out waiting for {what}")


def _last_progress(progress: Path) -> int:
    if not progress.is_file():
        return -1
    lines = progress.read_text().split()
    return int(lines[-1]) if lines else -1


def _readable(path: Path) -> bool:
    try:
        read_checkpoint(path)
        return True
    except Exception:
        return False


def _popen(repo_root, data_root, run, *overrides, env):
    return subprocess.Popen(train_cmd(data_root, run, *overrides), cwd=repo_root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_slurm_requeue_resumes_from_the_sigusr1_checkpoint(repo_root, tiny_data_root, tmp_path):
    run, progress = tmp_path / "run", tmp_path / "progress.txt"
    env = train_env(run, **SLURM)
    every = ["callbacks.model_checkpoint.every_n_train_steps=5", "ckpt_path=last"]
    proc = _popen(repo_root, tiny_data_root, run, "trainer.max_steps=200", *every, *FAST,
                  *pace(0.4, progress), env=env)
    try:
        last = run / "checkpoints" / "last.ckpt"
        _wait_for(lambda: last.is_file() and _last_progress(progress) >= 6, "step 6", proc)
        os.kill(proc.pid, signal.SIGUSR1)  # what Slurm sends --signal=SIGUSR1@120 before the limit
        hpc = _wait_for(lambda: next((p for p in run.glob("hpc_ckpt_*.ckpt") if _readable(p)), None),
                        "the SIGUSR1 checkpoint", proc, timeout=120)
        proc.kill()  # the job ends hard (time limit / preemption): kill -9
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    hpc_step, last_step = _step(hpc), _step(last)
    assert hpc_step > last_step, (hpc_step, last_step)  # last.ckpt alone would lose steps

    # the requeued job runs the same command
    out = run_train(repo_root, tiny_data_root, run, f"trainer.max_steps={hpc_step + 2}", *every, *FAST,
                    env=env, timeout=300)
    assert out.returncode == 0, out.log[-6000:]
    assert f"resume: from {hpc} (step {hpc_step})" in out.log, out.log[-4000:]
    assert _step(last) == hpc_step + 2


def test_sigterm_saves_a_checkpoint_and_exits_nonzero(repo_root, tiny_data_root, tmp_path):
    run, progress = tmp_path / "run", tmp_path / "progress.txt"
    proc = _popen(repo_root, tiny_data_root, run, "trainer.max_steps=200",
                  "callbacks.model_checkpoint.every_n_train_steps=1000", *FAST, *pace(0.3, progress),
                  env=train_env(run))
    try:
        _wait_for(lambda: _last_progress(progress) >= 3, "step 3", proc)
        os.kill(proc.pid, signal.SIGTERM)
        log = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, log[-4000:]
    saved = run / "checkpoints" / "interrupted.ckpt"
    assert _readable(saved), log[-4000:]
    assert _step(saved) >= 3
    assert find_resume_checkpoint(run).path == str(saved)  # the resume picks it up


_SLOW_SAVE = textwrap.dedent("""
    import io, sys, time, torch
    from amm_lightning.cluster import AtomicCheckpointIO
    ckpt_io, target = AtomicCheckpointIO(), sys.argv[1]
    ckpt_io.save_checkpoint({"global_step": 1, "w": torch.arange(10)}, target)
    real_save = torch.save
    def slow_save(obj, f, *args, **kwargs):  # write a third, then stall: the kill lands mid-save
        buf = io.BytesIO(); real_save(obj, buf); data = buf.getvalue()
        f.write(data[: len(data) // 3]); f.flush(); print("writing", flush=True); time.sleep(120)
        f.write(data[len(data) // 3:])
    torch.save = slow_save
    ckpt_io.save_checkpoint({"global_step": 2, "w": torch.zeros(1 << 20)}, target)
""")


def test_kill_9_during_a_save_with_tmpdir_elsewhere_leaves_a_loadable_last(repo_root, tmp_path):
    target = tmp_path / "run" / "checkpoints" / "last.ckpt"
    env = {**train_env(tmp_path / "run"), "TMPDIR": "/dev/shm"}
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_SAVE, str(target)], cwd=repo_root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "writing", proc.stderr.read()
        proc.kill()
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert target.stat().st_size > 0 and _step(target) == 1  # the previous checkpoint, intact
    partial = list(target.parent.glob(".last.ckpt.tmp-*"))
    assert partial, "the partial write should sit next to the target, not in $TMPDIR"
    assert find_resume_checkpoint(tmp_path / "run").path == str(target)  # never picks the partial
    assert remove_stale_temp_files(tmp_path / "run") == partial and not any(target.parent.glob(".*tmp*"))


def test_trainer_checkpoints_go_through_the_atomic_writer(tmp_path):
    ckpt_io = AtomicCheckpointIO()
    target = tmp_path / "a" / "x.ckpt"
    ckpt_io.save_checkpoint({"global_step": 3, "state_dict": {"w": torch.ones(2)}}, str(target))
    assert _step(target) == 3 and not list(target.parent.glob(".*"))


def _save(path: Path, step: int, mtime: float | None = None):
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"global_step": step, "state_dict": {}}, path)
    if mtime is not None:
        os.utime(path, (mtime, mtime))


def test_resume_picks_the_highest_step_and_skips_unreadable(tmp_path):
    run = tmp_path / "run"
    _save(run / "checkpoints" / "step0000005.ckpt", 5, 100)
    _save(run / "checkpoints" / "last.ckpt", 5, 101)      # same step, newer file
    _save(run / "hpc_ckpt_1.ckpt", 7, 50)                  # older file, higher step: wins
    choice = find_resume_checkpoint(run)
    assert choice.path == str(run / "hpc_ckpt_1.ckpt") and choice.step == 7 and not choice.skipped
    (run / "hpc_ckpt_2.ckpt").write_bytes(b"")             # a 0-byte newest one
    (run / "checkpoints" / "interrupted.ckpt").write_bytes(b"PK\x03\x04garbage")
    choice = find_resume_checkpoint(run)
    assert choice.path == str(run / "hpc_ckpt_1.ckpt") and len(choice.skipped) == 2
    assert any("hpc_ckpt_2.ckpt" in s and "empty" in s for s in choice.skipped)
    os.unlink(run / "hpc_ckpt_1.ckpt")
    choice = find_resume_checkpoint(run)
    assert choice.path == str(run / "checkpoints" / "last.ckpt") and choice.step == 5


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _loss_steps(rows: list[dict]) -> list[int]:
    return [int(float(r["step"])) for r in rows if r.get("train/loss")]


def test_resume_falls_back_and_keeps_the_metrics_history(repo_root, tiny_data_root, tmp_path):
    run = tmp_path / "run"
    every = ["callbacks.model_checkpoint.every_n_train_steps=2"]
    out = run_train(repo_root, tiny_data_root, run, "trainer.max_steps=4", *every, *FAST)
    assert out.returncode == 0, out.log[-6000:]
    metrics = run / "csv" / "metrics.csv"
    first = _rows(metrics)
    assert _loss_steps(first) == [0, 1, 2, 3]
    # the two newest checkpoints are damaged (a kill during a copy, a full disk): fall back to step 2
    (run / "checkpoints" / "last.ckpt").write_bytes(b"")
    data = (run / "checkpoints" / "step0000004.ckpt").read_bytes()
    (run / "checkpoints" / "step0000004.ckpt").write_bytes(data[: len(data) // 2])

    out = run_train(repo_root, tiny_data_root, run, "trainer.max_steps=6", "ckpt_path=last", *every, *FAST)
    assert out.returncode == 0, out.log[-6000:]
    assert "skipped unreadable checkpoint" in out.log and "last.ckpt" in out.log
    assert "falling back to the newest readable checkpoint" in out.log
    assert f"{run / 'checkpoints' / 'step0000002.ckpt'} (step 2)" in out.log
    rows = _rows(metrics)
    # history kept: steps 0-1 of the first attempt, then the resumed attempt (2-5) once each
    assert _loss_steps(rows) == [0, 1, 2, 3, 4, 5], _loss_steps(rows)
    kept = [r for r in first if r.get("train/loss") and int(float(r["step"])) <= 1]
    assert [r["train/loss"] for r in rows if r in kept] == [r["train/loss"] for r in kept]
    assert _step(run / "checkpoints" / "last.ckpt") == 6


def test_csv_writer_keeps_rows_before_the_resumed_step(tmp_path):
    from amm_lightning.cluster import AppendingCSVLogger

    metrics = tmp_path / "csv" / "metrics.csv"
    metrics.parent.mkdir(parents=True)
    metrics.write_text("epoch,step,train/loss\n0,0,1.0\n0,1,0.9\n0,2,0.8\n0,3,0.7\n")
    for resume_step, kept in [(None, [0, 1, 2, 3]), (2, [0, 1]), (0, [])]:
        backup = metrics.read_text()
        logger = AppendingCSVLogger(save_dir=str(tmp_path), name="csv", version="")
        logger.resume_step = resume_step
        logger.log_metrics({"train/loss": 0.5, "val/ave": 0.1}, step=9)  # a new column too
        logger.save()
        rows = _rows(metrics)
        assert [int(r["step"]) for r in rows] == kept + [9], resume_step
        assert rows[-1]["val/ave"] == "0.1" and all("val/ave" in r for r in rows)
        metrics.write_text(backup)


def test_debug_limit_wins_over_the_experiment_and_config_reaches_loggers(repo_root, tiny_data_root,
                                                                         tmp_path):
    run = tmp_path / "run"
    # vae_tiny sets max_steps 300 / checkpoints every 100; debug=limit: 6 steps, every 3
    out = run_train(repo_root, tiny_data_root, run, "debug=limit", "logger=many", "data.batch_size=2",
                    "callbacks.latent_stats.max_batches=1", timeout=300)
    assert out.returncode == 0, out.log[-6000:]
    assert _step(run / "checkpoints" / "last.ckpt") == 6
    assert (run / "checkpoints" / "step0000003.ckpt").is_file()
    from omegaconf import OmegaConf

    for hp in (run / "csv" / "hparams.yaml", run / "tensorboard" / "hparams.yaml"):
        cfg = OmegaConf.load(hp)
        assert cfg.trainer.max_steps == 6 and cfg.model.net.width == 48, hp
    # wandb (offline): one run named by the run folder's id, its config record holds ours
    run_id = (run / "logger_run_id").read_text().strip()
    assert run_id == run_id_for(str(run))
    records = list((run / "wandb").glob(f"offline-run-*-{run_id}/run-{run_id}.wandb"))
    assert len(records) == 1, list((run / "wandb").iterdir())
    assert b'"max_steps":6' in records[0].read_bytes()


def test_run_id_is_stable_for_a_run_folder(tmp_path):
    a = run_id_for(str(tmp_path / "run"))
    assert a == run_id_for(str(tmp_path / "run")) != run_id_for(str(tmp_path / "other"))
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "logger_run_id").write_text("abc123\n")  # recorded by the first attempt
    assert run_id_for(str(tmp_path / "run")) == "abc123"


def test_bad_config_value_names_the_key(repo_root, tmp_path):
    out = run_train(repo_root, tmp_path / "no-data", tmp_path / "run", "trainer.max_steps=abc", timeout=120)
    assert out.returncode == 2, out.log[-3000:]
    err = out.stderr.strip().splitlines()
    assert err and err[-1] == ("amm-train: error: trainer.max_steps='abc' is a str; it must be int"), out.stderr
    assert "Traceback" not in out.stderr


def _composed(tmp_path, *overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    from amm_lightning.train import CONF_DIR

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=[f"hydra.run.dir={tmp_path}", *overrides], return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


@pytest.mark.parametrize("override,words", [("trainer.log_every_n_steps=1.5", "trainer.log_every_n_steps=1.5"),
                                            ("trainer.devices=1.5", "trainer.devices=1.5"),
                                            ("trainer.fast_dev_run=yes", "trainer.fast_dev_run='yes'"),
                                            ("seed=x", "seed='x' must be int")])
def test_config_checks_name_the_key(tmp_path, override, words):
    from amm_lightning.train import ConfigError, check_config

    with pytest.raises(ConfigError) as e:
        check_config(_composed(tmp_path, override))
    assert str(e.value).startswith(words) and "\n" not in str(e.value)


@pytest.mark.parametrize("extra", [[], ["experiment=vae_64f"], ["trainer=ddp_sim", "debug=limit"],
                                   ["trainer=gpu", "trainer.precision=bf16-mixed"]])
def test_config_checks_accept_the_shipped_configs(tmp_path, extra):
    from amm_lightning.train import check_config

    check_config(_composed(tmp_path, *extra))


def test_explicit_unreadable_checkpoint_is_one_line(tmp_path):
    from amm_lightning.bundles import CheckpointError
    from amm_lightning.train import resolve_ckpt_path

    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"bad\.ckpt: checkpoint is empty"):
        resolve_ckpt_path(str(bad), str(tmp_path))
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        resolve_ckpt_path(str(tmp_path / "nope.ckpt"), str(tmp_path))
    assert resolve_ckpt_path("last", str(tmp_path / "empty_run")) == (None, -1)


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if text in (proc / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


@pytest.mark.parametrize("trainer", ["cpu", "ddp_sim"])
def test_all_filtered_stream_exits_nonzero_within_a_minute(repo_root, tiny_data_root, tmp_path, trainer):
    """Every sample is larger than max_vertices: the stream gives up with an error (DATA), the
    run exits non-zero and, under DDP, no rank is left waiting in a collective."""
    run = tmp_path / f"run_{trainer}"
    t0 = time.monotonic()
    out = run_train(repo_root, tiny_data_root, run, f"trainer={trainer}", "data.max_vertices=3",
                    "trainer.max_steps=5", timeout=60)
    elapsed = time.monotonic() - t0
    assert out.returncode != 0, out.log[-4000:]
    assert "max_vertices" in out.log, out.log[-4000:]  # the error says what was filtered and why
    time.sleep(1.0)
    assert not _processes_mentioning(str(run)), f"ranks still running after {elapsed:.0f}s"
