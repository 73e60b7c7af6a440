"""SGTT bundles: export completion (the VAE reference, the text encoder id, the SGTT's own
latent statistics) and loading with the hash-checked VAE.

An SGTT bundle is a bundle (bundles/bundle.py) whose config.json also holds
  "vae_bundle":   {"path": "vae" (a copy inside the bundle) or an absolute folder, "hash": ...}
  "text_encoder": {"name", "weights_hash", "config"} (the frozen encoder; never stored)
and whose latent_stats.json holds the SGTT's own statistics (bundles exported before they
existed have none: the VAE's are used, with a warning). Loading checks the VAE folder's hash
against the recorded one (bundles/pairing.py).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import torch
from torch import nn

from amm_lightning.bundles.bundle import load_bundle, read_bundle_config, write_bundle_config
from amm_lightning.bundles.errors import BundleError
from amm_lightning.bundles.frozen_vae import FrozenVAE, load_frozen_vae
from amm_lightning.bundles.hashing import bundle_hash
from amm_lightning.bundles.jsonio import read_json
from amm_lightning.bundles.layout import BUNDLE_FILES, CONFIG_NAME, LATENT_STATS_NAME, WEIGHTS_NAME
from amm_lightning.bundles.pairing import check_latent_dims, check_vae_pair
from amm_lightning.models.text_encoder import build_text_encoder_from_config
from amm_lightning.modules.latent_stats import plain_to_tensors, select_modelled

SGTT_VAE_FOLDER = "vae"
SGTT_STATS_NAME = LATENT_STATS_NAME  # the SGTT's own statistics (older bundles: none)


def complete_sgtt_bundle(bundle_dir: str | Path, conditioning: dict | None, copy_vae: bool = True,
                         latent_stats: dict | None = None) -> Path:
    """Add the VAE reference and text encoder id to an exported SGTT bundle (export calls
    this). ``copy_vae``: copy the VAE bundle into ``<bundle>/vae`` so the bundle is whole.
    ``latent_stats``: the SGTT's own statistics (checkpoint[STATS_CHECKPOINT_KEY]), written
    as the bundle's latent_stats.json: the ones sampling uses."""
    out = Path(bundle_dir)
    if not conditioning or not conditioning.get("vae_bundle_hash"):
        raise BundleError(f"{out}: the checkpoint records no VAE bundle (not an SGTTLitModule checkpoint?)")
    src = Path(conditioning["vae_bundle"])
    if not src.is_dir():
        raise BundleError(f"{out}: the VAE bundle the SGTT was trained on, {src}, is gone; "
                          "export needs it to make a usable bundle")
    check_vae_pair(src, conditioning["vae_bundle_hash"],
                   f"{out}: VAE bundle {src} changed since the SGTT was trained on it (hash differs)")
    if latent_stats:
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
        for name in BUNDLE_FILES:
            if (src / name).is_file():
                shutil.copyfile(src / name, dst / name)
        ref = SGTT_VAE_FOLDER
    else:
        ref = str(src.resolve())
    meta, name, kwargs = read_bundle_config(out)
    if name != "SGTT":
        raise BundleError(f"{out}: holds a {name}, not an SGTT")
    rest = {k: v for k, v in meta.items()
            if k not in ("format_version", "net", "vae_bundle", "text_encoder", "latent_sample", "sampling")}
    if stats_file.is_file():  # config.json records the statistics' digest: loading checks it
        rest["latent_stats_sha256"] = file_sha256(stats_file)
    write_bundle_config(out, name, kwargs, **rest,
                        vae_bundle={"path": ref, "hash": bundle_hash(src)},  # a legacy record is upgraded
                        text_encoder=conditioning.get("text_encoder"),
                        latent_sample=conditioning.get("latent_sample", "posterior"),
                        **({"sampling": conditioning["sampling"]} if conditioning.get("sampling") else {}))
    return out


