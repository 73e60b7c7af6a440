"""Silence the messages of a training run that no user can act on, each by its own text
(never a blanket filter): a torch deprecation inside Lightning's own code, Lightning's notes
on IterableDatasets with a length and on shuffling under overfit_batches, its advertisement
for a hosted logger, and the note that it keeps our RichModelSummary. Anything else Lightning or torch says still shows."""

from __future__ import annotations

import logging
import warnings

# (warning message regex, why it cannot be acted on)
_WARNINGS = (
    # torch 2.13 deprecates LeafSpec; lightning/pytorch/utilities/_pytree.py still uses it
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),
    # our streams define __len__ (= data.epoch_steps) on purpose and split shards per worker
    (r"Your `IterableDataset` has `__len__` defined", UserWarning),
    # debug=overfit: our streams repeat the same batches themselves; there is no sampler to turn off
    (r"You requested to overfit but enabled (train|val) dataloader shuffling", UserWarning),
)
# info lines on the lightning loggers
_LOG_PREFIXES = ("💡 Tip: For seamless cloud logging",
                 "Trainer already configured with model summary callbacks")


class _DropLines(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not msg.startswith(_LOG_PREFIXES)


_FILTER = _DropLines()


def quiet_lightning() -> None:
    """Install the filters (idempotent); call before the Trainer is built."""
    for message, category in _WARNINGS:
        warnings.filterwarnings("ignore", message=message, category=category)
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logger = logging.getLogger(name)
        if _FILTER not in logger.filters:
            logger.addFilter(_FILTER)
