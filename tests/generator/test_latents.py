"""Cached latents: encode_latents output, the latent datamodule (bucketing, VAE check), and
the same flow loss from cached latents as from encoding the mesh batch on the fly."""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path

import pytest
import torch

from amm_lightning.data.latent_datamodule import SGTTDataModule, collate_latents
from amm_lightning.bundles import bundle_hash
from amm_lightning.data.latent_shards import LatentShardError, VAEMismatchError, decode_latent_sample
from amm_lightning.data.pipeline import SkipCounter, raw_samples
from amm_lightning.data.sources import resolve_shards
from conftest import encode, mesh_batches


def _latent_samples(folder: Path) -> dict:
    urls = resolve_shards(str(folder / "*.tar"))
    return {s.key: s for s in map(decode_latent_sample, raw_samples(urls, SkipCounter()))}


def _module(bundle: Path, net_kw: dict | None = None, **kw):
    from amm_lightning.models.sgtt import SGTT
    from amm_lightning.modules.sgtt_module import SGTTLitModule

    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", **(net_kw or {}))
    with torch.no_grad():  # a fresh SGTT predicts 0 everywhere: make the loss depend on its input
        net.final.linear.weight.normal_(0.0, 0.05)
        for blk in net.blocks:
            blk.mod_x[-1].weight.normal_(0.0, 0.02)
    return SGTTLitModule(net, functools.partial(torch.optim.AdamW, lr=1e-3), vae_bundle=str(bundle), **kw)


def test_manifest_records_the_bundle_and_batches_bucket(gen_data_root, tiny_vae_bundle, latent_root):
    folder = latent_root / "latents" / "demo" / "DM_4096v_16f_train"
    manifest = json.loads((folder / "manifest.json").read_text())
    raw = json.loads((gen_data_root / "demo" / "DM_4096v_16f_train" / "manifest.json").read_text())
    assert manifest["kind"] == "sgtt_latents"
    assert manifest["vae_bundle_hash"] == bundle_hash(tiny_vae_bundle)
    assert manifest["num_samples"] == raw["num_samples"] > 0
    assert manifest["text_encoder"] is None

    dm = SGTTDataModule(source="latents", data_dir=str(latent_root / "latents" / "demo"),
                        stages=[{"name": "16f", "frames": 16, "train": "DM_4096v_16f_train",
                                 "val": "DM_4096v_16f_train"}],
                        batch_size=3, token_buckets=[16, 64, 256, 1024], vae_bundle=str(tiny_vae_bundle),
                        num_workers=0, epoch_steps=4)
    dm.setup("fit")
    seen = 0
    for batch in dm.val_dataloader():
        B, C, n, D = batch["mu"].shape
        assert D == 32 and C == int(batch["num_chunks"][0]) and (batch["num_chunks"] == C).all()
        assert batch["token_mask"].sum(1).tolist() == batch["num_tokens"].tolist()
        # one token bucket per batch: every sample's count lies in the same bucket
        edges = [0, 16, 64, 256, 1024]
        buckets = {next(i for i, e in enumerate(edges) if k <= e) for k in batch["num_tokens"].tolist()}
        assert len(buckets) == 1
        assert (batch["mu"].transpose(1, 2)[~batch["token_mask"]] == 0).all()  # padding is zero
        assert len(batch["rest_vertices"]) == B and batch["rest_vertices"][0].shape[1] == 3
        seen += B
    assert seen == manifest["num_samples"]  # evaluation reads every sample once
    assert len(list(dm.train_dataloader())) == 4  # epoch_steps batches per training epoch


def test_other_vae_bundle_is_refused(gen_data_root, tiny_vae_bundle, latent_root, tmp_path):
    from safetensors.torch import load_file, save_file

    other = tmp_path / "vae_other"
    shutil.copytree(tiny_vae_bundle, other)
    sd = load_file(str(other / "model.safetensors"))
    sd["head.bias"] = sd["head.bias"] + 1e-3
    save_file(sd, str(other / "model.safetensors"))
    stages = [{"name": "16f", "frames": 16, "train": "DM_4096v_16f_train", "val": "DM_4096v_16f_val"}]
    dm = SGTTDataModule(source="latents", data_dir=str(latent_root / "latents" / "demo"), stages=stages,
                        batch_size=2, vae_bundle=str(other), num_workers=0)
    with pytest.raises(VAEMismatchError, match="encoded by VAE bundle .*re-encode with this VAE bundle: "
                                               "python -m amm_lightning.encode_latents --bundle"):
        dm.setup("fit")
    # the bundle they were made with passes
    SGTTDataModule(source="latents", data_dir=str(latent_root / "latents" / "demo"), stages=stages,
                   batch_size=2, vae_bundle=str(tiny_vae_bundle), num_workers=0).setup("fit")
    # raw mesh shards are not latent shards
    raw = SGTTDataModule(source="latents", data_dir=str(gen_data_root / "demo"), stages=stages, batch_size=2,
                         vae_bundle=str(tiny_vae_bundle), num_workers=0)
    with pytest.raises(LatentShardError, match="not a latent manifest"):
        raw.setup("fit")


