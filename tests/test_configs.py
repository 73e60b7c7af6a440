"""Every config group option composes; every experiment composes with the CPU debug setup
and its model/datamodule instantiate."""

from __future__ import annotations

from pathlib import Path

import hydra
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from amm_lightning.train import CONF_DIR

CONF = Path(CONF_DIR)
GROUPS = ["data", "model", "trainer", "logger", "callbacks", "paths", "hydra", "debug"]


def _options(group: str) -> list[str]:
    root = CONF / group
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.yaml"))


def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


def _resolve(cfg):
    """Resolve every interpolation outside the (read-only) hydra node; returns a DictConfig."""
    body = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    return OmegaConf.create(OmegaConf.to_container(body, resolve=True))


def test_debug_comes_after_experiment_in_defaults():
    # debug=... must win over the experiment's settings (issue 10); the train entry rewrites
    # `+experiment=` to `experiment=` so both spellings work on the command line
    defaults = OmegaConf.to_container(OmegaConf.load(CONF / "train.yaml").defaults)
    names = [next(iter(d)) if isinstance(d, dict) else d for d in defaults]
    assert names.index("experiment") < names.index("debug")
    assert {"data", "model", "trainer", "logger", "callbacks", "paths", "hydra", "debug"} <= set(names)


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)
                                          if g != "hydra"])
def test_group_option_composes(group, option, tmp_path):
    cfg = _compose([f"{group}={option}", f"hydra.run.dir={tmp_path}"])
    cfg = _resolve(cfg)  # every interpolation resolves
    assert cfg.trainer._target_ == "lightning.pytorch.Trainer"


EXPERIMENTS = _options("experiment")


def test_there_are_experiments():
    assert {"vae_tiny", "vae_16f", "vae_32f", "vae_64f", "vae_curriculum"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_and_instantiates(name, tmp_path):
    cfg = _compose([f"experiment={name}", "trainer=cpu", "debug=fast_dev_run",
                    f"hydra.run.dir={tmp_path}"])
    _resolve(cfg)
    assert cfg.trainer.fast_dev_run is True
    model = hydra.utils.instantiate(cfg.model, _convert_="object")
    assert sum(p.numel() for p in model.parameters()) > 0
    dm = hydra.utils.instantiate(cfg.data, _convert_="object")
    assert dm is not None


def test_cli_prints_composed_config(repo_root):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "amm_lightning.train", "--cfg", "job",
                          "+experiment=vae_64f"], cwd=repo_root, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    cfg = OmegaConf.create(out.stdout)
    assert cfg.model._target_.endswith("VAELitModule")
    assert cfg.data._target_.endswith("MeshDataModule")


ABLATION_ROWS = [o for o in _options("model") if o.startswith("ablation/")]


@pytest.mark.parametrize("row", ABLATION_ROWS)
def test_ablation_row_is_a_model_choice_of_one_experiment(row, tmp_path):
    """`-m +experiment=ablation/tiny model=ablation/a,ablation/b` sweeps the rows: the
    command-line model choice beats the experiment's default row, and the run is tagged."""
    cfg = _compose(["experiment=ablation/tiny", f"model={row}", f"hydra.run.dir={tmp_path}"])
    resolved = _resolve(cfg)
    name = row.removeprefix("ablation/")
    assert resolved.ablation.row == name and name in resolved.tags  # the row names itself
    row_net = OmegaConf.load(CONF / "model" / f"{row}.yaml").model.net
    for key, value in row_net.items():  # the row's switches arrive unchanged
        assert resolved.model.net[key] == value, key
    assert resolved.model.net.width == 48  # on the tiny widths of the experiment
    model = hydra.utils.instantiate(cfg.model, _convert_="object")
    assert model.net.width == 48


def test_ablation_experiments_are_one_per_schedule():
    assert {o for o in EXPERIMENTS if o.startswith("ablation/")} == {"ablation/curriculum", "ablation/tiny"}
