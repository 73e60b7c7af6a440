"""SGTT bundles: export completion (the VAE reference, the text encoder id, the SGTT's own
latent statistics) and loading with the hash-checked VAE. Split from sgtt_module.py, which
re-exports these names.

An SGTT bundle is a bundle (amm_lightning/bundle.py) whose config.json also holds
  "vae_bundle":   {"path": "vae" (a copy inside the bundle) or an absolute folder, "hash": ...}
  "text_encoder": {"name", "weights_hash", "config"} (the frozen encoder; never stored)
and whose latent_stats.json holds the SGTT's own statistics (bundles exported before they
existed have none: the VAE's are used, with a warning). Loading checks the VAE folder's hash
against the recorded one.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import torch
from torch import nn

from amm_lightning.encode_latents import FrozenVAE, load_frozen_vae

SGTT_VAE_FOLDER = "vae"
SGTT_STATS_NAME = "latent_stats.json"  # the SGTT's own statistics (older bundles: none)
_VAE_FILES = ("model.safetensors", "config.json", "latent_stats.json", "latent_stats.safetensors")


def complete_sgtt_bundle(bundle_dir: str | Path, conditioning: dict | None, copy_vae: bool = True,
                         latent_stats: dict | None = None) -> Path:
    """Add the VAE reference and text encoder id to an exported SGTT bundle (export.py calls
    this). ``copy_vae``: copy the VAE bundle into ``<bundle>/vae`` so the bundle is whole.
    ``latent_stats``: the SGTT's own statistics (checkpoint[STATS_CHECKPOINT_KEY]), written
    as the bundle's latent_stats.json: the ones sampling uses."""
    from amm_lightning.bundle import BundleError, read_bundle_config, write_bundle_config
    from amm_lightning.data.latent_shards import bundle_hash, bundle_hash_matches

    out = Path(bundle_dir)
    if not conditioning or not conditioning.get("vae_bundle_hash"):
        raise BundleError(f"{out}: the checkpoint records no VAE bundle (not an SGTTLitModule checkpoint?)")
    src = Path(conditioning["vae_bundle"])
    if not src.is_dir():
        raise BundleError(f"{out}: the VAE bundle the SGTT was trained on, {src}, is gone; "
                          "export needs it to make a usable bundle")
    if not bundle_hash_matches(src, conditioning["vae_bundle_hash"]):
        raise BundleError(f"{out}: VAE bundle {src} changed since the SGTT was trained on it (hash differs)")
    if latent_stats:
        from amm_lightning.modules.latent_stats import plain_to_tensors

        plain_to_tensors(latent_stats)  # refuse broken statistics before writing them
        doc = {**latent_stats, "meta": {"source": "sgtt", "latent_sample": conditioning.get("latent_sample"),
                                        "coordinates": "rest"}}
        tmp = out / f".{SGTT_STATS_NAME}.tmp"
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(out / SGTT_STATS_NAME)
    stats_file = out / SGTT_STATS_NAME
    if copy_vae:
        dst = out / SGTT_VAE_FOLDER
        dst.mkdir(parents=True, exist_ok=True)
        for name in _VAE_FILES:
            if (src / name).is_file():
                shutil.copyfile(src / name, dst / name)
        ref = SGTT_VAE_FOLDER
    else:
        ref = str(src.resolve())
    meta, name, kwargs = read_bundle_config(out)
    if name != "SGTT":
        raise BundleError(f"{out}: holds a {name}, not an SGTT")
    rest = {k: v for k, v in meta.items()
            if k not in ("format_version", "net", "vae_bundle", "text_encoder", "latent_sample")}
    if stats_file.is_file():  # config.json records the statistics' digest: loading checks it
        rest["latent_stats_sha256"] = file_sha256(stats_file)
    write_bundle_config(out, name, kwargs, **rest,
                        vae_bundle={"path": ref, "hash": bundle_hash(src)},  # a legacy record is upgraded
                        text_encoder=conditioning.get("text_encoder"),
                        latent_sample=conditioning.get("latent_sample", "posterior"))
    return out


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class SGTTBundle:
    """A loaded SGTT bundle: ``sgtt`` (eval), ``vae`` (FrozenVAE, hash-checked), the text
    encoder id, and ``text_encoder()`` to build that encoder (weights hash checked)."""

    def __init__(self, path: Path, sgtt: nn.Module, vae: FrozenVAE, text_id: dict | None, config: dict):
        self.path, self.sgtt, self.vae, self.text_id, self.config = path, sgtt, vae, text_id, config
        self._stats: dict | None = None

    @property
    def own_latent_stats(self) -> dict | None:
        """The SGTT's own statistics (<bundle>/latent_stats.json) as tensors; None in bundles
        exported before they existed."""
        from amm_lightning.bundle import BundleError, read_json
        from amm_lightning.modules.latent_stats import plain_to_tensors

        f = Path(self.path) / SGTT_STATS_NAME
        if not f.is_file():
            return None
        recorded = self.config.get("latent_stats_sha256")
        if recorded is not None and recorded != file_sha256(f):
            raise BundleError(f"{f}: not the one this SGTT was trained with (its sha256 differs from "
                              "config.json's latent_stats_sha256)")
        doc = read_json(f, "latent stats")
        try:
            stats = plain_to_tensors(doc if isinstance(doc, dict) else {})
        except ValueError as e:
            raise BundleError(f"{f}: {e}") from None
        if not {"vertex", "traj"} <= set(stats):
            raise BundleError(f"{f}: needs 'vertex' and 'traj' statistics")
        return stats

    @property
    def latent_stats(self) -> dict:
        """What animate(latent_stats=...) needs for this SGTT ("traj" = what it was trained on):
        its own statistics; for older bundles the VAE's, with a warning."""
        if self._stats is None:
            stats = self.own_latent_stats
            if stats is None:
                import warnings

                warnings.warn(f"{self.path}: SGTT bundle without its own latent statistics (exported before "
                              "they existed): using the VAE bundle's; re-export or retrain for the right scaling",
                              stacklevel=2)
                stats = self.vae.latent_stats
            from amm_lightning.modules.latent_stats import select_modelled

            self._stats = select_modelled(stats, self.config.get("latent_sample"))
        return self._stats

    def text_encoder(self, device: str | torch.device = "cpu"):
        from amm_lightning.bundle import BundleError
        from amm_lightning.models.text_encoder import build_text_encoder_from_config

        if not self.text_id:
            raise BundleError(f"{self.path}: the bundle names no text encoder")
        enc = build_text_encoder_from_config(self.text_id.get("config") or self.text_id["name"])
        if enc.weights_hash() != self.text_id.get("weights_hash"):
            raise BundleError(f"{self.path}: text encoder {enc.name!r} on this machine has other weights than "
                              "the ones the SGTT was trained with (weights hash differs)")
        return enc.to(device) if hasattr(enc, "to") else enc


