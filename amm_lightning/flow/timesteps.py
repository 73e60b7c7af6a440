"""Training timestep distributions for the rectified-flow path (t = 1 noise, t = 0 data).

logit_tan (paper, "Diffusion Pipeline"): t = 1 - 1 / (tan(pi u / 2) + 1), u ~ U(0, 1).
    With a = pi u / 2 this is t = sin(a) / (sin(a) + cos(a)), which has no overflow at u -> 1.
    Inverse / CDF: u = (2 / pi) atan(t / (1 - t)); density p(t) = (2 / pi) / (t^2 + (1 - t)^2),
    symmetric about t = 0.5 with its peak 4 / pi = 1.27 there. Unlike SD3's logit-normal (whose
    density goes to 0 at t = 0 and 1) it stays at 2 / pi = 0.64 at both ends: a milder pull to
    the middle that keeps training on nearly clean and nearly pure-noise inputs.
uniform: t ~ U(0, 1).
logit_normal: t = sigmoid(m + s n), n ~ N(0, 1) (SD3), m = 0, s = 1 by default.
"""

from __future__ import annotations

import math

import numpy as np
import torch

SCHEDULES = ("logit_tan", "uniform", "logit_normal")


def _draw(kind: str, n: int, generator: torch.Generator | None, device) -> torch.Tensor:
    # Draw on the generator's device (a CPU generator gives the same numbers on any target device).
    gen_device = generator.device if generator is not None else (device or "cpu")
    fn = torch.rand if kind == "rand" else torch.randn
    return fn(n, generator=generator, device=gen_device, dtype=torch.float32).to(device or gen_device)


def sample_timesteps(n: int, schedule: str = "logit_tan", generator: torch.Generator | None = None,
                     device=None, *, mean: float = 0.0, std: float = 1.0) -> torch.Tensor:
    """n training timesteps in [0, 1] (float32, shape (n,)). ``mean``/``std`` are for logit_normal."""
    if schedule == "logit_tan":
        a = _draw("rand", n, generator, device) * (math.pi / 2)  # (n,)
        s, c = a.sin(), a.cos()
        return s / (s + c)
    if schedule == "uniform":
        return _draw("rand", n, generator, device)
    if schedule == "logit_normal":
        return torch.sigmoid(mean + std * _draw("randn", n, generator, device))
    raise ValueError(f"unknown timestep schedule {schedule!r}; expected one of {SCHEDULES}")


def logit_tan_cdf(t: np.ndarray | float) -> np.ndarray:
    """P(T <= t) for the logit-tan schedule: u = (2 / pi) atan(t / (1 - t)) (for tests / plots)."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    return (2.0 / np.pi) * np.arctan2(t, 1.0 - t)
