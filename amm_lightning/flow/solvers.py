"""ODE samplers for the rectified flow (paper "Inference": 64 uniform steps from noise to data).

The state follows dx/dt = -v(x, t) (v = Z - eps is what the network predicts), integrated from
t = t_start (1, noise) to t = t_end (0, data) on a uniform grid of ``steps`` intervals:

    euler     x' = x + dt v(x, t)                                        1 evaluation / step
    midpoint  x' = x + dt v(x + dt/2 v(x, t), t - dt/2)                  2 evaluations / step
    heun      x~ = x + dt v(x, t);  x' = x + dt/2 (v(x, t) + v(x~, t - dt))   2 evaluations / step

with dt = t - t_next > 0 (one Euler step of size 1 from x = eps with v = Z - eps lands on Z).
The samplers know nothing of chunks: the latent may have any shape, so any number of chunks
works (48 frames = 3 chunks although training saw 1, 2, 4).
"""

from __future__ import annotations

from typing import Callable

import torch

SOLVERS = ("euler", "midpoint", "heun")

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x (B, ...), t (B,)) -> v (B, ...)


def time_grid(steps: int, t_start: float = 1.0, t_end: float = 0.0) -> torch.Tensor:
    """The steps + 1 uniform times from t_start to t_end (float64 on CPU)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return torch.linspace(t_start, t_end, steps + 1, dtype=torch.float64)


def sample_noise(shape, seed: int | None = None, generator: torch.Generator | None = None,
                 device=None, dtype=torch.float32) -> torch.Tensor:
    """Standard normal noise of ``shape``. With a seed (or a CPU generator) it is drawn on the CPU
    and moved, so the same seed gives the same noise on every device."""
    if generator is None and seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    gen_device = generator.device if generator is not None else (device or "cpu")
    return torch.randn(tuple(shape), generator=generator, device=gen_device, dtype=torch.float32).to(
        device=device or gen_device, dtype=dtype)


@torch.no_grad()
def sample_ode(velocity_fn: VelocityFn, noise: torch.Tensor, steps: int = 64, method: str = "euler",
               t_start: float = 1.0, t_end: float = 0.0, callback: Callable | None = None) -> torch.Tensor:
    """Integrate from ``noise`` at t_start to t_end; returns x at t_end (same shape/dtype as noise).

    velocity_fn(x, t) gets x (B, ...) and t (B,) float32 and returns v (B, ...). The state is
    kept in float32 whatever the network's dtype. ``callback(i, t, x)`` is called after each step."""
    if method not in SOLVERS:
        raise ValueError(f"unknown ODE sampler {method!r}; expected one of {SOLVERS}")
    B = noise.shape[0]
    ts = time_grid(steps, t_start, t_end).tolist()
    x = noise.float()

    def v_at(x_, t_: float) -> torch.Tensor:
        tt = torch.full((B,), t_, dtype=torch.float32, device=x_.device)
        return velocity_fn(x_, tt).float()

    for i in range(steps):
        t, t_next = ts[i], ts[i + 1]
        dt = t - t_next  # > 0 when going from noise to data
        v1 = v_at(x, t)
        if method == "euler":
            x = x + dt * v1
        elif method == "midpoint":
            x = x + dt * v_at(x + 0.5 * dt * v1, t - 0.5 * dt)
        else:  # heun
            v2 = v_at(x + dt * v1, t_next)
            x = x + 0.5 * dt * (v1 + v2)
        if callback is not None:
            callback(i, t_next, x)
    return x.to(noise.dtype)
