"""Constant buffers that networks compute in ``__init__``.

A bundle's size check builds each network on the "meta" device before its weights are read
(bundles/registry.py), and any arithmetic on meta tensors imports torch._dynamo (~1.6 s, most of a
small mesh's sampling run). So such constants are computed on the CPU and then moved to the
default device (meta there, the CPU or a ``torch.device(...)`` context elsewhere).
"""

from __future__ import annotations

import torch


def to_default_device(t: torch.Tensor) -> torch.Tensor:
    """t on the current default device (what a constructor's own tensors get)."""
    return t.to(torch.empty(0).device)