def test_cached_and_on_the_fly_give_the_same_loss(gen_data_root, tiny_vae_bundle, latent_root, tmp_path):
    batch = next(iter(mesh_batches(gen_data_root / "demo", "DM_4096v_16f_val", batch_size=4)))
    cached = _latent_samples(latent_root / "latents" / "demo" / "DM_4096v_16f_val")
    lat_batch = collate_latents([cached[k] for k in batch["keys"]])
    module = _module(tiny_vae_bundle)

    def loss(b, seed):
        return module.flow_losses(b, generator=torch.Generator().manual_seed(seed))["loss"]

    with torch.no_grad():
        on_the_fly, from_cache = loss(batch, 7), loss(lat_batch, 7)
        other_seed = loss(lat_batch, 8)
    print(f"\non-the-fly {on_the_fly.item():.6f}  cached {from_cache.item():.6f}  (seed 8: {other_seed.item():.6f})")
    torch.testing.assert_close(from_cache, on_the_fly, rtol=1e-4, atol=1e-5)
    assert abs(other_seed.item() - from_cache.item()) > 1e-3  # the comparison can fail

    # cached text states (float16 in the shard) give the same loss up to their rounding
    out = encode(tiny_vae_bundle, gen_data_root / "demo", ["DM_4096v_16f_val"], tmp_path / "with_text",
                 "--text-encoder", "minilm")
    manifest = json.loads((out / "DM_4096v_16f_val" / "manifest.json").read_text())
    assert manifest["text_encoder"]["name"] == "minilm"
    with_text = _latent_samples(out / "DM_4096v_16f_val")
    text_batch = collate_latents([with_text[k] for k in batch["keys"]])
    assert "text" in text_batch and text_batch["text_mask"].any(1).all()
    with torch.no_grad():
        torch.testing.assert_close(loss(text_batch, 7), on_the_fly, rtol=1e-2, atol=1e-4)


def test_cached_token_positions_are_the_fps_vertices(gen_data_root, tiny_vae_bundle, latent_root):
    """token_idx.npy: each token's FPS vertex. The cached batch's token_pos (rest[token_idx]) equals
    the on-the-fly encoding's, an SGTT with token_pos_bands gets the same loss from both, and a
    latent without token_idx (encoded before it was stored) is refused with the re-encode hint."""
    import dataclasses

    from amm_lightning.models.vae_batch import encode_mesh_batch

    batch = next(iter(mesh_batches(gen_data_root / "demo", "DM_4096v_16f_val", batch_size=4)))
    cached = _latent_samples(latent_root / "latents" / "demo" / "DM_4096v_16f_val")
    lat_batch = collate_latents([cached[k] for k in batch["keys"]])
    module = _module(tiny_vae_bundle, net_kw={"token_pos_bands": 2})
    with torch.no_grad():
        fly = encode_mesh_batch(module.vae.net, batch)
        n = lat_batch["token_pos"].shape[1]
        torch.testing.assert_close(lat_batch["token_pos"], fly["token_pos"][:, :n], rtol=0, atol=1e-6)
        for b in range(len(batch["keys"])):  # positions of real vertices, distinct per token
            k, nv = int(fly["token_mask"][b].sum()), int(batch["num_vertices"][b])
            idx = fly["token_idx"][b, :k]
            assert idx.max() < nv and idx.unique().numel() == k
        assert lat_batch["token_pos"].abs().max() > 0.1

        def loss(b):
            return module.flow_losses(b, generator=torch.Generator().manual_seed(7))["loss"]

        torch.testing.assert_close(loss(lat_batch), loss(batch), rtol=1e-4, atol=1e-5)
        old = collate_latents([dataclasses.replace(cached[k], token_idx=None) for k in batch["keys"]])
        assert "token_pos" not in old
        with pytest.raises(ValueError, match="re-encode"):
            loss(old)

    from amm_lightning.data.latent_shards import encode_latent_sample

    s = next(iter(cached.values()))
    raw = encode_latent_sample(s.key, s.shape_latent, s.mu, s.logvar, s.rest, s.faces, s.meta, s.text, s.token_idx)
    assert (decode_latent_sample(raw).token_idx == s.token_idx).all()  # round trip
    for bad in (s.token_idx[:-1], s.token_idx * 0 + s.rest.shape[0], s.token_idx * 0 - 1):
        with pytest.raises(LatentShardError, match="token_idx"):
            encode_latent_sample(s.key, s.shape_latent, s.mu, s.logvar, s.rest, s.faces, s.meta, s.text, bad)


