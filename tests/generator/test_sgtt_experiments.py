"""Every sgtt experiment runs: fast_dev_run through the train entry (sgtt_tiny on raw shards,
encoding on the fly), in-process fast_dev_run of each experiment config on cached latents
(paper-size nets shrunk to the tiny preset), and a 2-process CPU DDP run that checkpoints and
exports an SGTT bundle which loads with its hash-checked VAE."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import hydra
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from amm_lightning.train import CONF_DIR

REPO = Path(__file__).resolve().parents[2]
TINY_NET = ["model.net.width=64", "model.net.depth=2", "model.net.heads=4", "model.net.mlp_ratio=2.0"]


def _experiment_override(name: str) -> str:
    # train.yaml lists `experiment` in its defaults (then `experiment=`) or not (`+experiment=`)
    defaults = OmegaConf.to_container(OmegaConf.load(Path(CONF_DIR) / "train.yaml").defaults)
    listed = any(isinstance(d, dict) and "experiment" in d for d in defaults)
    return f"{'' if listed else '+'}experiment={name}"


def _train_cli(run_dir: Path, *overrides: str, timeout: int = 600) -> str:
    env = {**os.environ, "AMM_RUNS_DIR": str(run_dir.parent), "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "amm_lightning.train", f"hydra.run.dir={run_dir}", *overrides]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    log = out.stdout + out.stderr
    assert out.returncode == 0, f"{' '.join(cmd)}\n{log[-6000:]}"
    return log


def test_train_entry_fast_dev_run_on_raw_shards(gen_data_root, tiny_vae_bundle, tmp_path):
    log = _train_cli(tmp_path / "run", "+experiment=sgtt_tiny", "debug=fast_dev_run",
                     f"paths.data_dir={gen_data_root}", f"model.vae_bundle={tiny_vae_bundle}")
    assert "'val/loss'" in log and "'val/sample_amd'" in log and "'val/sample_amd_ref'" in log


@pytest.mark.parametrize("name,extra", [
    ("sgtt_tiny", ["data=latents_demo"]),
    ("sgtt_16f", TINY_NET), ("sgtt_32f", TINY_NET), ("sgtt_64f", TINY_NET), ("sgtt_curriculum", TINY_NET),
])
def test_experiment_fast_dev_run(name, extra, latent_root, tiny_vae_bundle, tmp_path):
    GlobalHydra.instance().clear()
    overrides = [_experiment_override(name), "trainer=cpu", "logger=csv", "debug=fast_dev_run",
                 f"hydra.run.dir={tmp_path}", f"paths.output_dir={tmp_path}", f"paths.data_dir={latent_root}",
                 f"model.vae_bundle={tiny_vae_bundle}", "model.sample_steps=2", "data.num_workers=0",
                 "data.val_num_workers=0", "data.pin_memory=false", "data.batch_size=2", *extra]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    assert cfg.data.source == "latents"
    dm = hydra.utils.instantiate(cfg.data, _convert_="object")
    model = hydra.utils.instantiate(cfg.model, _convert_="object")
    trainer = hydra.utils.instantiate(cfg.trainer, callbacks=[], logger=False, _convert_="object")
    trainer.fit(model, datamodule=dm)
    metrics = trainer.callback_metrics
    assert torch.isfinite(metrics["train/loss"]) and torch.isfinite(metrics["val/loss"])
    assert "val/sample_amd" in metrics


def test_ddp_two_cpu_processes_then_export(latent_root, tiny_vae_bundle, tmp_path):
    from amm_lightning.bundles import load_sgtt_bundle

    run = tmp_path / "ddp"
    log = _train_cli(run, "+experiment=sgtt_tiny", "data=latents_demo", "trainer=ddp_sim", "trainer.max_steps=2",
                     "data.epoch_steps=2", "trainer.limit_val_batches=1", "callbacks.model_checkpoint.every_n_train_steps=2",
                     f"paths.data_dir={latent_root}", f"model.vae_bundle={tiny_vae_bundle}", "model.sample_steps=2",
                     "model.sample_guidance=4.5", "model.sample_guidance_max_t=0.7",
                     "export=true", f"paths.export_dir={tmp_path / 'exports'}")
    assert "MEMBER: 2/2" in log
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 2
    from amm_lightning.bundles import bundle_hash

    assert ckpt["sgtt_conditioning"]["vae_bundle_hash"] == bundle_hash(tiny_vae_bundle)
    assert not any(k.startswith(("vae", "_frozen", "text")) for k in ckpt["state_dict"])  # frozen parts not saved
    bundle = load_sgtt_bundle(tmp_path / "exports" / "sgtt_tiny")
    assert bundle.vae.hash == bundle_hash(tiny_vae_bundle)
    assert bundle.text_id["name"] == "minilm"
    assert bundle.sampling == {"guidance": 4.5, "guidance_max_t": 0.7, "rigidity": 0.0}  # the run's guidance, the bundle's default


def test_sgtt_bundle_with_a_foreign_vae_is_refused(tiny_vae_bundle, tmp_path):
    import shutil

    from safetensors.torch import load_file, save_file

    from amm_lightning.bundles import BundleError, write_bundle_config
    from amm_lightning.bundles import bundle_hash
    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS
    from amm_lightning.bundles import load_sgtt_bundle

    out = tmp_path / "sgtt"
    out.mkdir()
    save_file(SGTT.from_preset("tiny").state_dict(), str(out / "model.safetensors"))
    shutil.copytree(tiny_vae_bundle, out / "vae")
    write_bundle_config(out, "SGTT", dict(SGTT_PRESETS["tiny"]),
                        vae_bundle={"path": "vae", "hash": bundle_hash(tiny_vae_bundle)}, text_encoder=None)
    assert load_sgtt_bundle(out).sgtt is not None
    sd = load_file(str(out / "vae" / "model.safetensors"))
    sd["head.bias"] = sd["head.bias"] + 1.0
    save_file(sd, str(out / "vae" / "model.safetensors"))  # another VAE in the same folder
    with pytest.raises(BundleError, match="not the one this SGTT was trained with"):
        load_sgtt_bundle(out)


def test_checkpoint_of_another_vae_is_refused():
    from amm_lightning.bundles import ConditioningMismatchError, check_conditioning

    current = {"vae_bundle": "a", "vae_bundle_hash": "1" * 64, "text_encoder": {"name": "minilm", "weights_hash": "x"}}
    check_conditioning(dict(current), current, "checkpoint")
    with pytest.raises(ConditioningMismatchError, match="trained on VAE bundle"):
        check_conditioning({**current, "vae_bundle_hash": "2" * 64}, current, "checkpoint")
    with pytest.raises(ConditioningMismatchError, match="text encoder"):
        check_conditioning({**current, "text_encoder": {"name": "minilm", "weights_hash": "y"}}, current, "checkpoint")