def read_out_pooled_text(kwargs: dict, state_dict: dict, record, where: str,
                         calibrate: bool = True) -> tuple[dict, dict, dict]:
    """Export's step for an SGTT checkpoint that holds a text read-out record (``model.text_readout_ridge``):
    the network built from (kwargs, state_dict), its pooled MLP replaced by the ridge read-out over the
    record's training captions (models/text_readout.py) and, with ``calibrate``, the read-out's calibration
    over them -> (kwargs, state dict, the bundle's record of it)."""
    from amm_lightning.bundles.registry import build_network
    from amm_lightning.models.text_readout import MAX_POOL_GAIN, linearise_pooled_text, set_pool_calibration
    from amm_lightning.modules.caption_bank import read_record

    try:
        ridge, captions, pooled = read_record(record, where)
    except ValueError as e:
        raise BundleError(str(e)) from None
    if len(captions) < 2:
        raise BundleError(f"{where}: the text read-out needs at least 2 training captions, the checkpoint "
                          f"holds {len(captions)} (train longer, or export with --raw-text-head)")
    net = build_network("SGTT", kwargs, where)
    try:
        net.load_state_dict(state_dict)
        r2 = linearise_pooled_text(net, pooled, ridge)
        radius = set_pool_calibration(net, pooled) if calibrate else None
    except (RuntimeError, ValueError) as e:
        raise BundleError(f"{where}: cannot read out the pooled text: {e}") from None
    sd = {k: v.detach().contiguous() for k, v in net.state_dict().items()}
    meta = {"ridge": ridge, "captions": len(captions), "r2": round(r2, 6)}
    if calibrate:
        meta["calibration"] = {"radius": round(radius, 6), "max_gain": MAX_POOL_GAIN}
    return {**kwargs, "pool_head": "linear", "pool_calibration": bool(calibrate)}, sd, meta


def check_pool_calibration(net: nn.Module, where) -> None:
    """A calibrated read-out's buffers must be finite, the radius >= 0 (else every prompt's text turns NaN)."""
    if not getattr(getattr(net, "cfg", None), "pool_calibration", False):
        return
    center, radius = net.pool_center, net.pool_radius
    if not (torch.isfinite(center).all() and torch.isfinite(radius).all() and float(radius) >= 0):
        raise BundleError(f"{where}: the text calibration is broken (pool_center / pool_radius must be finite, "
                          f"the radius >= 0; radius {float(radius)}); re-export it with amm-export "
                          "(--no-text-calibration: none)")


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class SGTTBundle:
    """A loaded SGTT bundle: ``sgtt`` (eval), ``vae`` (FrozenVAE, hash-checked) and the folder
    it came from (``vae_dir``), the text encoder id, and ``text_encoder()`` to build that
    encoder (weights hash checked)."""

    def __init__(self, path: Path, sgtt: nn.Module, vae: FrozenVAE, text_id: dict | None, config: dict,
                 vae_dir: Path | None = None):
        self.path, self.sgtt, self.vae, self.text_id, self.config = path, sgtt, vae, text_id, config
        self.vae_dir = Path(vae.path) if vae_dir is None else Path(vae_dir)
        self._stats: dict | None = None

    @property
    def own_latent_stats(self) -> dict | None:
        """The SGTT's own statistics (<bundle>/latent_stats.json) as tensors; None in bundles
        exported before they existed."""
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
    def latent_stats_file(self) -> Path:
        """Where ``latent_stats`` comes from: the bundle's own file, else the VAE's."""
        own = Path(self.path) / SGTT_STATS_NAME
        return own if own.is_file() else self.vae_dir / LATENT_STATS_NAME

    @property
    def latent_stats(self) -> dict:
        """What animate(latent_stats=...) needs for this SGTT ("traj" = what it was trained on):
        its own statistics; for older bundles the VAE's, with a warning."""
        if self._stats is None:
            stats = self.own_latent_stats
            if stats is None:
                warnings.warn(f"{self.path}: SGTT bundle without its own latent statistics (exported before "
                              "they existed): using the VAE bundle's; re-export or retrain for the right scaling",
                              stacklevel=2)
                stats = self.vae.latent_stats
            self._stats = select_modelled(stats, self.config.get("latent_sample"))
        return self._stats

    @property
    def sampling(self) -> dict[str, float]:
        """Default guidance of this SGTT ({"guidance", "guidance_max_t"}): the training config's,
        recorded at export; the paper's (3.0 at every step) for bundles without the record."""
        from amm_lightning.sampling import SampleError, sampling_defaults

        try:
            return sampling_defaults(self.config.get("sampling"), f"{Path(self.path) / 'config.json'}")
        except SampleError as e:
            raise BundleError(str(e)) from None

    def text_encoder(self, device: str | torch.device = "cpu"):
        if not self.text_id:
            raise BundleError(f"{self.path}: the bundle names no text encoder")
        enc = build_text_encoder_from_config(self.text_id.get("config") or self.text_id["name"])
        if enc.weights_hash() != self.text_id.get("weights_hash"):
            raise BundleError(f"{self.path}: text encoder {enc.name!r} on this machine has other weights than "
                              "the ones the SGTT was trained with (weights hash differs)")
        return enc.to(device) if hasattr(enc, "to") else enc


