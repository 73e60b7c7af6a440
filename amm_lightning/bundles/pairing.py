"""Does an SGTT belong with this VAE bundle and text encoder? The one place where the VAE hash
an SGTT recorded (its bundle's ``vae_bundle.hash``, its checkpoint's conditioning) is compared
with a VAE bundle folder: loading an SGTT bundle (with its own VAE or a replacement), export
completing one, and a checkpoint resumed under a config all call ``check_vae_pair``. The text
encoder pairs by ``text_encoder_id``."""

from __future__ import annotations

import os

from amm_lightning.bundles.errors import BundleError
from amm_lightning.bundles.hashing import bundle_hash_matches


def text_encoder_id(encoder) -> dict | None:
    """What checkpoints, bundles and latent manifests record of a frozen text encoder, to check
    that it is the same one later: {name, weights_hash}."""
    return None if encoder is None else {"name": str(encoder.name), "weights_hash": str(encoder.weights_hash())}


class VAEPairError(BundleError):
    """A VAE bundle that is not the one an SGTT was trained on (one line)."""


class ConditioningMismatchError(ValueError):
    """A checkpoint or bundle trained with another VAE bundle or text encoder."""


def check_vae_pair(vae_dir: str | os.PathLike | None, recorded: str | None, refusal: str, *,
                   error: type[Exception] = VAEPairError) -> None:
    """Raise ``error(refusal)`` unless ``vae_dir`` is the VAE bundle whose hash was
    ``recorded``: the same bundle_hash, or a pre-v2 record of that same bundle (warned, see
    bundle_hash_matches). A folder that lacks its weights or config raises FileNotFoundError
    (callers word that themselves)."""
    if vae_dir is None or not bundle_hash_matches(vae_dir, recorded):
        raise error(refusal)


def check_latent_dims(sgtt, vae_net) -> None:
    """The SGTT models latents of the VAE's width (VAEPairError otherwise)."""
    latent_dim = getattr(vae_net, "latent_dim", None)
    if latent_dim is not None and getattr(sgtt, "latent_dim", latent_dim) != latent_dim:
        raise VAEPairError(f"VAE/SGTT pair does not belong together: SGTT latent_dim "
                           f"{sgtt.latent_dim} != VAE latent_dim {latent_dim}")


def check_conditioning(saved: dict | None, current: dict, where: str) -> None:
    """Refuse weights trained with another VAE bundle or text encoder (ConditioningMismatchError).
    ``saved``/``current``: {"vae_bundle", "vae_bundle_hash", "text_encoder"} of the checkpoint
    and of the configured module."""
    if not saved:
        return
    refusal = (f"{where} was trained on VAE bundle {saved.get('vae_bundle')!r} (hash "
               f"{str(saved.get('vae_bundle_hash'))[:12]}...) but model.vae_bundle={current.get('vae_bundle')!r} "
               f"has hash {str(current.get('vae_bundle_hash'))[:12]}...; use the VAE it was trained with")
    if saved.get("vae_bundle_hash") != current.get("vae_bundle_hash"):  # equal: no need to read the folder
        try:  # a pre-v2 record of the configured bundle still matches
            check_vae_pair(current.get("vae_bundle") or None, saved.get("vae_bundle_hash"), refusal,
                           error=ConditioningMismatchError)
        except FileNotFoundError:  # the configured folder is gone: it cannot be the recorded bundle
            raise ConditioningMismatchError(refusal) from None
    a, b = saved.get("text_encoder") or {}, current.get("text_encoder") or {}
    if a and b and (a.get("name"), a.get("weights_hash")) != (b.get("name"), b.get("weights_hash")):
        raise ConditioningMismatchError(
            f"{where} was trained with text encoder {a.get('name')!r} (weights {str(a.get('weights_hash'))[:12]}...), "
            f"the configured one is {b.get('name')!r} (weights {str(b.get('weights_hash'))[:12]}...)")
