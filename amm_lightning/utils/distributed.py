"""The few collectives the modules need, each a no-op without a process group.

Every helper must be called on EVERY rank (they are collectives under DDP); in a single
process, or before the process group is up, they return their input unchanged.
"""

from __future__ import annotations

import torch
import torch.distributed as dist


def dist_ready() -> bool:
    """True when torch.distributed is usable and its default process group is initialised."""
    return dist.is_available() and dist.is_initialized()


def world_size(group=None) -> int:
    """Ranks in ``group`` (the default group when None); 1 without a process group."""
    return dist.get_world_size(group) if dist_ready() else 1


def is_multi_process(group=None) -> bool:
    """More than one rank takes part: the helpers below really communicate."""
    return world_size(group) > 1


def any_rank_true(flag: bool, device: torch.device | str) -> bool:
    """True on every rank if ``flag`` is True on any rank (so all ranks take the same branch)."""
    if not is_multi_process():
        return bool(flag)
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def max_over_ranks(value: int, device: torch.device | str) -> int:
    """The largest ``value`` over all ranks (identical result everywhere)."""
    if not is_multi_process():
        return int(value)
    t = torch.tensor([int(value)], device=device, dtype=torch.int64)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return int(t.item())


def all_reduce_sum_(tensor: torch.Tensor) -> torch.Tensor:
    """Sum ``tensor`` over all ranks in place and return it (float64 works on gloo and NCCL)."""
    if is_multi_process():
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def all_gather_tensors(tensor: torch.Tensor, group=None) -> list[torch.Tensor]:
    """Every rank's ``tensor`` (same shape on all ranks), in rank order; [tensor] alone
    without a process group."""
    if not is_multi_process(group):
        return [tensor]
    tensor = tensor.contiguous()
    gathered = [torch.empty_like(tensor) for _ in range(world_size(group))]
    dist.all_gather(gathered, tensor, group=group)
    return gathered
