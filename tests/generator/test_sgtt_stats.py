"""The SGTT's own latent statistics and coordinates (issue 18): computed at fit start over its
own training latents in the rest-pose coordinates sampling uses, saved in checkpoints and
bundles, used by sampling (sample.py too, also for latent_sample=mean); old bundles without
them fall back to the VAE's with a warning. The demo SGTT trains on 1- and 2-chunk batches."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from amm_lightning.train import CONF_DIR
from test_latents import _module
from test_sgtt_experiments import _experiment_override


@pytest.fixture(scope="module")
def skewed_vae(tiny_vae_bundle, tmp_path_factory) -> Path:
    """The tiny VAE bundle with statistics of other data (as a VAE's validation split in
    data_prep coordinates would be): what the SGTT must not use."""
    out = tmp_path_factory.mktemp("skewed") / "vae"
    shutil.copytree(tiny_vae_bundle, out)
    st = json.loads((out / "latent_stats.json").read_text())
    for name in ("vertex", "traj", "traj_mu"):
        st[name]["mean"] = [m + 3.0 for m in st[name]["mean"]]
        st[name]["std"] = [s * 5.0 for s in st[name]["std"]]
    (out / "latent_stats.json").write_text(json.dumps(st))
    (out / "latent_stats.safetensors").unlink(missing_ok=True)
    return out


def _latent_batches(latent_root: Path, subset: str, bundle: Path):
    from amm_lightning.data.latent_datamodule import SGTTDataModule

    dm = SGTTDataModule(source="latents", data_dir=str(latent_root / "latents" / "demo"),
                        stages=[{"name": "s", "frames": 32, "train": subset, "val": subset}],
                        batch_size=4, vae_bundle=None, num_workers=0, epoch_steps=2)
    dm.setup("fit")
    return dm, list(dm.latent_stats_batches())


def _direct_stats(batches):
    """Exact statistics of Z = mu + sigma eps over the real rows (float64)."""
    mus, s2, shapes = [], [], []
    for b in batches:
        real = b["chunk_mask"][:, :, None] & b["token_mask"][:, None, :]
        mus.append(b["mu"][real].double())
        s2.append(b["logvar"][real].double().exp())
        shapes.append(b["shape_latent"][b["token_mask"]].double())
    mu, s2, sh = torch.cat(mus), torch.cat(s2), torch.cat(shapes)
    return {"traj": (mu.mean(0), (mu.var(0, unbiased=False) + s2.mean(0)).sqrt()),
            "traj_mu": (mu.mean(0), mu.std(0, unbiased=False)), "vertex": (sh.mean(0), sh.std(0, unbiased=False))}


@pytest.mark.parametrize("latent_sample", ["posterior", "mean"])
def test_fit_uses_own_stats_then_checkpoint_and_bundle_keep_them(latent_root, skewed_vae, tmp_path, latent_sample):
    from lightning.pytorch import Trainer

    from amm_lightning.bundles import export_bundle, load_sgtt_bundle

    dm, batches = _latent_batches(latent_root, "DM_4096v_16f_train", skewed_vae)
    module = _module(skewed_vae, text_encoder="minilm", ema_decay=None, sample_every_n_val=0,
                     latent_sample=latent_sample, stats_max_batches=None)
    trainer = Trainer(max_steps=1, accelerator="cpu", logger=False, enable_progress_bar=False,
                      enable_model_summary=False, limit_val_batches=0, default_root_dir=tmp_path)
    trainer.fit(module, datamodule=dm)
    want = _direct_stats(batches)
    key = "traj_mu" if latent_sample == "mean" else "traj"
    got = module.latent_stats
    for name, ref in (("vertex", "vertex"), ("traj", key)):
        torch.testing.assert_close(got[name]["mean"].double(), want[ref][0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(got[name]["std"].double(), want[ref][1], rtol=1e-4, atol=1e-5)
    # the training inputs are unit-scaled with them (the VAE's skewed ones would give ~0.2)
    z = torch.cat([module.latents_of(b, sample=False)["z"][b["chunk_mask"][:, :, None] & b["token_mask"][:, None]]
                   for b in batches])
    if latent_sample == "mean":
        assert 0.9 < float(z.std()) < 1.1 and abs(float(z.mean())) < 0.05

    ckpt = tmp_path / "last.ckpt"
    trainer.save_checkpoint(ckpt)
    (tmp_path / "config_resolved.yaml").write_text(
        "model:\n  net:\n    _target_: amm_lightning.models.sgtt.SGTT\n"
        + "".join(f"    {k}: {v}\n" for k, v in module.net.config().items()))
    out = export_bundle(ckpt, tmp_path / "bundle")
    loaded = load_sgtt_bundle(out)
    for name in ("vertex", "traj"):
        torch.testing.assert_close(loaded.latent_stats[name]["std"], got[name]["std"])
    # a module restored from the checkpoint keeps them (no recomputation on resume)
    again = _module(skewed_vae, text_encoder="minilm", latent_sample=latent_sample)
    again.on_load_checkpoint(torch.load(ckpt, weights_only=True))
    torch.testing.assert_close(again.latent_stats["traj"]["mean"], got["traj"]["mean"])


def test_old_bundle_falls_back_to_the_vae_stats_with_a_warning(latent_root, skewed_vae, tmp_path):
    from amm_lightning.bundles import SGTTBundle, load_frozen_vae

    vae = load_frozen_vae(skewed_vae)
    b = SGTTBundle(tmp_path, torch.nn.Identity(), vae, None, {"latent_sample": "mean"})
    with pytest.warns(UserWarning, match="without its own latent statistics"):
        stats = b.latent_stats
    torch.testing.assert_close(stats["traj"]["std"], vae.latent_stats["traj_mu"]["std"])


def tiny_sgtt_bundle(vae: Path, out: Path, latent_sample: str = "posterior", latent_stats: dict | None = None) -> Path:
    """An untrained tiny SGTT exported as a bundle on ``vae`` (no own statistics unless given)."""
    from safetensors.torch import save_file

    from amm_lightning.bundles import bundle_hash, write_bundle_config
    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS
    from amm_lightning.bundles import build_text_encoder_from_config, complete_sgtt_bundle, text_encoder_id

    kwargs = dict(SGTT_PRESETS["tiny"])
    out.mkdir(parents=True)
    torch.manual_seed(0)
    save_file({k: v.contiguous() for k, v in SGTT(**kwargs).state_dict().items()}, str(out / "model.safetensors"))
    write_bundle_config(out, "SGTT", kwargs, ema=False, global_step=0, source_checkpoint="")
    return complete_sgtt_bundle(out, {"vae_bundle": str(vae), "vae_bundle_hash": bundle_hash(vae),
                                      "text_encoder": text_encoder_id(build_text_encoder_from_config("minilm")),
                                      "latent_sample": latent_sample}, latent_stats=latent_stats)


def test_sample_cli_hands_animate_the_bundle_stats(monkeypatch, skewed_vae, tmp_path):
    """sample.py passes SGTTBundle.latent_stats (traj_mu for a mean bundle), not the VAE's traj."""
    import trimesh

    from amm_lightning import sample
    from amm_lightning.bundles import load_frozen_vae

    out = tiny_sgtt_bundle(skewed_vae, tmp_path / "sgtt", "mean")  # an old bundle: no own statistics
    mesh = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=1).export(mesh)
    seen = {}

    def fake_animate(*args, latent_stats, **kw):
        seen["stats"] = latent_stats
        raise ValueError("stop here")

    monkeypatch.setattr("amm_lightning.animate.animate", fake_animate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sample.main(["--bundle", str(out), "--mesh", str(mesh), "--prompt", "a ball spins",
                         "--out", str(tmp_path / "o.glb"), "--frames", "16", "--steps", "1"])
        except SystemExit:
            pass
    vae = load_frozen_vae(skewed_vae)
    torch.testing.assert_close(torch.as_tensor(seen["stats"]["traj"]["std"]), vae.latent_stats["traj_mu"]["std"])


def _compose(*overrides):
    from hydra.core.hydra_config import HydraConfig

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("train", overrides=list(overrides), return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


def test_sgtt_tiny_alone_trains_in_rest_coordinates_and_prep_is_refused(gen_data_root, tiny_vae_bundle):
    import hydra

    from amm_lightning.data.datamodule import MeshDataModule
    from amm_lightning.bundles import ConditioningMismatchError

    cfg = _compose(_experiment_override("sgtt_tiny"), f"paths.data_dir={gen_data_root}")
    dm = hydra.utils.instantiate(cfg.data, _convert_="object")
    assert dm.normalise == "rest"
    assert dm.train_stream(0).spec.normalise == "rest"
    module = _module(tiny_vae_bundle, text_encoder="minilm")
    prep = MeshDataModule(data_dir=str(gen_data_root / "demo"), stages=[{"name": "s", "frames": 16,
                          "train": "DM_4096v_16f_train"}], batch_size=2, num_workers=0)
    # the generator reads one phrasing of a clip per visit; the VAE's stream draws none
    assert dm.train_stream(0).spec.draw_captions and not prep.train_stream(0).spec.draw_captions

    class T:
        datamodule = prep
    module._trainer = T()
    with pytest.raises(ConditioningMismatchError, match="rest"):
        SGTTLitModuleHook = type(module).on_fit_start
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            SGTTLitModuleHook(module)


def test_demo_sgtt_data_mixes_one_and_two_chunk_batches(latent_root, tiny_vae_bundle):
    import hydra

    cfg = _compose(_experiment_override("sgtt_tiny"), "data=latents_demo", f"paths.data_dir={latent_root}",
                   f"model.vae_bundle={tiny_vae_bundle}", "data.batch_size=2")
    dm = hydra.utils.instantiate(cfg.data, _convert_="object")
    dm.setup("fit")
    chunks = set()
    stream = dm.train_stream(0)
    for i, batch in enumerate(stream):
        chunks.add(int(batch["num_chunks"][0]))
        if chunks == {1, 2} or i > 200:
            break
    assert chunks == {1, 2}, f"demo SGTT batches have chunk counts {chunks} only"
