"""SGTT CPU benchmark: (a) flow sampling time, (b) one training step (AdamW) and its peak RSS.

    python bench/sgtt_bench.py                         # both parts, tiny + base, 16/32/64 frames
    python bench/sgtt_bench.py --part train --batch 8 --tokens 512
    python bench/sgtt_bench.py --part sample --presets base --frames 64 --measure-steps 2

(a) Only the flow part of animate(): `steps` ODE steps (default 64, Euler) where each step is one
    guided velocity evaluation, i.e. ONE SGTT call on the batch [conditional; null] (2 samples).
    Untrained weights (timing only; the zero-init output head is randomised so nothing is
    short-circuited). Tokens n = min(N, max(512, N / 8)) = 1250 for N = 10,000 vertices,
    C = ceil(frames / 16) chunks, 77 text tokens of width 384 (MiniLM shape, random states, 8 real).
    Networks too slow for 64 full steps on CPU are timed over --measure-steps steps (after one
    warm-up step) and the 64-step figure is that per-step time x 64; the output says which.
    VAE encode / decode are not included (animate() times the full split).
(b) forward + backward + AdamW step at --batch (8) on --tokens (512) tokens and --train-frames (16 =
    1 chunk), a random batch, logit-tan t, CFG dropout 0.1. Peak RSS is the process high-water mark
    (VmHWM), so part (b) runs first and its figure is printed before part (a) allocates anything.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from amm_lightning.flow import (cfg_dropout, flow_loss, guided_velocity, interpolate, sample_noise,
                                sample_ode, sample_timesteps, velocity_target)
from amm_lightning.models.sgtt import SGTT
from bench_utils import gemm_gflops, peak_rss_mb  # noqa: E402  (bench/ is on sys.path)


def build(preset: str, text_dim: int, **kw) -> SGTT:
    torch.manual_seed(0)
    net = SGTT.from_preset(preset, text_dim=text_dim, **kw)
    with torch.no_grad():  # untrained but not degenerate: open the zero-init output head
        net.final.linear.weight.normal_(std=0.02)
    return net


def text_batch(B: int, L: int, D: int, real: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(B, L, dtype=torch.bool)
    mask[:, :real] = True
    return torch.randn(B, L, D, generator=g) * mask[..., None], mask


def bench_sample(preset: str, frames: int, N: int, steps: int, measure: int | None, method: str, D: int):
    n = min(N, max(512, N // 8))
    C = max(1, -(-frames // 16))
    net = build(preset, D).eval()
    text, tmask = text_batch(1, 77, D, real=8)
    null, nmask = text_batch(1, 77, D, real=2, seed=1)
    shape = sample_noise((1, n, 32), seed=2)

    def velocity(x, t):
        return guided_velocity(net, x, t, text, tmask, null, nmask, scale=3.0, shape_latent=shape)

    noise = sample_noise((1, C, n, 32), seed=3)
    with torch.inference_mode():
        if measure is None or measure >= steps:  # the real thing: all steps
            sample_ode(velocity, noise, steps=2, method=method)  # warm-up
            t0 = time.perf_counter()
            z = sample_ode(velocity, noise, steps=steps, method=method)
            total = time.perf_counter() - t0
            how = f"measured {steps} steps"
        else:  # per-step time from `measure` steps of the same grid, after one warm-up step
            sample_ode(velocity, noise, steps=1, method=method)
            t0 = time.perf_counter()
            z = sample_ode(velocity, noise, steps=measure, method=method)
            total = (time.perf_counter() - t0) / measure * steps
            how = f"{measure} steps measured, x {steps / measure:g}"
    assert torch.isfinite(z).all()
    print(f"sample  preset={preset:<5} frames={frames:>2} C={C} n={n} steps={steps} ({method}, CFG one batched call) "
          f"flow {total:8.2f} s  ({total / steps * 1e3:8.1f} ms/step; {how})  peak RSS {peak_rss_mb():.0f} MB",
          flush=True)


def bench_train(preset: str, batch: int, n: int, frames: int, steps: int, D: int, ckpt: bool):
    C = max(1, -(-frames // 16))
    net = build(preset, D, grad_checkpoint=ckpt).train()
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4, weight_decay=0.0)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(batch, C, n, 32, generator=g)
    shape = torch.randn(batch, n, 32, generator=g)
    text, tmask = text_batch(batch, 77, D, real=12)
    null, nmask = text_batch(1, 77, D, real=2, seed=1)
    params = sum(p.numel() for p in net.parameters())
    times = []
    for i in range(steps + 1):  # first step is a warm-up (allocator, AdamW state)
        t0 = time.perf_counter()
        t = sample_timesteps(batch, "logit_tan", generator=g)
        eps = torch.randn(z.shape, generator=g)
        txt, tm, _ = cfg_dropout(text, tmask, null, nmask, p=0.1, generator=g)
        v = net(interpolate(z, eps, t), t, shape, txt, text_mask=tm)
        loss = flow_loss(v, velocity_target(z, eps))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    print(f"train   preset={preset} params={params / 1e6:.1f}M batch={batch} frames={frames} C={C} n={n} "
          f"text=77 (12 real) grad_checkpoint={ckpt}: {sum(times) / len(times):.2f} s/step "
          f"(mean of {len(times)}; {', '.join(f'{x:.2f}' for x in times)})  peak RSS {peak_rss_mb():.0f} MB",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["all", "sample", "train"], default="all")
    ap.add_argument("--presets", default="tiny,base", help="sampling presets, comma separated")
    ap.add_argument("--frames", default="16,32,64")
    ap.add_argument("--vertices", type=int, default=10000)
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--method", default="euler")
    ap.add_argument("--measure-steps", type=int, default=2,
                    help="steps actually timed for presets other than tiny (0 = all)")
    ap.add_argument("--train-preset", default="base")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--tokens", type=int, default=512)
    ap.add_argument("--train-frames", type=int, default=16)
    ap.add_argument("--train-steps", type=int, default=2)
    ap.add_argument("--grad-checkpoint", action="store_true")
    ap.add_argument("--text-dim", type=int, default=384)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, fp32 GEMM {gemm_gflops(5):.0f} GFLOP/s",
          flush=True)
    if args.part in ("all", "train"):
        bench_train(args.train_preset, args.batch, args.tokens, args.train_frames, args.train_steps,
                    args.text_dim, args.grad_checkpoint)
    if args.part in ("all", "sample"):
        for preset in args.presets.split(","):
            for frames in (int(f) for f in args.frames.split(",")):
                measure = None if preset == "tiny" or args.measure_steps <= 0 else args.measure_steps
                bench_sample(preset, frames, args.vertices, args.steps, measure, args.method, args.text_dim)


if __name__ == "__main__":
    main()
