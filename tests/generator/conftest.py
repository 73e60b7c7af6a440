"""Shared fixtures of the generator tests: small synthetic shards, a tiny DyMeshVAE-Flex
(conf/model/vae_tiny.yaml, untrained) exported to a bundle with latent statistics, and its
latent shards."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sampling_bundle import tiny_vae_kwargs  # tests/sampling_bundle.py (test_learning_check imports it from here)


def mesh_batches(data_dir: Path, subset: str, batch_size: int = 4, frames: int = 64, normalise: str = "rest"):
    """Mesh batches as the generator sees them (SGTTDataModule / encode_latents default:
    clips re-scaled by their rest pose)."""
    from amm_lightning.data.datamodule import DEFAULT_VERTEX_BUCKETS
    from amm_lightning.data.pipeline import MeshStream, StreamSpec
    from amm_lightning.data.sources import resolve_shards

    urls = resolve_shards(subset, str(data_dir))
    return MeshStream(StreamSpec(urls=urls, frames=frames, vertex_buckets=DEFAULT_VERTEX_BUCKETS,
                                 batch_size=batch_size, train=False, normalise=normalise))


def export_vae_bundle(net: torch.nn.Module, kwargs: dict, out: Path, batches) -> Path:
    """Write net as a bundle (format 2) with latent statistics measured on ``batches``."""
    from safetensors.torch import save_file

    from amm_lightning.bundles import write_bundle_config
    from amm_lightning.models.vae_batch import encode_mesh_batch
    from amm_lightning.modules.latent_stats import RunningStats, write_latent_stats

    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(out / "model.safetensors"))
    write_bundle_config(out, "DyMeshVAEFlex", kwargs, ema=False, global_step=0, source_checkpoint="")
    stats = {"vertex": RunningStats.empty(32), "traj": RunningStats.empty(32), "traj_mu": RunningStats.empty(32)}
    g = torch.Generator().manual_seed(0)
    net.eval()
    for batch in batches:
        lat = encode_mesh_batch(net, batch)
        m = lat["chunk_mask"][:, :, None] & lat["token_mask"][:, None, :]
        z = lat["mu"] + torch.exp(0.5 * lat["logvar"]) * torch.randn(lat["mu"].shape, generator=g)
        stats["vertex"].update(lat["shape_latent"][lat["token_mask"]])
        stats["traj"].update(z[m])
        stats["traj_mu"].update(lat["mu"][m])
    write_latent_stats(stats, out, {"note": "test fixture"})
    return out


@pytest.fixture(scope="session")
def gen_data_root(tmp_path_factory) -> Path:
    """data/demo-like synthetic shards: DM_4096v_{16,32}f_{train,val,test}."""
    from data_prep.pipeline import SourceSpec, prepare
    from data_prep.synthetic import clip_spec, source_name

    # small meshes (resolution <= 8: at most a few hundred vertices) keep the VAE passes cheap
    seed = 3
    small = [i for i in range(400) if clip_spec(seed, i)["res"] <= 8][:12]
    root = tmp_path_factory.mktemp("gen_data")
    summary = prepare([], root / "demo", sources=[SourceSpec(source_name(seed, i), synthetic=(seed, i)) for i in small],
                      windows=(16, 32), subset_max_vertices=(4096,))
    assert summary["subsets"].get("DM_4096v_16f_train", 0) > 0
    return root


@pytest.fixture(scope="session")
def tiny_vae_bundle(gen_data_root, tmp_path_factory) -> Path:
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

    torch.manual_seed(0)
    kwargs = tiny_vae_kwargs()
    net = DyMeshVAEFlex(**kwargs)
    with torch.no_grad():  # the head is zero-initialised: give the decoder some output
        net.head.weight.normal_(0.0, 0.02)
    out = tmp_path_factory.mktemp("bundles") / "vae_tiny"
    return export_vae_bundle(net, kwargs, out, mesh_batches(gen_data_root / "demo", "DM_4096v_16f_train"))


def encode(bundle: Path, data_dir: Path, subsets: list[str], out: Path, *extra: str) -> Path:
    from amm_lightning.encode_latents import main

    rc = main(["--bundle", str(bundle), "--data-dir", str(data_dir), "--shards", *subsets, "--out", str(out),
               "--batch-size", "4", "-q", *extra])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def latent_root(gen_data_root, tiny_vae_bundle, tmp_path_factory) -> Path:
    """<root>/latents/demo/DM_4096v_{16,32}f_{train,val} (what conf/data/latents_demo.yaml
    reads under paths.data_dir=<root>) and <root>/latents/DM_8192v_{16,32,64}f_{train,val,test}
    (the paper experiments' folder names, linked to small folders) with the tiny bundle."""
    root = tmp_path_factory.mktemp("latent_root")
    demo = root / "latents" / "demo"
    subsets = ["DM_4096v_16f_train", "DM_4096v_16f_val", "DM_4096v_32f_train", "DM_4096v_32f_val"]
    encode(tiny_vae_bundle, gen_data_root / "demo", subsets, demo)
    for f, src in ((16, "DM_4096v_16f_val"), (32, "DM_4096v_32f_val"), (64, "DM_4096v_32f_val")):
        for split in ("train", "val", "test"):
            (root / "latents" / f"DM_8192v_{f}f_{split}").symlink_to(demo / src, target_is_directory=True)
    return root


@pytest.fixture(scope="session")
def minilm():
    from amm_lightning.models.text_encoder import build_text_encoder

    return build_text_encoder("minilm")
