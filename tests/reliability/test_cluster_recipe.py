"""The cluster recipe (issue 22): slurm/train.sbatch takes N nodes x G GPUs from the
allocation's own variables (run here with a stand-in `srun` that records its arguments), and
the lr scaling rule the configs apply (callbacks.lr_scaling: sqrt of ranks x accumulation
over the config's reference rank count)."""
from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from amm_lightning.modules.callbacks import LRScaling

REPO = Path(__file__).resolve().parents[2]
SBATCH = REPO / "slurm" / "train.sbatch"


def _sbatch(tmp_path: Path, env: dict, *args: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    """Run the script as Slurm would, with PATH's srun recording its argv."""
    bin_dir, venv = tmp_path / "bin", tmp_path / "venv"
    (venv / "bin").mkdir(parents=True, exist_ok=True)
    (venv / "bin" / "activate").write_text("")
    bin_dir.mkdir(exist_ok=True)
    record = tmp_path / "srun_args"
    (bin_dir / "srun").write_text(f'#!/bin/bash\nprintf "%s\\n" "$@" > {record}\n')
    (bin_dir / "srun").chmod(0o755)
    base = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "AMM_"))}
    full = dict(base, PATH=f"{bin_dir}:{base['PATH']}", AMM_VENV=str(venv), SLURM_SUBMIT_DIR=str(tmp_path),
                SLURM_JOB_ID="77", SLURM_CPUS_PER_TASK="6", **env)
    proc = subprocess.run(["bash", str(SBATCH), *args], env=full, capture_output=True, text=True, timeout=30)
    return proc, (record.read_text().splitlines() if record.is_file() else [])


@pytest.mark.parametrize("env,nodes,gpus", [
    ({"SLURM_NNODES": "2", "SLURM_GPUS_ON_NODE": "8", "SLURM_NTASKS_PER_NODE": "8"}, 2, 8),
    ({"SLURM_NNODES": "1", "SLURM_GPUS_ON_NODE": "4", "SLURM_NTASKS_PER_NODE": "8"}, 1, 4),  # GPUs decide
    ({"SLURM_NNODES": "3", "SLURM_GPUS_PER_NODE": "a100:2"}, 3, 2),
    ({"SLURM_NNODES": "4", "SLURM_NTASKS_PER_NODE": "8(x4)"}, 4, 8),
])
def test_sbatch_takes_nodes_and_gpus_from_slurm(tmp_path, env, nodes, gpus):
    proc, argv = _sbatch(tmp_path, {"AMM_DATA_DIR": "/shards", **env}, "+experiment=vae_16f")
    assert proc.returncode == 0, proc.stderr
    assert f"{nodes} nodes x {gpus} GPUs" in proc.stdout
    assert argv[:4] == ["--kill-on-bad-exit=1", f"--nodes={nodes}", f"--ntasks-per-node={gpus}",
                        f"--ntasks={nodes * gpus}"], argv
    assert f"trainer.num_nodes={nodes}" in argv and f"trainer.devices={gpus}" in argv, argv
    assert "data.num_workers=6" in argv and f"hydra.run.dir={tmp_path}/runs/slurm/77" in argv, argv
    assert argv[-1] == "+experiment=vae_16f"  # the user's overrides come last (they win)


def test_sbatch_refuses_without_gpus_or_data(tmp_path):
    proc, argv = _sbatch(tmp_path, {"SLURM_NNODES": "1", "AMM_DATA_DIR": "/shards"})
    assert proc.returncode == 2 and not argv
    assert proc.stderr.strip().startswith("train.sbatch: error: cannot tell the GPUs per node"), proc.stderr
    proc, argv = _sbatch(tmp_path, {"SLURM_NNODES": "1", "SLURM_GPUS_ON_NODE": "2"})
    assert proc.returncode == 2 and "set AMM_DATA_DIR" in proc.stderr and not argv, proc.stderr
    proc, argv = _sbatch(tmp_path, {"SLURM_NNODES": "1", "SLURM_GPUS_ON_NODE": "2"}, "data.data_dir=/mine")
    assert proc.returncode == 0 and argv[-1] == "data.data_dir=/mine", proc.stderr


@pytest.mark.parametrize("rule,world,accumulate,reference,factor", [
    ("sqrt", 32, 1, 32, 1.0), ("sqrt", 8, 1, 32, 0.5), ("sqrt", 2, 2, 1, 2.0),
    ("linear", 8, 1, 32, 0.25), ("none", 8, 1, 32, 1.0)])
def test_lr_scaling_rule(rule, world, accumulate, reference, factor):
    cb = LRScaling(rule, reference)
    module = SimpleNamespace(optimizer_factory=functools.partial(torch.optim.AdamW, lr=2e-4, weight_decay=0.01))
    cb.setup(SimpleNamespace(world_size=world, accumulate_grad_batches=accumulate), module, "fit")
    assert module.optimizer_factory.keywords == {"lr": pytest.approx(2e-4 * factor), "weight_decay": 0.01}
    opt = module.optimizer_factory(params=[torch.nn.Parameter(torch.zeros(2))])
    assert opt.param_groups[0]["lr"] == pytest.approx(2e-4 * factor)


def test_lr_scaling_reference_of_the_configs():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from amm_lightning.train import CONF_DIR

    refs = {}
    for exp in ("vae_tiny", "sgtt_tiny", "vae_16f", "vae_curriculum", "sgtt_curriculum", "ablation/curriculum"):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            cfg = compose("train", overrides=[f"experiment={exp}"])
        refs[exp] = (cfg.callbacks.lr_scaling.rule, cfg.callbacks.lr_scaling.reference_world_size)
    GlobalHydra.instance().clear()
    assert refs == {"vae_tiny": ("sqrt", 1), "sgtt_tiny": ("sqrt", 1), "vae_16f": ("sqrt", 32),
                    "vae_curriculum": ("sqrt", 32), "sgtt_curriculum": ("sqrt", 32),
                    "ablation/curriculum": ("sqrt", 32)}
    with pytest.raises(ValueError, match="rule must be one of"):
        LRScaling("cubic")