def load_sgtt_bundle(bundle_dir: str | Path, device: str | torch.device = "cpu") -> SGTTBundle:
    """SGTT bundle folder -> SGTTBundle. BundleError (one line) for a missing or mismatched VAE."""
    from amm_lightning.bundle import BundleError, load_bundle
    from amm_lightning.data.latent_shards import bundle_hash_matches

    path = Path(bundle_dir)
    b = load_bundle(path)
    if b.net_class != "SGTT":
        raise BundleError(f"{path}: holds a {b.net_class}, not an SGTT bundle")
    ref = b.config.get("vae_bundle")
    if not (isinstance(ref, dict) and isinstance(ref.get("path"), str) and isinstance(ref.get("hash"), str)):
        raise BundleError(f"{path}/config.json: no 'vae_bundle' {{path, hash}} entry")
    vae_dir = Path(ref["path"]) if Path(ref["path"]).is_absolute() else path / ref["path"]
    if not vae_dir.is_dir():
        raise BundleError(f"{path}: its VAE bundle {vae_dir} is missing")
    if not bundle_hash_matches(vae_dir, ref["hash"]):
        raise BundleError(f"{path}: VAE bundle {vae_dir} is not the one this SGTT was trained with (hash differs)")
    vae = load_frozen_vae(vae_dir, device)
    return SGTTBundle(path, b.net.to(device).eval(), vae, b.config.get("text_encoder"), b.config)
