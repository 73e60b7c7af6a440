"""conf/data/*.yaml compose under the primary config and instantiate a MeshDataModule (or subclass)
(shards are only resolved at setup, so no data is needed here)."""

from pathlib import Path

import hydra
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from amm_lightning.data.datamodule import MeshDataModule

CONF = Path(__file__).resolve().parents[2] / "conf"
# latents_*.yaml (GEN-MODULE) interpolate model.vae_bundle: they compose with model=sgtt*
# and are tested under tests/generator
OPTIONS = sorted(p.stem for p in (CONF / "data").glob("*.yaml") if not p.stem.startswith("latents"))


def _data_cfg(option, tmp_path, extra=()):
    GlobalHydra.instance().clear()
    overrides = [f"data={option}", f"hydra.run.dir={tmp_path}", *extra]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


@pytest.mark.parametrize("option", OPTIONS)
def test_data_option_instantiates(option, tmp_path):
    cfg = _data_cfg(option, tmp_path)
    dm = hydra.utils.instantiate(cfg.data)
    assert isinstance(dm, MeshDataModule)  # or a subclass (SGTTDataModule for latents_*)
    assert dm.stages and all(s.batch_size or s.max_tokens for s in dm.stages)


def test_paper_schedules(tmp_path):
    dm = hydra.utils.instantiate(_data_cfg("stages_curriculum", tmp_path).data)
    assert [(s.frames, s.steps, s.batch_size) for s in dm.stages] == [(16, 30000, 16), (32, 30000, 16), (64, 30000, 16)]
    assert [s.train for s in dm.stages] == ["DM_8192v_16f_train", "DM_8192v_32f_train", "DM_8192v_64f_train"]
    for f in (16, 32, 64):
        (stage,) = hydra.utils.instantiate(_data_cfg(f"stages_{f}f", tmp_path).data).stages
        assert stage.frames == f and stage.train == f"DM_8192v_{f}f_train" and stage.steps is None
    # the generator reuses the mechanism with its own numbers
    dm = hydra.utils.instantiate(_data_cfg("stages_curriculum", tmp_path,
                                           ["data.steps_per_stage=50000", "data.batch_size=8"]).data)
    assert [(s.steps, s.batch_size) for s in dm.stages] == [(50000, 8)] * 3 and dm.total_steps == 150000
