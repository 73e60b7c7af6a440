"""How much of a training subset the training stream shows in N optimizer steps.

Drives ``MeshDataModule.train_dataloader`` the way Lightning does with
``reload_dataloaders_every_n_epochs=1`` (a fresh request every epoch, ``global_step``
advancing by the epoch's length) and counts the distinct samples and sources the batches
carry. Usage (the demo data of ``make demo``)::

    python -m amm_lightning.data.coverage --data-dir data/demo --steps 300
    python -m amm_lightning.data.coverage --data-dir data/demo --steps 300 data.shuffle_buffer=16

Extra ``key=value`` arguments are Hydra overrides of ``conf/train.yaml`` (default
``data=demo``). A sample is its key without the ``@start`` crop suffix; a source is the
key's first ``__`` field (``data_prep.schema.sample_key``)."""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from types import SimpleNamespace

from amm_lightning.data.sources import resolve_shards


def sample_of(key: str) -> str:
    return key.split("@", 1)[0]


def source_of(key: str) -> str:
    return key.split("__", 1)[0]


@dataclass
class Coverage:
    steps: int = 0
    samples_seen: int = 0
    distinct: set = field(default_factory=set)
    sources: set = field(default_factory=set)

    def add(self, keys) -> None:
        for k in keys:
            self.samples_seen += 1
            self.distinct.add(sample_of(k))
            self.sources.add(source_of(sample_of(k)))


def simulate_training(dm, steps: int, overfit_batches: int = 0) -> tuple[Coverage, list[list[str]]]:
    """Iterate the datamodule's train loaders for ``steps`` optimizer steps, one fresh
    ``train_dataloader()`` request per epoch (accumulate_grad_batches=1). Returns the
    coverage and the keys of every batch in order."""
    cov = Coverage()
    batches: list[list[str]] = []
    epoch = 0
    while cov.steps < steps:
        dm.trainer = SimpleNamespace(global_step=cov.steps, current_epoch=epoch, accumulate_grad_batches=1,
                                     overfit_batches=overfit_batches, global_rank=0, world_size=1)
        loader = dm.train_dataloader()
        limit = len(loader) if not overfit_batches else min(len(loader), overfit_batches)
        n = 0
        for batch in loader:
            cov.add(batch["keys"])
            batches.append(list(batch["keys"]))
            cov.steps += 1
            n += 1
            if n >= limit or cov.steps >= steps:
                break
        if n == 0:
            raise RuntimeError("the train loader yielded no batch")
        epoch += 1
    dm.trainer = None
    return cov, batches


def subset_population(dm) -> tuple[set, set]:
    """Distinct sample keys and sources of the first stage's training shards."""
    from amm_lightning.data.pipeline import SkipCounter, raw_samples

    urls = resolve_shards(dm.stages[0].train, dm.data_dir)
    keys = {r["__key__"] for r in raw_samples(urls, SkipCounter())}
    return keys, {source_of(k) for k in keys}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data-dir", required=True, help="folder of the subset folders (e.g. data/demo)")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. data.shuffle_buffer=16")
    args = p.parse_args(argv)

    import hydra
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("train", overrides=["data=demo", *args.overrides])
    data_cfg = OmegaConf.to_container(cfg.data, resolve=False)
    data_cfg["data_dir"] = args.data_dir
    data_cfg["seed"] = int(cfg.get("seed", 0) or 0)
    dm = hydra.utils.instantiate(OmegaConf.create(data_cfg), _convert_="object")
    dm.setup("fit")
    keys, sources = subset_population(dm)
    cov, _ = simulate_training(dm, args.steps)
    print(json.dumps({
        "steps": cov.steps, "samples_seen": cov.samples_seen,
        "distinct_samples": len(cov.distinct), "subset_samples": len(keys),
        "distinct_sources": len(cov.sources), "subset_sources": len(sources),
        "epoch_steps": dm.epoch_steps, "shuffle_buffer": dm.shuffle_buffer,
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
