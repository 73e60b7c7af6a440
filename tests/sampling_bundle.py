"""A tiny SGTT sampling bundle (untrained tiny VAE + tiny SGTT, packaged MiniLM) for the
sampling tests; conftest.py builds it once per session (fixture ``tiny_sampling_bundle``)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from omegaconf import OmegaConf
from safetensors.torch import save_file

REPO = Path(__file__).resolve().parents[1]


def tiny_vae_kwargs() -> dict:
    base = OmegaConf.load(REPO / "conf/model/vae.yaml").net
    tiny = OmegaConf.load(REPO / "conf/model/vae_tiny.yaml").net
    kwargs = OmegaConf.to_container(OmegaConf.merge(base, tiny), resolve=True)
    kwargs.pop("_target_")
    return kwargs


def write_net(out: Path, name: str, net: torch.nn.Module, kwargs: dict, **meta) -> Path:
    from amm_lightning.bundles import write_bundle_config

    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(out / "model.safetensors"))
    write_bundle_config(out, name, kwargs, ema=False, global_step=0, source_checkpoint="", **meta)
    return out


def build_sampling_bundle(root: Path) -> Path:
    """root/sgtt (holding vae/), made the way amm-export makes one; returns the SGTT folder."""
    from amm_lightning.bundles import bundle_hash
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS
    from amm_lightning.bundles import build_text_encoder_from_config, complete_sgtt_bundle, text_encoder_id

    torch.manual_seed(0)
    kwargs = tiny_vae_kwargs()
    vae = DyMeshVAEFlex(**kwargs)
    with torch.no_grad():  # zero-initialised head: give the decoder some motion
        vae.head.weight.normal_(0.0, 0.02)
    stats = {k: {"mean": [0.0] * 32, "std": [1.0] * 32} for k in ("vertex", "traj")}
    vae_src = write_net(root / "vae_src", "DyMeshVAEFlex", vae, kwargs)
    (vae_src / "latent_stats.json").write_text(json.dumps(stats))
    sgtt_kwargs = dict(SGTT_PRESETS["tiny"])
    sgtt = SGTT(**sgtt_kwargs)
    with torch.no_grad():  # a fresh SGTT outputs 0 (zero-init head): make it move
        sgtt.final.linear.weight.normal_(0.0, 0.02)
    sgtt_dir = write_net(root / "sgtt", "SGTT", sgtt, sgtt_kwargs)
    encoder = build_text_encoder_from_config("minilm")
    complete_sgtt_bundle(sgtt_dir, {"vae_bundle": str(vae_src), "vae_bundle_hash": bundle_hash(vae_src),
                                    "text_encoder": text_encoder_id(encoder)},
                         latent_stats=stats)  # the SGTT's own statistics, as an export writes them
    return sgtt_dir