def paired_vae_dir(path: Path, config: dict, vae_bundle: str | Path | None = None) -> Path:
    """The VAE folder of SGTT bundle ``path`` (config.json read as ``config``): the recorded
    one, or ``vae_bundle`` in its place; either way hash-checked against the record."""
    ref = config.get("vae_bundle")
    if vae_bundle is not None:
        vae_dir = Path(vae_bundle)
        if not (isinstance(ref, dict) and isinstance(ref.get("hash"), str)):
            raise BundleError(f"{path}/{CONFIG_NAME}: no 'vae_bundle' {{path, hash}} entry")
        try:
            check_vae_pair(vae_dir, ref["hash"], f"VAE/SGTT pair does not belong together: {path} was trained on "
                                                 f"VAE {ref['hash'][:12]}..., --vae-bundle {vae_dir} is another VAE")
        except FileNotFoundError as e:
            raise BundleError(f"--vae-bundle {vae_dir}: {e}") from None
        return vae_dir
    if not (isinstance(ref, dict) and isinstance(ref.get("path"), str) and isinstance(ref.get("hash"), str)):
        raise BundleError(f"{path}/{CONFIG_NAME}: no 'vae_bundle' {{path, hash}} entry")
    vae_dir = Path(ref["path"]) if Path(ref["path"]).is_absolute() else path / ref["path"]
    if not vae_dir.is_dir():
        raise BundleError(f"{path}: its VAE bundle {vae_dir} is missing")
    check_vae_pair(vae_dir, ref["hash"],
                   f"{path}: VAE bundle {vae_dir} is not the one this SGTT was trained with (hash differs)")
    return vae_dir


def load_sgtt_bundle(bundle_dir: str | Path, device: str | torch.device = "cpu",
                     vae_bundle: str | Path | None = None) -> SGTTBundle:
    """SGTT bundle folder -> SGTTBundle. ``vae_bundle`` replaces the recorded VAE folder (its
    hash is still checked). BundleError (one line) for a missing or mismatched VAE."""
    path = Path(bundle_dir)
    b = load_bundle(path, net_class="SGTT")  # WrongNetworkError for another network
    vae_dir = paired_vae_dir(path, b.config, vae_bundle)
    vae = load_frozen_vae(vae_dir, device)
    check_latent_dims(b.net, vae.net)
    check_pool_calibration(b.net, path / WEIGHTS_NAME)
    return SGTTBundle(path, b.net.to(device).eval(), vae, b.config.get("text_encoder"), b.config, vae_dir)
