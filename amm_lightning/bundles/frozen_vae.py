"""A VAE bundle loaded frozen, for SGTT training, latent encoding and sampling."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from amm_lightning.bundles.bundle import load_bundle
from amm_lightning.bundles.hashing import bundle_hash


@dataclass
class FrozenVAE:
    """A VAE bundle loaded for SGTT: the network (eval, no grad), its latent statistics as
    {name: {"mean": (D,), "std": (D,)}} float32 tensors, and the bundle hash."""

    net: nn.Module
    path: str
    hash: str
    config: dict
    latent_stats: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)


def _stats_tensors(raw: dict | None) -> dict[str, dict[str, torch.Tensor]]:
    out: dict[str, dict[str, torch.Tensor]] = {}
    for name, entry in (raw or {}).items():
        if isinstance(entry, dict) and "mean" in entry and "std" in entry:
            out[name] = {"mean": torch.tensor(entry["mean"], dtype=torch.float32),
                         "std": torch.tensor(entry["std"], dtype=torch.float32)}
    return out


def load_frozen_vae(bundle_dir: str | Path, device: str | torch.device = "cpu",
                    require_stats: bool = True) -> FrozenVAE:
    """Load a VAE bundle frozen: eval mode, requires_grad False, through load_bundle
    (registry-checked, no code execution; BundleError on anything refused).
    ``require_stats``: the bundle must hold latent_stats.json with "vertex" and "traj"."""
    bundle_dir = Path(bundle_dir)
    if not (bundle_dir / "config.json").is_file() or not (bundle_dir / "model.safetensors").is_file():
        raise FileNotFoundError(f"VAE bundle {bundle_dir}: needs config.json and model.safetensors "
                                "(python -m amm_lightning.export <ckpt> --out DIR)")
    b = load_bundle(bundle_dir)
    net, config, raw_stats = b.net, dict(b.config), b.latent_stats
    stats = _stats_tensors(raw_stats)
    if require_stats and not {"vertex", "traj"} <= set(stats):
        raise FileNotFoundError(f"VAE bundle {bundle_dir}: no latent_stats.json with 'vertex' and 'traj' "
                                "statistics (the LatentStatsCallback writes them at the end of VAE training; "
                                "export copies them)")
    for entry in stats.values():
        if not (torch.isfinite(entry["std"]).all() and (entry["std"] > 0).all()):
            raise ValueError(f"VAE bundle {bundle_dir}: latent_stats.json has a non-positive or "
                             "non-finite std")
    net = net.to(device).eval().requires_grad_(False)
    return FrozenVAE(net=net, path=str(bundle_dir), hash=bundle_hash(bundle_dir), config=config,
                     latent_stats=stats)
