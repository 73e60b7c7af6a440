"""Reading a Lightning checkpoint without trusting it: ``torch.load(weights_only=True)`` only,
zip format only; a missing, empty, truncated or foreign file is a one-line CheckpointError (a
BundleError: CLIs exit 2). The only checkpoint reader (export, train's resume, cluster)."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from amm_lightning.bundles.errors import BundleError

_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's format since PyTorch 1.6 (what Lightning writes)


class CheckpointError(BundleError):
    """A checkpoint that cannot be used; the message is one line naming the file."""


def _first_sentence(e: BaseException) -> str:
    text = " ".join(str(e).split())
    for stop in (". ", "; "):
        if stop in text[:200]:
            text = text[:text.index(stop, 0, 200)]
            break
    return f"{type(e).__name__}: {text[:200]}"


def read_checkpoint(path: str | Path, mmap: bool = False) -> dict:
    """-> the checkpoint dict. Only torch.save's zip format is opened, only with the
    weights-only unpickler; anything else is a CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{path}: checkpoint is empty (0 bytes; an interrupted save?)")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != _ZIP_MAGIC:
        raise CheckpointError(f"{path}: not a torch.save checkpoint (no zip header; "
                              "a raw pickle or another format is refused)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({_first_sentence(e)}; "
                              "truncated or corrupt?)") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: checkpoint holds a {type(ckpt).__name__}, not a dict")
    return ckpt

