"""Curriculum over data stages (e.g. 16 -> 32 -> 64 frames). The stage is a pure
function of the global step, so a resumed run lands in the right stage without any
state of its own. Model-agnostic: the VAE and SGTT configs only differ in their stage
lists."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import lightning.pytorch as pl


@dataclass(frozen=True)
class Stage:
    name: str
    train: Any  # shard spec (see sources.resolve_shards)
    frames: int
    steps: int | None  # optimizer steps; None = until max_steps (last stage only)
    val: Any = None
    test: Any = None
    batch_size: int | None = None
    max_tokens: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


_STAGE_KEYS = {"name", "train", "frames", "steps", "val", "test", "batch_size", "max_tokens"}


def parse_stages(stages: Sequence[Mapping[str, Any]], default_batch_size: int | None = None,
                 default_max_tokens: int | None = None,
                 default_steps: int | None = None) -> list[Stage]:
    """Stage dicts -> Stages. Keys a stage leaves out take the defaults (so one config
    serves the VAE at 30k steps/batch 16 and SGTT at 50k/batch 8)."""
    if not stages:
        raise ValueError("data.stages is empty")
    out = []
    for i, raw in enumerate(stages):
        raw = dict(raw)
        if "train" not in raw or "frames" not in raw:
            raise ValueError(f"stage {i} needs 'train' and 'frames', got keys {sorted(raw)}")
        steps = raw["steps"] if "steps" in raw else default_steps
        steps = None if steps is None or int(steps) < 0 else int(steps)
        if steps is None and i != len(stages) - 1:
            raise ValueError(f"stage {i}: only the last stage may have open-ended steps")
        if steps == 0:
            raise ValueError(f"stage {i}: steps must be positive")
        batch_size = raw.get("batch_size", default_batch_size)
        max_tokens = raw.get("max_tokens", default_max_tokens)
        if batch_size is None and max_tokens is None:
            raise ValueError(f"stage {i}: set batch_size or max_tokens")
        out.append(Stage(
            name=str(raw.get("name", f"stage{i}")), train=raw["train"], frames=int(raw["frames"]),
            steps=steps, val=raw.get("val"), test=raw.get("test"),
            batch_size=None if batch_size is None else int(batch_size),
            max_tokens=None if max_tokens is None else int(max_tokens),
            extra={k: v for k, v in raw.items() if k not in _STAGE_KEYS},
        ))
    return out


@dataclass(frozen=True)
class StagePosition:
    index: int
    stage: Stage
    start_step: int  # global step at which the stage begins
    end_step: int | None  # first global step of the next stage (None: open-ended)

    def steps_left(self, global_step: int) -> int | None:
        return None if self.end_step is None else max(self.end_step - global_step, 0)


def stage_at(stages: Sequence[Stage], global_step: int) -> StagePosition:
    """The stage that owns ``global_step``. Past the end of a finite curriculum the last
    stage keeps going (the trainer's max_steps is what stops training)."""
    start = 0
    for i, stage in enumerate(stages):
        end = None if stage.steps is None else start + stage.steps
        if end is None or global_step < end or i == len(stages) - 1:
            return StagePosition(i, stage, start, end)
        start = end
    raise AssertionError("unreachable")


def total_steps(stages: Sequence[Stage]) -> int | None:
    if any(s.steps is None for s in stages):
        return None
    return sum(s.steps for s in stages)


class CurriculumCallback(pl.Callback):
    """Logs the curriculum stage and warns when the trainer settings would let an epoch
    run past a stage boundary (the stream of a stage is only rebuilt between epochs)."""

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        dm = trainer.datamodule
        if dm is None or not hasattr(dm, "stages"):
            return
        if trainer.reload_dataloaders_every_n_epochs != 1:
            warnings.warn("curriculum needs trainer.reload_dataloaders_every_n_epochs=1; "
                          "stages will not switch")
        total = total_steps(dm.stages)
        if total is not None and trainer.max_steps not in (-1, None) and trainer.max_steps > total:
            warnings.warn(f"trainer.max_steps={trainer.max_steps} exceeds the curriculum's "
                          f"{total} steps; the last stage continues")

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        dm = trainer.datamodule
        if dm is None or not hasattr(dm, "stages"):
            return
        pos = stage_at(dm.stages, trainer.global_step)
        pl_module.log("curriculum/stage", float(pos.index), on_step=True, on_epoch=False,
                      batch_size=1)
        loaded = getattr(dm, "train_stage_index", None)
        if loaded is not None and loaded != pos.index:
            warnings.warn(f"global step {trainer.global_step} is in stage {pos.index} but the "
                          f"loader streams stage {loaded}; check epoch_steps / accumulation")
