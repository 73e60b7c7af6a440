"""Seeds: one base seed for the model initialisation (identical on every rank, so DDP
starts from the same weights), then a distinct stream per rank for training noise."""

from __future__ import annotations

import lightning.pytorch as pl


def rank_seed(base: int, rank: int) -> int:
    # a large odd stride keeps per-rank seeds apart from small user-chosen base seeds
    return (int(base) + 1_000_003 * int(rank)) % (2**32)


class RankSeedCallback(pl.Callback):
    """Re-seeds each rank with a distinct, reproducible seed once the process group is up.
    Dataloader workers are seeded by Lightning's worker_init_fn (seed_everything(workers=True))
    and the datamodule derives shard-shuffle seeds from (seed, rank, epoch) itself."""

    def __init__(self, seed: int):
        self.seed = int(seed)

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        pl.seed_everything(rank_seed(self.seed, trainer.global_rank), workers=True, verbose=False)
