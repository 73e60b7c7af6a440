"""The bundle hash: what SGTT bundles, SGTT checkpoints and latent manifests record of the
VAE bundle they were made with, and what loading compares."""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path

from amm_lightning.bundles.layout import BUNDLE_FILES, CONFIG_NAME, WEIGHTS_NAME

BUNDLE_HASH_FILES = BUNDLE_FILES  # every file load_bundle reads: the first two must exist
LEGACY_HASH_FILES = (WEIGHTS_NAME, CONFIG_NAME)  # what hashes recorded before v2 cover
_HASH_TAG = b"amm-bundle-hash-v2\0"  # a v2 hash never equals a legacy one
_legacy_warned: set[str] = set()


def _hash_files(bundle: Path, names: tuple[str, ...], tag: bytes = b"") -> str:
    h = hashlib.sha256(tag)
    for name in names:
        path = bundle / name
        if not path.is_file():
            if name in LEGACY_HASH_FILES:
                raise FileNotFoundError(f"VAE bundle {bundle} lacks {name}")
            continue
        h.update(name.encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        if tag:  # v2: the length too, so no byte can move from one file to the next
            h.update(b"\0" + str(path.stat().st_size).encode() + b"\0")
    return h.hexdigest()


def bundle_hash(bundle_dir: str | os.PathLike) -> str:
    """sha256 over every file of a bundle that a loader reads (weights, config, latent
    statistics; names and lengths included): two bundles with the same hash decode the same
    latents the same way and normalise them alike (a latent_stats.json scaled by 1e6 changes it)."""
    return _hash_files(Path(bundle_dir), BUNDLE_HASH_FILES, _HASH_TAG)


def legacy_bundle_hash(bundle_dir: str | os.PathLike) -> str:
    """The hash recorded before v2 (model.safetensors then config.json only)."""
    return _hash_files(Path(bundle_dir), LEGACY_HASH_FILES)


def bundle_hash_matches(bundle_dir: str | os.PathLike, recorded: str | None) -> bool:
    """Is ``bundle_dir`` the bundle whose hash was recorded? A record made before v2 (it
    covers weights and config, not the latent statistics) still matches its bundle, so that
    existing SGTT bundles, checkpoints and latent shards keep working; a warning says that
    the statistics are unchecked and that re-exporting records the full hash."""
    if not isinstance(recorded, str):
        return False
    if recorded == bundle_hash(bundle_dir):
        return True
    if recorded != legacy_bundle_hash(bundle_dir):
        return False
    key = str(Path(bundle_dir).resolve())
    if key not in _legacy_warned:
        _legacy_warned.add(key)
        warnings.warn(f"VAE bundle {bundle_dir} matches a hash recorded before v2, which does not cover "
                      f"its latent statistics; re-export (amm-export) to record the full hash", stacklevel=2)
    return True


def recorded_hash_matches(saved: str | None, current: str | None, folder: str | None) -> bool:
    """A hash recorded in a checkpoint vs the one of the VAE bundle in use (``folder``): equal,
    or a pre-v2 record of that same bundle."""
    if saved == current:
        return True
    try:
        return bool(folder) and Path(folder).is_dir() and bundle_hash_matches(folder, saved)
    except FileNotFoundError:
        return False
