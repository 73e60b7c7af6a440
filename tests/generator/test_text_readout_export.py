"""The text read-out end to end (issue 18): training with model.text_readout_ridge collects the captions it
trains on, the checkpoint keeps them (a resumed run too), and export writes a bundle whose pooled head is
the ridge read-out of the trained MLP over them; --raw-text-head keeps the MLP; a broken record is refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from test_latents import _module
from test_sgtt_stats import _latent_batches


def _config(tmp: Path, net) -> None:
    (tmp / "config_resolved.yaml").write_text(
        "model:\n  net:\n    _target_: amm_lightning.models.sgtt.SGTT\n"
        + "".join(f"    {k}: {v}\n" for k, v in net.config().items()))


@pytest.fixture(scope="module")
def trained(latent_root, tiny_vae_bundle, tmp_path_factory):
    from lightning.pytorch import Trainer

    tmp = tmp_path_factory.mktemp("readout")
    dm, batches = _latent_batches(latent_root, "DM_4096v_16f_train", tiny_vae_bundle)
    module = _module(tiny_vae_bundle, net_kw={"text_pooled": True}, text_encoder="minilm", ema_decay=None,
                     sample_every_n_val=0, text_readout_ridge=0.1)
    trainer = Trainer(max_steps=3, accelerator="cpu", logger=False, enable_progress_bar=False,
                      enable_model_summary=False, limit_val_batches=0, default_root_dir=tmp)
    trainer.fit(module, datamodule=dm)
    ckpt = tmp / "last.ckpt"
    trainer.save_checkpoint(ckpt)
    _config(tmp, module.net)
    return module, ckpt


def test_training_collects_the_captions_it_trains_on(trained, minilm):
    module, ckpt = trained
    bank = module.caption_bank
    assert len(bank) >= 2
    record = torch.load(ckpt, weights_only=True)["sgtt_text_readout"]
    assert record["ridge"] == 0.1 and len(record["captions"]) == len(bank)
    # each row is the net's own pooled state of that caption (the MLP's input in training)
    net = module.net
    states = minilm(record["captions"][:3])
    tok = states.tokens.float()
    want = net.pool_text(tok, net.text_norm(tok), states.mask.bool())
    torch.testing.assert_close(record["pooled"][:3], want, rtol=1e-4, atol=1e-4)
    # a resumed run keeps them
    again = _module(Path(module.vae_bundle), net_kw={"text_pooled": True}, text_encoder="minilm",
                    text_readout_ridge=0.1)
    again.on_load_checkpoint(torch.load(ckpt, weights_only=True))
    torch.testing.assert_close(again.caption_bank.pooled(), bank.pooled())


def test_export_writes_the_ridge_read_out(trained, tmp_path):
    from amm_lightning.bundles import export_bundle, load_sgtt_bundle
    from amm_lightning.models.text_readout import ridge_readout

    module, ckpt = trained
    out = load_sgtt_bundle(export_bundle(ckpt, tmp_path / "bundle"))
    assert out.config["net"]["kwargs"]["pool_head"] == "linear"
    info = out.config["text_readout"]
    assert info["ridge"] == 0.1 and info["captions"] == len(module.caption_bank) and info["r2"] <= 1.0
    pooled = module.caption_bank.pooled()
    want, _ = ridge_readout(module.net.pool_embed, pooled, 0.1)  # the trained MLP, fitted independently
    probe = torch.randn(5, pooled.shape[1])
    with torch.no_grad():
        torch.testing.assert_close(out.sgtt.pool_embed(probe), want(probe), rtol=1e-4, atol=1e-5)
    # the rest of the network is the trained one
    sd = out.sgtt.state_dict()
    for k, v in module.net.state_dict().items():
        if not k.startswith("pool_embed."):
            torch.testing.assert_close(sd[k], v)
    raw = load_sgtt_bundle(export_bundle(ckpt, tmp_path / "raw", text_readout=False))
    assert raw.config["net"]["kwargs"]["pool_head"] == "mlp" and "text_readout" not in raw.config
    assert isinstance(raw.sgtt.pool_embed, torch.nn.Sequential)


def test_export_writes_the_read_outs_calibration(trained, tmp_path):
    """The bundle's pool_center / pool_radius are the read-out's mean output over the training captions and
    their mean distance from it; --no-text-calibration leaves them out; sampling flags the prompts' rows."""
    from amm_lightning.bundles import export_bundle, load_sgtt_bundle
    from amm_lightning.models.text_readout import ridge_readout

    module, ckpt = trained
    out = load_sgtt_bundle(export_bundle(ckpt, tmp_path / "bundle"))
    pooled = module.caption_bank.pooled()
    want, _ = ridge_readout(module.net.pool_embed, pooled, 0.1)
    with torch.no_grad():
        e = want(pooled).double()
    radius = float((e - e.mean(0)).norm(dim=-1).mean())
    assert out.config["net"]["kwargs"]["pool_calibration"] is True
    assert out.config["text_readout"]["calibration"]["radius"] == pytest.approx(radius, rel=1e-4)
    torch.testing.assert_close(out.sgtt.pool_center.double(), e.mean(0), rtol=1e-4, atol=1e-5)
    assert float(out.sgtt.pool_radius) == pytest.approx(radius, rel=1e-4)

    from amm_lightning.export import main

    assert main([str(ckpt), "--out", str(tmp_path / "plain"), "--no-text-calibration"]) == 0
    plain = load_sgtt_bundle(tmp_path / "plain")
    assert plain.config["net"]["kwargs"]["pool_calibration"] is False and not hasattr(plain.sgtt, "pool_center")
    assert "calibration" not in plain.config["text_readout"]
    torch.testing.assert_close(plain.sgtt.pool_embed.weight, out.sgtt.pool_embed.weight)


