"""The distinct captions an SGTT trained on, as pooled text states: what its text read-out is fitted over.

The SGTT's LightningModule adds every training batch's captions (before CFG dropout and text noise) when
``model.text_readout_ridge`` is set; the bank rides in the checkpoint (a resumed run keeps it) and export
fits the read-out over it (models/text_readout.py, bundles/export.py). It keeps the first ``max_size``
distinct captions it sees: from a shuffled stream that is a sample of the data. Under DDP each rank keeps
the captions of its own share; the checkpoint holds rank 0's.
"""

from __future__ import annotations

import torch

from amm_lightning.models.text_readout import check_ridge

CHECKPOINT_KEY = "sgtt_text_readout"
DEFAULT_MAX_SIZE = 8192
MAX_SIZE_LIMIT = 1 << 20


class CaptionBank:
    """Pooled text states (D,) of distinct captions, keyed by the caption string."""

    def __init__(self, max_size: int = DEFAULT_MAX_SIZE):
        if isinstance(max_size, bool) or not isinstance(max_size, int) or not 2 <= max_size <= MAX_SIZE_LIMIT:
            raise ValueError(f"model.text_readout_bank must be a whole number in [2, {MAX_SIZE_LIMIT}], "
                             f"got {max_size!r}")
        self.max_size = max_size
        self._rows: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def missing(self, captions: list[str]) -> list[int]:
        """Indices of the captions the bank would still take (none once it is full): the rows worth pooling."""
        if len(self._rows) >= self.max_size:
            return []
        return [i for i, c in enumerate(captions) if str(c) not in self._rows]

    @torch.no_grad()
    def add(self, captions: list[str], pooled: torch.Tensor) -> None:
        """captions (B strings) with their pooled states (B, D); a caption already held is skipped."""
        if len(captions) != pooled.shape[0]:
            raise ValueError(f"{len(captions)} captions for {pooled.shape[0]} pooled states")
        for caption, row in zip(captions, pooled):
            if len(self._rows) >= self.max_size:
                return
            if caption not in self._rows and bool(torch.isfinite(row).all()):
                self._rows[str(caption)] = row.detach().float().cpu().clone()

    def pooled(self) -> torch.Tensor:
        """(K, D) in the order first seen (empty (0, 0) when nothing was added)."""
        return torch.stack(list(self._rows.values())) if self._rows else torch.zeros(0, 0)

    def state(self, ridge: float) -> dict:
        """The checkpoint record: plain values and one tensor (torch.load(weights_only=True) reads it)."""
        return {"ridge": float(ridge), "captions": list(self._rows), "pooled": self.pooled()}

    def load_state(self, record: dict, where: str = "checkpoint") -> None:
        """Restore from ``state()``'s record; a record that does not check out raises ValueError."""
        captions, pooled = read_record(record, where)[1:]
        self._rows = dict(zip(captions[:self.max_size], pooled[:self.max_size]))


def read_record(record, where: str) -> tuple[float, list[str], torch.Tensor]:
    """A checkpoint's text read-out record -> (ridge, captions, pooled (K, D) float32), checked as
    untrusted input: ValueError naming ``where`` and the problem."""
    if not isinstance(record, dict):
        raise ValueError(f"{where}: {CHECKPOINT_KEY} must be a dict, got {type(record).__name__}")
    ridge, captions, pooled = record.get("ridge"), record.get("captions"), record.get("pooled")
    if check_ridge(ridge, f"{where}: {CHECKPOINT_KEY}.ridge") is None:
        raise ValueError(f"{where}: {CHECKPOINT_KEY}.ridge is missing (null)")
    if not isinstance(captions, list) or not all(isinstance(c, str) for c in captions):
        raise ValueError(f"{where}: {CHECKPOINT_KEY}.captions must be a list of strings")
    if not isinstance(pooled, torch.Tensor) or not pooled.is_floating_point() or pooled.dim() != 2 \
            or pooled.shape[0] != len(captions):
        shape = tuple(pooled.shape) if isinstance(pooled, torch.Tensor) else type(pooled).__name__
        raise ValueError(f"{where}: {CHECKPOINT_KEY}.pooled must be a float tensor (K={len(captions)}, D), "
                         f"got {shape}")
    if not bool(torch.isfinite(pooled).all()):
        raise ValueError(f"{where}: {CHECKPOINT_KEY}.pooled holds NaN or infinite values")
    return float(ridge), list(captions), pooled.float()
