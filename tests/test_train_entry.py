"""The user's entry point end to end, as a subprocess (the way users and SLURM run it):
fast_dev_run on shards built from the real sample meshes, a 2-process CPU DDP run,
a resume that continues the step count, and export of the result to a bundle."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from amm_lightning.bundles import BundleError, export_bundle, load_bundle


@pytest.fixture(scope="module")
def data_root(real_data_dir, tmp_path_factory) -> Path:
    from data_prep.pipeline import prepare
    from data_prep.synthetic import synthetic_sources

    root = tmp_path_factory.mktemp("data")
    summary = prepare([str(real_data_dir)], root / "demo", sources=synthetic_sources(12, seed=0),
                      windows=(16, 32), subset_max_vertices=(4096,))
    assert summary["subsets"]["DM_4096v_16f_train"] > 0
    assert summary["subsets"]["DM_4096v_16f_val"] > 0
    return root


def _train(repo_root: Path, data_root: Path, run_dir: Path, *overrides: str, timeout=420):
    env = {**os.environ, "AMM_RUNS_DIR": str(run_dir.parent), "WANDB_MODE": "offline",
           "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "amm_lightning.train", "+experiment=vae_tiny",
           f"paths.data_dir={data_root}", f"hydra.run.dir={run_dir}", *overrides]
    out = subprocess.run(cmd, cwd=repo_root, env=env, capture_output=True, text=True, timeout=timeout)
    log = out.stdout + out.stderr
    assert out.returncode == 0, f"{' '.join(cmd)}\n{log[-6000:]}"
    return log


def _step_of(ckpt: Path) -> int:
    return int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])


def test_fast_dev_run_on_real_shards(repo_root, data_root, tmp_path):
    log = _train(repo_root, data_root, tmp_path / "fdr", "debug=fast_dev_run")
    assert "run folder:" in log
    assert (tmp_path / "fdr" / "config_resolved.yaml").is_file()


def test_ddp_two_cpu_processes(repo_root, data_root, tmp_path):
    run = tmp_path / "ddp"
    log = _train(repo_root, data_root, run, "trainer=ddp_sim", "trainer.max_steps=3",
                 "data.epoch_steps=3", "trainer.limit_val_batches=2",
                 "callbacks.model_checkpoint.every_n_train_steps=3")
    assert "MEMBER: 2/2" in log  # both ranks joined the gloo process group
    assert _step_of(run / "checkpoints" / "last.ckpt") == 3


def test_resume_continues_and_exports(repo_root, data_root, tmp_path):
    run = tmp_path / "resume"
    common = ["trainer.limit_val_batches=1", "data.epoch_steps=2",
              "callbacks.model_checkpoint.every_n_train_steps=2"]
    _train(repo_root, data_root, run, "trainer.max_steps=4", *common)
    last = run / "checkpoints" / "last.ckpt"
    assert _step_of(last) == 4
    log = _train(repo_root, data_root, run, "trainer.max_steps=6", "ckpt_path=last", "export=true",
                 f"paths.export_dir={tmp_path / 'exports'}", *common)
    assert "Restoring states from the checkpoint" in log
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 6
    assert ckpt["ema_state_dict"]["num_updates"] == 6  # the EMA resumed too, not restarted

    bundle = tmp_path / "exports" / "vae_tiny"
    assert (bundle / "model.safetensors").is_file()
    loaded = load_bundle(bundle)
    net, meta = loaded.net, loaded.config
    assert meta["format_version"] == 2 and meta["net"]["class"] == "DyMeshVAEFlex"
    assert meta["ema"] and meta["global_step"] == 6
    stats = meta["latent_stats"]  # written by LatentStatsCallback, copied by export
    assert len(stats["traj"]["mean"]) == 32 and all(s >= 0 for s in stats["traj"]["std"])
    shadow = ckpt["ema_state_dict"]["shadow"]
    for name, p in net.named_parameters():
        torch.testing.assert_close(p.detach(), shadow[name].to(p.dtype))


def test_export_requires_existing_checkpoint(tmp_path):
    with pytest.raises(BundleError, match="checkpoint not found"):
        export_bundle(tmp_path / "missing.ckpt", tmp_path / "out")