def test_sampling_calibrates_the_prompts_of_a_calibrated_bundle(trained, tmp_path):
    from amm_lightning.animate import animate
    from amm_lightning.bundles import export_bundle, load_sgtt_bundle

    _, ckpt = trained
    b = load_sgtt_bundle(export_bundle(ckpt, tmp_path / "bundle"))
    seen = []
    forward = b.sgtt.forward

    def spy(*a, calibrate_text=None, **kw):
        seen.append(None if calibrate_text is None else calibrate_text.tolist())
        return forward(*a, calibrate_text=calibrate_text, **kw)

    b.sgtt.forward = spy
    v = torch.rand(60, 3)
    faces = torch.tensor([[i, (i + 1) % 60, (i + 2) % 60] for i in range(0, 58, 2)])
    out = animate(b.vae.net, b.sgtt, b.text_encoder(), v, faces, ["a ball jumps up and down"], 16,
                  latent_stats=b.latent_stats, steps=2, guidance=3.0, guidance_max_t=1.0)
    assert torch.isfinite(out).all() and seen and all(s == [True, False] for s in seen)
    seen.clear()  # text_calibration=False: the same bundle sampled without it
    animate(b.vae.net, b.sgtt, b.text_encoder(), v, faces, ["a ball jumps up and down"], 16,
            latent_stats=b.latent_stats, steps=1, guidance=3.0, guidance_max_t=1.0, text_calibration=False)
    assert seen == [None]
    plain = load_sgtt_bundle(export_bundle(ckpt, tmp_path / "plain", text_calibration=False))
    with pytest.raises(ValueError, match="text_calibration=True needs"):
        animate(plain.vae.net, plain.sgtt, plain.text_encoder(), v, faces, ["a ball"], 16,
                latent_stats=plain.latent_stats, steps=1, text_calibration=True)


def test_the_benchmark_says_whether_it_calibrated(trained, tmp_path, capsys):
    import json
    import warnings

    from amm_lightning import benchmark as bm
    from amm_lightning.bundles import export_bundle

    _, ckpt = trained
    bundle = export_bundle(ckpt, tmp_path / "bundle")
    for flags, want in (([], True), (["--no-text-calibration"], False)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = bm.main(["--bundle", str(bundle), "--no-static", "--meshes", "sphere10", "--frames", "16",
                          "--steps", "1", "--no-sheets", "--out", str(tmp_path / "b"), *flags])
        out = capsys.readouterr().out
        assert rc == 0 and ("text calibrated" in out) == want
        assert json.loads((tmp_path / "b" / "benchmark.json").read_text())["text_calibration"] is want


def test_a_broken_record_is_refused_naming_the_checkpoint(trained, tmp_path):
    from amm_lightning.bundles import BundleError, export_bundle

    _, ckpt = trained
    checkpoint = torch.load(ckpt, weights_only=True)
    checkpoint["sgtt_text_readout"]["pooled"][0, 0] = float("nan")
    bad = tmp_path / "bad.ckpt"
    torch.save(checkpoint, bad)
    (tmp_path / "config_resolved.yaml").write_text((ckpt.parent / "config_resolved.yaml").read_text())
    with pytest.raises(BundleError, match="NaN") as e:
        export_bundle(bad, tmp_path / "bundle")
    assert "bad.ckpt" in str(e.value)


def test_the_read_out_needs_the_pooled_path(tiny_vae_bundle):
    with pytest.raises(ValueError, match="text_pooled"):
        _module(tiny_vae_bundle, text_encoder="minilm", text_readout_ridge=0.1)
    with pytest.raises(ValueError, match="text_readout_ridge"):
        _module(tiny_vae_bundle, net_kw={"text_pooled": True}, text_encoder="minilm", text_readout_ridge=-1)


def test_amm_export_raw_text_head_keeps_the_mlp(trained, tmp_path):
    from amm_lightning.bundles import load_sgtt_bundle
    from amm_lightning.export import main

    _, ckpt = trained
    assert main([str(ckpt), "--out", str(tmp_path / "raw"), "--raw-text-head"]) == 0
    assert load_sgtt_bundle(tmp_path / "raw").config["net"]["kwargs"]["pool_head"] == "mlp"
    assert main([str(ckpt), "--out", str(tmp_path / "read")]) == 0
    assert load_sgtt_bundle(tmp_path / "read").config["net"]["kwargs"]["pool_head"] == "linear"


def test_a_broken_calibration_is_refused_naming_the_bundle(trained, tmp_path):
    from safetensors.torch import load_file, save_file

    from amm_lightning.bundles import BundleError, export_bundle, load_sgtt_bundle

    _, ckpt = trained
    out = export_bundle(ckpt, tmp_path / "bundle")
    weights = load_file(str(out / "model.safetensors"))
    for bad in (float("nan"), -1.0):
        weights["pool_radius"] = torch.tensor(bad, dtype=weights["pool_radius"].dtype)
        save_file(weights, str(out / "model.safetensors"))
        with pytest.raises(BundleError, match="text calibration is broken") as e:
            load_sgtt_bundle(out)
        assert "model.safetensors" in str(e.value)
