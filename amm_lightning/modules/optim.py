"""Learning-rate schedules, stepped once per optimizer step.

Configs give them as a ``_partial_`` without the optimizer; the LightningModule calls the
partial with ``optimizer=`` and, when the config leaves ``total_steps`` unset (null), with
the trainer's estimated number of optimizer steps.
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def warmup_cosine_factor(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.0) -> float:
    """Multiplier of the base lr: linear from ~0 to 1 over warmup_steps, then cosine
    from 1 down to min_lr_ratio at total_steps (held there afterwards)."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def warmup_cosine(
    optimizer: Optimizer,
    warmup_steps: int = 1000,
    total_steps: int | None = None,
    min_lr_ratio: float = 0.0,
    cycle_steps: int | None = None,
) -> LambdaLR:
    """LambdaLR with linear warmup and cosine decay (see warmup_cosine_factor).

    cycle_steps: restart warmup + cosine every cycle_steps optimizer steps (e.g. once per
    curriculum stage, ``${data.steps_per_stage}``); None = one cycle over total_steps."""
    if total_steps is None or total_steps <= 0:
        raise ValueError("warmup_cosine needs total_steps > 0 (the module fills it in from the trainer)")
    length = int(cycle_steps) if cycle_steps else int(total_steps)
    warmup_steps = int(min(warmup_steps, length))

    def factor(step: int) -> float:
        # one cycle: held at min_lr_ratio after total_steps; cycles: restart every length
        return warmup_cosine_factor(step % length if cycle_steps else step, warmup_steps, length,
                                    float(min_lr_ratio))

    return LambdaLR(optimizer, factor)


def constant_with_warmup(optimizer: Optimizer, warmup_steps: int = 1000, total_steps: int | None = None) -> LambdaLR:
    """Linear warmup then a constant lr (total_steps accepted and ignored)."""
    del total_steps
    return LambdaLR(optimizer, lambda step: min(1.0, (step + 1) / max(1, warmup_steps)))
