"""Every row of every ablation table composes and runs fast_dev_run, in process.

The rows come from amm_lightning/ablation/tables.py (the source of truth): each distinct model
option of any table is composed as the sweep composes it (`experiment=ablation/tiny
model=ablation/<row>`, plus debug=fast_dev_run and a smaller width so each run takes a few
seconds), the real callbacks, datamodule, LightningModule and Trainer are instantiated from
that config, and one training and one validation step run on tiny synthetic shards shared by
all rows. Checked per row: both steps ran with finite losses, the row's name reached the config
(ablation.row), and every switch of the row reached the instantiated network as structure
(chunk length and head size, PLTA layers and their hop count, band weights as a buffer or a
parameter, the normal-injection layers), not only as an echo of the config.
(tests/ablation/test_ablation_sweep.py runs one row per table through the CLI instead.)
"""

from __future__ import annotations

from pathlib import Path

import hydra
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from amm_lightning.ablation.tables import MODELS, SWITCH_KEYS, TABLES
from amm_lightning.models.chunking import CHUNK_SIZE
from amm_lightning.train import CONF_DIR
from amm_lightning.utils.instantiate import instantiate_callbacks, instantiate_loggers


def _every_row_model() -> list[str]:
    """The distinct model options of all tables, in table and row order."""
    seen: list[str] = []
    for table in TABLES.values():
        for model in table.models():
            if model not in seen:
                seen.append(model)
    return seen


ROW_MODELS = _every_row_model()
# a few seconds per row on 2 CPU cores: a narrower net than vae_tiny (width 48), small batches
TINY = ["model.net.width=16", "model.net.num_heads=2", "model.net.dec_blocks=1",
        "model.net.latent_dim=8", "model.net.min_tokens=64", "data.batch_size=2", "data.num_workers=0",
        "data.val_num_workers=0", "data.shuffle_buffer=8", "model.preview_every_n_val=0",
        "callbacks.latent_stats.max_batches=1"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    """One tiny shard set for every row: synthetic clips, 16-frame windows, <= 4096 vertices
    (the demo data config's DM_4096v_16f_{train,val,test})."""
    from data_prep.pipeline import prepare
    from data_prep.synthetic import synthetic_sources

    root = tmp_path_factory.mktemp("every_row_data")
    summary = prepare([], root / "demo", sources=synthetic_sources(6, seed=1), windows=(16,),
                      subset_max_vertices=(4096,))
    for split in ("train", "val"):
        assert summary["subsets"][f"DM_4096v_16f_{split}"] > 0, summary["subsets"]
    return root


def test_rows_cover_every_table_row():
    """Parametrisation = every model any table row names (nothing hard-coded, nothing missed)."""
    assert set(ROW_MODELS) == {r.model for t in TABLES.values() for r in t.rows}
    assert len(ROW_MODELS) == len(set(ROW_MODELS)) and set(ROW_MODELS) <= set(MODELS)


def _compose(model: str, run_dir: Path, data_root: Path):
    GlobalHydra.instance().clear()
    overrides = ["experiment=ablation/tiny", f"model=ablation/{model}", "debug=fast_dev_run",
                 f"hydra.run.dir={run_dir}", f"paths.output_dir={run_dir}", f"paths.data_dir={data_root}", *TINY]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


def _check_switches_reached_net(net, switches: dict) -> None:
    """Each switch of the row, read back from the network's structure."""
    # (a) Flex: 24-frame chunks, or one holistic trajectory; the head predicts L_C x 3 offsets
    assert net.chunking == switches["chunking"]
    expected_lc = CHUNK_SIZE if switches["chunking"] == "chunk" else net.holistic_frames
    assert net.L_C == expected_lc and net.head.out_features == expected_lc * 3
    assert net.traj_embed.fourier.in_dim == expected_lc * 3
    # (d) TDGW: the flag the decoder's blend reads
    assert net.tdgw is switches["tdgw"]
    # (b) neighbourhood: no layers, the 1-ring mask (band 0 only) or PLTA bands 0..L_hop
    nb = switches["neighbourhood"]
    if nb == "none":
        assert len(net.plta) == 0
    else:
        assert len(net.plta) > 0
        for blk in net.plta:
            attn = blk.attn
            assert attn.neighbourhood == nb
            l_hop = 0 if nb == "one_ring" else switches["l_hop"]
            assert attn.l_hop == l_hop
            params, buffers = dict(attn.named_parameters()), dict(attn.named_buffers())
            if switches["gamma_learnable"]:  # w_l = exp(theta_l), a trained parameter
                assert "band_log_weight" in params and "band_weight" not in buffers
                theta = params["band_log_weight"]
                assert theta.shape == (l_hop + 1,) and theta.requires_grad
            else:  # fixed w_l = gamma^l, a buffer
                assert "band_weight" in buffers and "band_log_weight" not in params
                expected = switches["gamma"] ** torch.arange(l_hop + 1, dtype=torch.float32)
                assert buffers["band_weight"].shape == expected.shape
                assert torch.allclose(buffers["band_weight"].float().cpu(), expected)
    # (c) V_nor: normals before the PE (enc1: 6 input channels), fused before (enc2) or after
    # (enc3) the neighbourhood layers, or none
    emb = net.vertex_embed
    mode = switches["normal_mode"]
    assert emb.normal_mode == mode
    assert emb.coord.fourier.in_dim == (6 if mode == "enc1" else 3)
    assert hasattr(emb, "normal_proj") == (mode in ("enc2", "enc3"))


@pytest.mark.parametrize("model", ROW_MODELS)
def test_row_runs_fast_dev_run(model, data_root, tmp_path):
    cfg = _compose(model, tmp_path / "run", data_root)
    switches = MODELS[model]
    assert cfg.ablation.row == model and cfg.trainer.fast_dev_run is True
    for key in SWITCH_KEYS:  # the row's YAML and tables.py agree on the composed config
        assert cfg.model.net[key] == switches[key], key

    datamodule = hydra.utils.instantiate(cfg.data, _convert_="object")
    module = hydra.utils.instantiate(cfg.model, _convert_="object")
    _check_switches_reached_net(module.net, switches)
    # the callbacks and loggers the train entry builds (fast_dev_run silences the loggers)
    trainer = hydra.utils.instantiate(cfg.trainer, callbacks=instantiate_callbacks(cfg.get("callbacks")),
                                      logger=instantiate_loggers(cfg.get("logger")) or False, _convert_="object")
    trainer.fit(module, datamodule=datamodule)

    assert trainer.global_step == 1  # one optimizer step
    metrics = trainer.callback_metrics
    for key in ("train/loss", "val/loss"):  # one training and one validation step
        assert key in metrics, (key, sorted(metrics))
        assert torch.isfinite(metrics[key]), (key, metrics[key])
    assert all(torch.isfinite(p).all() for p in module.net.parameters())  # the step wrote finite weights


def test_switch_check_tells_every_pair_of_rows_apart():
    """The structural check above can fail: a network built with any other row's switches
    is refused (each row passes only with its own)."""
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

    nets = {m: DyMeshVAEFlex(preset="tiny", width=16, dec_blocks=1, latent_dim=8, **MODELS[m]) for m in ROW_MODELS}
    for model, net in nets.items():
        _check_switches_reached_net(net, MODELS[model])
        for other in ROW_MODELS:
            if other != model:
                with pytest.raises(AssertionError):
                    _check_switches_reached_net(net, MODELS[other])
