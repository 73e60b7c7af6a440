"""Fourier positional encodings and input projections."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .buffers import to_default_device


class FourierEmbed(nn.Module):
    """x (..., D) -> (..., D * (1 + 2 * num_bands)): [x, sin(f 2^k pi x), cos(f 2^k pi x)],
    k < num_bands, f = ``base`` (1: the paper's bands)."""

    def __init__(self, in_dim: int, num_bands: int, base: float = 1.0):
        super().__init__()
        self.in_dim, self.num_bands = in_dim, num_bands
        freqs = float(base) * (2.0 ** torch.arange(num_bands, device="cpu")) * math.pi  # on the CPU: models/buffers.py
        self.register_buffer("freqs", to_default_device(freqs), persistent=False)
        self.out_dim = in_dim * (1 + 2 * num_bands)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = (x.unsqueeze(-1) * self.freqs.to(x.dtype)).flatten(-2)  # (..., D * bands)
        return torch.cat([x, xf.sin(), xf.cos()], dim=-1)


class _FourierLinear(torch.autograd.Function):
    """linear(fourier(x), w, b) for inputs that need no gradient (coordinates, trajectories):
    keeps x instead of the (1 + 2 bands)x wider features and recomputes them for dW."""

    @staticmethod
    def forward(ctx, x, fourier, w, b):
        ctx.fourier = fourier
        ctx.save_for_backward(x)
        return F.linear(fourier(x), w, b)

    @staticmethod
    def backward(ctx, dy):
        (x,) = ctx.saved_tensors
        feats = ctx.fourier(x)
        dy2 = dy.reshape(-1, dy.shape[-1])
        dw = dy2.t() @ feats.reshape(-1, feats.shape[-1]) if ctx.needs_input_grad[2] else None
        db = dy2.sum(0) if ctx.needs_input_grad[3] else None
        return None, None, dw, db


class PointEmbed(nn.Module):
    """Fourier features followed by a linear layer to ``width``."""

    def __init__(self, in_dim: int, num_bands: int, width: int, base: float = 1.0):
        super().__init__()
        self.fourier = FourierEmbed(in_dim, num_bands, base)
        self.proj = nn.Linear(self.fourier.out_dim, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.proj.weight
        if (torch.is_grad_enabled() and w.requires_grad and not x.requires_grad and x.dtype == w.dtype
                and not torch.is_autocast_enabled(x.device.type)):
            return _FourierLinear.apply(x, self.fourier, w, self.proj.bias)
        return self.proj(self.fourier(x))


class VertexEmbed(nn.Module):
    """Rest-pose vertex features with the paper's normal-injection variants.

    normal_mode:
      "enc1": normals concatenated with xyz BEFORE the positional encoding.
      "enc2": (paper default) PE(xyz) -> linear, normals -> linear (no PE), concatenated
              and fused by a linear layer to ``width`` BEFORE the PLTA layers.
      "enc3": like enc2 but the concatenation happens AFTER the PLTA layers
              (see ``fuse_after``; this module then returns coordinate features only).
      "none": coordinates only.
    """

    MODES = ("enc1", "enc2", "enc3", "none")

    def __init__(self, width: int, num_bands: int = 8, normal_mode: str = "enc2"):
        super().__init__()
        if normal_mode not in self.MODES:
            raise ValueError(f"normal_mode must be one of {self.MODES}, got {normal_mode!r}")
        self.normal_mode = normal_mode
        self.coord = PointEmbed(6 if normal_mode == "enc1" else 3, num_bands, width)
        if normal_mode in ("enc2", "enc3"):
            self.normal_proj = nn.Linear(3, width)
            self.fuse = nn.Linear(2 * width, width)

    @property
    def needs_normals(self) -> bool:
        return self.normal_mode != "none"

    def _cat_normals(self, feat: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        return self.fuse(torch.cat([feat, self.normal_proj(normals)], dim=-1))

    def forward(self, v0: torch.Tensor, normals: torch.Tensor | None) -> torch.Tensor:
        # v0, normals: (B, N, 3) -> (B, N, width)
        if self.normal_mode == "enc1":
            return self.coord(torch.cat([v0, normals], dim=-1))
        feat = self.coord(v0)
        if self.normal_mode == "enc2":
            feat = self._cat_normals(feat, normals)
        return feat

    def fuse_after(self, feat: torch.Tensor, normals: torch.Tensor | None) -> torch.Tensor:
        """Called on the neighbourhood-layer output (Enc3 only injects normals here)."""
        if self.normal_mode == "enc3":
            return self._cat_normals(feat, normals)
        return feat