def test_latents_are_of_rest_normalised_clips(latent_root, gen_data_root):
    """encode_latents re-scales each clip by its rest pose (as animate() normalises the mesh
    it is given): the stored rest pose spans [-0.5, 0.5] about its centroid, the manifest
    says so, and (center, scale) map it back onto the shard's original coordinates."""
    folder = latent_root / "latents" / "demo" / "DM_4096v_16f_val"
    assert json.loads((folder / "manifest.json").read_text())["normalise"] == "rest"
    prep = {}
    for batch in mesh_batches(gen_data_root / "demo", "DM_4096v_16f_val", batch_size=4, normalise="prep"):
        for b, key in enumerate(batch["keys"]):
            n = int(batch["num_vertices"][b])
            prep[key] = batch["vertices"][b, 0, :n].double() * batch["scale"][b].double() + batch["center"][b].double()
    samples = _latent_samples(folder)
    assert samples and set(samples) <= set(prep)
    for key, s in samples.items():
        rest = torch.from_numpy(s.rest).double()
        assert rest.mean(0).abs().max() < 1e-5 and abs(rest.abs().max().item() - 0.5) < 1e-5
        orig = rest * float(s.meta["scale"]) + torch.tensor(s.meta["center"], dtype=torch.float64)
        assert (orig - prep[key]).abs().max() <= 1e-5 * max(1.0, prep[key].abs().max().item())


def test_module_refuses_guidance_its_bundle_could_not_load(tiny_vae_bundle):
    """model.sample_guidance / sample_guidance_max_t are checked by the reader of the exported
    record (sampling.sampling_defaults), so a run never exports a bundle that cannot be sampled."""
    assert _module(tiny_vae_bundle, sample_guidance=5.0, sample_guidance_max_t=0.8, sample_rigidity=10.0).sampling == {
        "guidance": 5.0, "guidance_max_t": 0.8, "rigidity": 10.0}
    for bad, msg in (({"sample_guidance_max_t": 1.5}, "sampling.guidance_max_t 1.5: must be between 0 and 1"),
                     ({"sample_rigidity": -1.0}, "sampling.rigidity -1: must be between 0 and 10000"),
                     ({"sample_guidance": float("nan")}, "sampling.guidance nan: must be a finite number")):
        with pytest.raises(ValueError, match=msg):
            _module(tiny_vae_bundle, **bad)


def test_text_noise_is_training_only_and_leaves_padding(gen_data_root, tiny_vae_bundle, latent_root):
    """model.text_noise: the caption's real token states get noise of the given multiple of
    their RMS in training; validation (eval mode) and the padding see none; 0 is the paper."""
    from amm_lightning.modules.sgtt_module import noisy_text

    g = torch.Generator().manual_seed(0)
    text = torch.randn(2, 5, 384, generator=g) * 3.0
    mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    out = noisy_text(text, mask, 0.5, torch.Generator().manual_seed(1))
    torch.testing.assert_close(out[1, 3:], text[1, 3:])  # padding untouched
    rel = ((out - text)[mask].norm(dim=-1) / text[mask].norm(dim=-1))
    assert 0.45 < float(rel.mean()) < 0.55, rel  # 0.5 x the token's RMS, per channel

    cached = _latent_samples(latent_root / "latents" / "demo" / "DM_4096v_16f_val")
    batch = collate_latents(list(cached.values())[:4])
    plain, noisy = _module(tiny_vae_bundle), _module(tiny_vae_bundle, text_noise=1.0)

    def loss(m, train):
        m.train(train)
        with torch.no_grad():
            return m.flow_losses(batch, generator=torch.Generator().manual_seed(3), dropout=0.0)["loss"]

    torch.testing.assert_close(loss(noisy, False), loss(plain, False))  # validation: no noise
    assert abs(float(loss(noisy, True)) - float(loss(plain, True))) > 1e-5  # training: noise
    with pytest.raises(ValueError, match="text_noise"):
        _module(tiny_vae_bundle, text_noise=-1.0)
