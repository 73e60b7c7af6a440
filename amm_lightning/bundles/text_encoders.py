"""The frozen text encoder an SGTT is conditioned on, built from what a config or a bundle
records (a name, or {name, **kwargs}), and the id ({name, weights_hash}) that checkpoints,
bundles and latent manifests store to check they agree."""

from __future__ import annotations

from typing import Any

# frozen text encoders are read-only: one per configuration and process (tests and tools
# that build several modules load and hash the weights once)
_TEXT_ENCODERS: dict[str, Any] = {}


def build_text_encoder_from_config(cfg: Any):
    """``model.text_encoder``: a name ("minilm") or {name: ..., **kwargs}; None = no encoder."""
    if cfg is None:
        return None
    from amm_lightning.models.text_encoder import build_text_encoder

    cfg = {"name": cfg} if isinstance(cfg, str) else dict(cfg)
    key = repr(sorted(cfg.items()))
    if key not in _TEXT_ENCODERS:
        kwargs = dict(cfg)
        _TEXT_ENCODERS[key] = build_text_encoder(kwargs.pop("name"), **kwargs)
    return _TEXT_ENCODERS[key]


def text_encoder_id(encoder) -> dict | None:
    return None if encoder is None else {"name": str(encoder.name), "weights_hash": str(encoder.weights_hash())}
