"""SGTT training refuses unusable latent shards in one line, exit 2 (issue 23):
`amm-train: error: <folder>: <problem> (<what to run instead>)` for latents of another VAE bundle,
cached text states of another text encoder, a folder without manifest, a manifest naming
`pipe:` shards, and a `pipe:` shard spec."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

# at module level: a lazy "from conftest import" in a test picks whichever conftest module loaded last
from conftest import encode
from inprocess_train import run_main  # tests/ (on sys.path through tests/conftest.py)

TRAIN = "DM_4096v_16f_train"


def _amm_train(monkeypatch, run_dir: Path, data_root: Path, bundle: Path, *overrides: str) -> int:
    """amm-train's main() in this process on the cached demo latents; returns the exit status."""
    return run_main(monkeypatch, "+experiment=sgtt_tiny", "data=latents_demo", "debug=fast_dev_run", "logger=csv",
                    f"hydra.run.dir={run_dir}", f"paths.data_dir={data_root}", f"model.vae_bundle={bundle}",
                    "model.sample_steps=2", *overrides)


def _error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert err and not any("Traceback" in line for line in err), err[-20:]
    assert err[-1].startswith("amm-train: error: "), err[-5:]
    return err[-1]


@pytest.fixture
def latents(latent_root, tmp_path) -> Path:
    """A copy of the demo latents (<root>/latents/demo/...) this test may damage."""
    root = tmp_path / "data"
    shutil.copytree(latent_root / "latents" / "demo", root / "latents" / "demo")
    return root


def _edit_manifest(folder: Path, **changes) -> None:
    path = folder / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def test_latents_of_another_vae_bundle(monkeypatch, capsys, tiny_vae_bundle, latents, tmp_path):
    from safetensors.torch import load_file, save_file

    other = tmp_path / "vae_other"
    shutil.copytree(tiny_vae_bundle, other)
    sd = load_file(str(other / "model.safetensors"))
    sd["head.bias"] = sd["head.bias"] + 1e-3
    save_file(sd, str(other / "model.safetensors"))
    assert _amm_train(monkeypatch, tmp_path / "run", latents, other) == 2
    line = _error_line(capsys)
    folder = latents / "latents" / "demo" / TRAIN
    assert line.startswith(f"amm-train: error: {folder}: latents were encoded by VAE bundle"), line
    assert (f"(re-encode with this VAE bundle: python -m amm_lightning.encode_latents --bundle {other} "
            f"--data-dir ") in line and f"--shards {TRAIN} --out {folder.parent})" in line, line


def test_folder_without_manifest(monkeypatch, capsys, tiny_vae_bundle, latents, tmp_path):
    folder = latents / "latents" / "demo" / TRAIN
    (folder / "manifest.json").unlink()  # what a killed encode_latents of an older version left
    assert _amm_train(monkeypatch, tmp_path / "run", latents, tiny_vae_bundle) == 2
    line = _error_line(capsys)
    assert line.startswith(f"amm-train: error: {folder}: no manifest.json"), line
    assert f"(encode them: python -m amm_lightning.encode_latents --bundle {tiny_vae_bundle} " in line, line


@pytest.mark.parametrize("shard", ["pipe:cat /etc/hostname", "../elsewhere.tar"])
def test_manifest_naming_shards_outside_its_folder(monkeypatch, capsys, tiny_vae_bundle, latents, tmp_path, shard):
    folder = latents / "latents" / "demo" / TRAIN
    _edit_manifest(folder, shards=[shard])
    assert _amm_train(monkeypatch, tmp_path / "run", latents, tiny_vae_bundle) == 2
    line = _error_line(capsys)
    assert line.startswith(f"amm-train: error: {folder}: manifest.json names shard {shard!r}"), line
    assert "(re-encode: python -m amm_lightning.encode_latents" in line, line


