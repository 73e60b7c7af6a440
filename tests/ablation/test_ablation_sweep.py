"""The ablation commands end to end on CPU, as subprocesses (the way users run them), on
tiny synthetic shards: one row of every table through fast_dev_run in one multirun, and
the sweep command running a whole 2-row table (Tab. tdgw) for a few steps with a test
pass, then the report command writing that table with both rows and the paper's numbers."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from amm_lightning.ablation.tables import TABLES


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    from data_prep.pipeline import prepare
    from data_prep.synthetic import synthetic_sources

    root = tmp_path_factory.mktemp("ablation_data")
    summary = prepare([], root / "demo", sources=synthetic_sources(12, seed=0), windows=(16,),
                      subset_max_vertices=(4096,))
    for split in ("train", "val", "test"):
        assert summary["subsets"][f"DM_4096v_16f_{split}"] > 0
    return root


def _run(repo_root: Path, cmd: list[str], timeout: int = 300) -> str:
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, cwd=repo_root, env=env, capture_output=True, text=True, timeout=timeout)
    log = out.stdout + out.stderr
    assert out.returncode == 0, f"{' '.join(cmd)}\n{log[-6000:]}"
    return log


# one row per table, each a different mix of switches
FAST_DEV_ROWS = {"hybrid": "full", "plta": "gamma_learnable", "normal": "normal_enc1", "tdgw": "flex_tdgw"}


def test_one_row_per_table_runs_fast_dev_run(repo_root, data_root, tmp_path):
    assert set(FAST_DEV_ROWS) == set(TABLES)
    for table, model in FAST_DEV_ROWS.items():
        assert model in TABLES[table].models()
    sweep_dir = tmp_path / "fdr"
    log = _run(repo_root, [
        sys.executable, "-m", "amm_lightning.train", "-m", "experiment=ablation/tiny", "debug=fast_dev_run",
        "model=" + ",".join(f"ablation/{m}" for m in FAST_DEV_ROWS.values()),
        f"paths.data_dir={data_root}", f"hydra.sweep.dir={sweep_dir}"])
    for i, model in enumerate(FAST_DEV_ROWS.values()):
        run = sweep_dir / f"{i}_{model}"
        assert f"run folder:  {run}" in log  # each job in its own <n>_<row> folder
        cfg = OmegaConf.load(run / "config_resolved.yaml")
        assert cfg.ablation.row == model and cfg.trainer.fast_dev_run is True
    assert log.count("test/ave") >= len(FAST_DEV_ROWS)  # every job reached its test pass


def test_sweep_runs_a_two_row_table_and_report_writes_it(repo_root, data_root, tmp_path):
    sweep_dir = tmp_path / "tdgw_sweep"
    log = _run(repo_root, [
        sys.executable, "-m", "amm_lightning.ablation", "sweep", "tdgw", "--tiny",
        f"paths.data_dir={data_root}", f"hydra.sweep.dir={sweep_dir}",
        "trainer.max_steps=2", "data.epoch_steps=2", "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=2", "callbacks.model_checkpoint.every_n_train_steps=2",
        "callbacks.latent_stats.max_batches=1"])
    assert "-m experiment=ablation/tiny ablation.table=tdgw model=ablation/flex_only,ablation/flex_tdgw" in log
    for i, model in enumerate(["flex_only", "flex_tdgw"]):
        run = sweep_dir / f"{i}_{model}"
        hparams = OmegaConf.load(run / "csv" / "hparams.yaml")  # the row in the logged hyperparameters
        assert hparams.ablation.row == model and hparams.ablation.table == "tdgw"
        assert model in hparams.tags and "table=tdgw" in hparams.tags
        assert (run / "checkpoints" / "last.ckpt").is_file()

    out = tmp_path / "report" / "tdgw.md"
    log = _run(repo_root, [sys.executable, "-m", "amm_lightning.ablation", "report", str(sweep_dir),
                           "--table", "tdgw", "--out", str(out)], timeout=120)
    with open(out.with_suffix(".csv"), newline="") as f:
        recs = list(csv.DictReader(f))
    assert [r["row"] for r in recs] == ["without", "with"]
    for rec, model in zip(recs, ["flex_only", "flex_tdgw"]):
        assert rec["status"] == "ok" and rec["run"] == str(sweep_dir / f"{TABLES['tdgw'].models().index(model)}_{model}")
        assert rec["test_set"] == "DM_4096v_16f_test" and rec["paper_test_set"] == "DM_8192v_64f_test"
        for m in ("ave", "rho_abn_2", "rho_abn_5", "rho_abn_10", "static_ave"):
            assert 0 <= float(rec[m]) < 1, (model, m)
        assert 0 < float(rec["ave"])
    assert [float(r["paper_ave"]) for r in recs] == [0.0070, 0.0066]
    text = out.read_text()
    assert "| w/o TDGW | `ablation/flex_only` |" in text and "| w/ TDGW | `ablation/flex_tdgw` |" in text
    assert "| 0.0070 |" in text and "| 0.0066 |" in text and "missing" not in text.split("### ")[1]
