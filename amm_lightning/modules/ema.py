"""Exponential moving average of a network's parameters.

A float32 shadow copy of every floating-point parameter, updated after each optimizer
step: shadow = decay * shadow + (1 - decay) * param (one torch._foreach_lerp_ over all
parameters). Kept outside the network (not a
submodule) so DDP never sees it and checkpoints store it under its own key; the
LightningModule saves ``state_dict()`` and restores it on resume. ``swap_into`` puts the
averaged weights into the network for evaluation or export and back again.

Assumes each rank holds full parameters (single device / DDP), not FSDP shards:
BaseLitModule refuses a sharding strategy while EMA is on. Gradient accumulation is fine
(one update per optimizer step).

Why not Lightning 2.6's EMAWeightAveraging (lightning.pytorch.callbacks.weight_averaging),
measured with bench/handwritten_bench.py on the paper-size VAE (15.5M parameters, 2 threads,
loaded 2-core VM): as shipped it updates one tensor at a time (get_ema_avg_fn), 476-749 ms per
step vs 37-59 ms here; with the foreach get_ema_multi_avg_fn its AveragedModel is as fast
(35 ms), so speed alone would not decide. What does: (1) it writes the averaged weights into
the checkpoint's state_dict and moves the live ones to current_model_state, while export,
evaluation, resume and every checkpoint written so far keep live weights in state_dict and
the average under ``ema_state_dict`` (a resume from those would silently restart the
average); (2) it always validates with the average and copies it into the live weights at
the end of fit, with no switch like ``model.ema_eval`` and no context to borrow the average
elsewhere (the latent-statistics pass and the SGTT's sampling previews use ``swap_into``);
(3) its copy is kept in the parameters' dtype, where a bf16 average with decay 0.999 loses
updates (the shadow here is float32).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
from torch import nn


class EMA:
    def __init__(self, decay: float = 0.999, start_step: int = 0):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.start_step = int(start_step)
        self.shadow: dict[str, torch.Tensor] = {}
        self.num_updates = 0
        self._backup: dict[str, torch.Tensor] | None = None

    @property
    def initialized(self) -> bool:
        return bool(self.shadow)

    @staticmethod
    def _params(net: nn.Module) -> Iterator[tuple[str, nn.Parameter]]:
        # frozen parameters (e.g. a fixed hop decay) are averaged too: cheap, and keeps
        # the shadow a complete replacement for the network's parameters
        for name, p in net.named_parameters():
            if p.is_floating_point():
                yield name, p

    @torch.no_grad()
    def init_from(self, net: nn.Module) -> None:
        self.shadow = {n: p.detach().float().clone() for n, p in self._params(net)}

    @torch.no_grad()
    def update(self, net: nn.Module, step: int) -> None:
        """Call after an optimizer step; ``step`` is the trainer's global step. Before
        start_step the shadow just follows the weights."""
        if not self.initialized:
            self.init_from(net)
            return
        decay = self.decay if step >= self.start_step else 0.0
        names, live = [], []
        for name, p in self._params(net):
            if self.shadow[name].device != p.device:  # first update after a resume on another device
                self.shadow[name] = self.shadow[name].to(p.device)
            names.append(name)
            live.append(p.detach() if p.dtype == torch.float32 else p.detach().float())
        # one fused multi-tensor kernel per device/dtype group instead of a launch per parameter
        torch._foreach_lerp_([self.shadow[n] for n in names], live, 1.0 - decay)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, net: nn.Module) -> None:
        for name, p in self._params(net):
            p.copy_(self.shadow[name].to(device=p.device, dtype=p.dtype))

    @torch.no_grad()
    def apply_to(self, net: nn.Module) -> None:
        """Put the EMA weights into ``net``, keeping the live ones for ``restore``."""
        if not self.initialized or self._backup is not None:
            return
        self._backup = {n: p.detach().clone() for n, p in self._params(net)}
        self.copy_to(net)

    @torch.no_grad()
    def restore(self, net: nn.Module) -> None:
        """Undo ``apply_to`` (a no-op when nothing is applied)."""
        if self._backup is None:
            return
        for name, p in self._params(net):
            p.copy_(self._backup[name])
        self._backup = None

    @contextmanager
    def swap_into(self, net: nn.Module):
        """Run ``net`` with the EMA weights inside the block; the training weights come back
        on exit (also on an exception)."""
        self.apply_to(net)
        try:
            yield net
        finally:
            self.restore(net)

    def averaged_state_dict(self, net: nn.Module) -> dict[str, torch.Tensor]:
        """The network's full state_dict (buffers included) with averaged parameters, in
        the parameters' own dtype: what export writes."""
        sd = {k: v.detach().clone() for k, v in net.state_dict().items()}
        for name, s in self.shadow.items():
            if name in sd:
                sd[name] = s.to(dtype=sd[name].dtype, device=sd[name].device).clone()
        return sd

    def state_dict(self) -> dict:
        return {
            "decay": self.decay,
            "start_step": self.start_step,
            "num_updates": self.num_updates,
            "shadow": {k: v.detach().cpu() for k, v in self.shadow.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        # decay / start_step come from the config of the run being resumed, not the file
        self.num_updates = int(state.get("num_updates", 0))
        self.shadow = {k: v.detach().float().clone() for k, v in state["shadow"].items()}