def test_pipe_shard_spec(monkeypatch, capsys, tiny_vae_bundle, latents, tmp_path):
    spec = f"pipe:cat {latents}/latents/demo/{TRAIN}/{TRAIN}-latents-000000.tar"
    assert _amm_train(monkeypatch, tmp_path / "run", latents, tiny_vae_bundle,
                      f"data.stages=[{{name: 16f, frames: 16, train: '{spec}'}}]") == 2
    line = _error_line(capsys)
    assert line.startswith(f"amm-train: error: {spec}: a pipe: shard has no folder"), line


def test_cached_text_of_another_text_encoder(monkeypatch, capsys, tiny_vae_bundle, gen_data_root, tmp_path):
    root = tmp_path / "data"
    encode(tiny_vae_bundle, gen_data_root / "demo",  # every subset conf/data/latents_demo.yaml reads
           [TRAIN, "DM_4096v_16f_val", "DM_4096v_32f_train", "DM_4096v_32f_val"], root / "latents" / "demo",
           "--text-encoder", "minilm")
    folder = root / "latents" / "demo" / TRAIN
    cached = json.loads((folder / "manifest.json").read_text())["text_encoder"]
    _edit_manifest(folder, text_encoder={**cached, "weights_hash": "0" * 64})  # another minilm checkpoint
    assert _amm_train(monkeypatch, tmp_path / "run", root, tiny_vae_bundle) == 2
    line = _error_line(capsys)
    assert line.startswith(f"amm-train: error: {folder}: the latent shards cache text states of encoder "
                           "'minilm' (weights 000000000000...)"), line
    assert "(re-encode with this text encoder: python -m amm_lightning.encode_latents" in line
    assert line.endswith("--text-encoder minilm)"), line


def test_datamodule_text_encoder_check_names_the_folder(tmp_path):
    """check_latent_shards (SGTTDataModule text_encoder_id=...) refuses with the line training prints."""
    from amm_lightning.data.latent_shards import LatentShardError, check_latent_shards

    folder = tmp_path / TRAIN
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({
        "kind": "sgtt_latents", "latent_format_version": 1, "shards": [f"{TRAIN}-latents-000000.tar"],
        "vae_bundle_hash": "v" * 64, "text_encoder": {"name": "minilm", "weights_hash": "a" * 64},
        "source_shards": [f"/data/demo/{TRAIN}/{TRAIN}-000000.tar"]}))
    url = str(folder / f"{TRAIN}-latents-000000.tar")
    assert check_latent_shards([url], "v" * 64, {"name": "minilm", "weights_hash": "a" * 64})[0]["folder"] == str(folder)
    with pytest.raises(LatentShardError) as e:
        check_latent_shards([url], "v" * 64, {"name": "minilm", "weights_hash": "b" * 64}, "exports/vae")
    assert str(e.value) == (
        f"{folder}: the latent shards cache text states of encoder 'minilm' (weights aaaaaaaaaaaa...), the model "
        f"uses 'minilm' (weights bbbbbbbbbbbb...) (re-encode with this text encoder: python -m "
        f"amm_lightning.encode_latents --bundle exports/vae --data-dir /data/demo --shards {TRAIN} --out {tmp_path} "
        "--text-encoder minilm)")


def test_latents_without_token_positions_for_an_sgtt_that_needs_them(monkeypatch, capsys, tiny_vae_bundle,
                                                                     latents, tmp_path):
    folder = latents / "latents" / "demo" / TRAIN
    settings = json.loads((folder / "manifest.json").read_text())["encode_settings"]
    assert settings.pop("token_idx") is True  # what encode_latents writes now
    _edit_manifest(folder, encode_settings=settings)  # a folder written before token_idx.npy
    assert _amm_train(monkeypatch, tmp_path / "run", latents, tiny_vae_bundle, "model.net.token_pos_bands=2") == 2
    line = _error_line(capsys)
    assert line.startswith(f"amm-train: error: {folder}: latents without token positions"), line
    assert "model.net.token_pos_bands=2" in line and "(re-encode: python -m amm_lightning.encode_latents" in line
