"""What sampling loads: an SGTT bundle with its hash-checked VAE, the statistics it was trained
on (checked against the VAE's latent width) and its text encoder (weights hash and width
checked). The Animator (amm_lightning/animator.py) and amm-sample load through here."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from amm_lightning.bundles.errors import BundleError, WrongNetworkError
from amm_lightning.bundles.sgtt import SGTTBundle, load_sgtt_bundle
from amm_lightning.sampling import SampleError


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def check_sampling_stats(stats: dict, latent_dim: int | None, where: str) -> None:
    """"vertex" and "traj" mean/std of the VAE's latent width (SampleError naming ``where``)."""
    for name in ("vertex", "traj"):
        entry = stats.get(name) or {}
        for key in ("mean", "std"):
            t = entry.get(key)
            if t is None or (latent_dim is not None and tuple(t.shape) != (latent_dim,)):
                got = "missing" if t is None else f"shape {tuple(t.shape)}"
                raise SampleError(f"{where}: latent statistics {name}.{key} is {got}, the VAE's "
                                  f"latents have {latent_dim} channels")


def load_sampling_bundle(bundle_dir: str | Path, vae_bundle: str | None = None, device="cpu",
                         text_encoder: bool = True) -> dict[str, Any]:
    """SGTT bundle -> {"sgtt", "vae" (FrozenVAE), "text_encoder", "config", "vae_dir",
    "latent_stats" (what this SGTT was trained on), "sampling" (its default guidance)}.
    ``vae_bundle`` replaces the recorded VAE folder (its hash is still checked). Refusals:
    SampleError / BundleError."""
    bundle = Path(bundle_dir)
    if not bundle.is_dir():
        raise SampleError(f"{bundle}: bundle folder not found")
    try:  # format version + network checked first, then the VAE pairing, then the weights
        loaded = load_sgtt_bundle(bundle, device, vae_bundle)
    except WrongNetworkError as e:
        raise SampleError(f"{bundle}: is a {e.net_class} bundle; sampling needs an SGTT bundle "
                          f"(which holds or names its VAE)") from None
    except BundleError:
        raise
    except (FileNotFoundError, ValueError, TypeError) as e:  # missing files / bad stats
        raise SampleError(_one_line(e)) from None
    sgtt, vae = loaded.sgtt.requires_grad_(False), loaded.vae
    try:
        stats = loaded.latent_stats
    except KeyError as e:
        raise SampleError(f"{loaded.latent_stats_file}: no {e} statistics") from None
    check_sampling_stats(stats, getattr(vae.net, "latent_dim", None), str(loaded.latent_stats_file))
    sampling = loaded.sampling  # refused here, before the text encoder is built, when broken
    encoder = _text_encoder(loaded, bundle, sgtt, device) if text_encoder else None
    return {"sgtt": sgtt, "vae": vae, "text_encoder": encoder, "config": loaded.config, "vae_dir": loaded.vae_dir,
            "latent_stats": stats, "sampling": sampling}


def _text_encoder(loaded: SGTTBundle, bundle: Path, sgtt, device):
    try:
        encoder = loaded.text_encoder(device)
    except BundleError:
        raise
    except (ValueError, TypeError, OSError, RuntimeError, KeyError) as e:  # RuntimeError: a bad device
        raise SampleError(f"{bundle}: cannot build its text encoder: {_one_line(e)}") from None
    if int(encoder.dim) != int(getattr(sgtt, "text_dim", encoder.dim)):
        raise SampleError(f"{bundle}: SGTT text_dim {sgtt.text_dim} != text encoder "
                          f"{encoder.name!r} dim {encoder.dim}")
    return encoder
