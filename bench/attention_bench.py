"""Sync attention's two CPU kernels, one call forward + backward: the fused SDPA kernel (q and k zero-padded
to the value width, as _sync_sdpa feeds it) against plain_attention (models/attention.py), per map shape.

    python bench/attention_bench.py                 # bf16 (where training picks the plain map)
    python bench/attention_bench.py --dtype fp32
    python bench/attention_bench.py --no-grad       # forward only

Shapes: the paper-size VAE's maps at 4,096 vertices x 2 and on the dragon (8,160 vertices, 1,020 tokens), 8
heads of 32; "streams" is the number of value streams sharing the map (vertex + chunks). Prints the median
of --reps calls after a warm-up, and the largest difference between the two outputs.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from amm_lightning.models.attention import plain_attention, prefers_plain_map  # noqa: E402

SHAPES = (  # name, B, Lq, Lk, value streams
    ("encoder 4,096 x 2", 2, 512, 4096, 2),
    ("encoder dragon", 1, 1020, 8160, 2),
    ("decoder self 512 x 2", 2, 512, 512, 2),
    ("decoder self dragon", 1, 1020, 1020, 2),
    ("decoder self, 64 frames", 2, 512, 512, 5),
    ("encoder, 64 frames", 2, 512, 4096, 5),
    ("decoder cross 4,096 x 2", 2, 4096, 512, 1),
    ("decoder cross, 64 frames", 2, 4096, 512, 4),
    ("2,048 x 2,048", 2, 2048, 2048, 2),
)


def fused(q, k, v, mask):
    d = q.shape[-1]
    pad = v.shape[-1] - d
    if pad:
        q, k = F.pad(q, (0, pad)), F.pad(k, (0, pad))
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :], scale=1 / math.sqrt(d))


def plain(q, k, v, mask):
    return plain_attention(q, k, v, mask, 1 / math.sqrt(q.shape[-1]))


def time_call(fn, q, k, v, mask, grad: bool, reps: int) -> tuple[float, torch.Tensor]:
    times, out = [], None
    for _ in range(reps + 1):
        leaves = [x.detach().requires_grad_(grad) for x in (q, k, v)]
        t = time.perf_counter()
        with torch.set_grad_enabled(grad):
            out = fn(*leaves, mask)
            if grad:
                out.backward(torch.ones_like(out))
        times.append(time.perf_counter() - t)
    return statistics.median(times[1:]), out.detach()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    p.add_argument("--no-grad", action="store_true", help="forward only")
    p.add_argument("--reps", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    dtype = torch.bfloat16 if a.dtype == "bf16" else torch.float32
    g = torch.Generator().manual_seed(0)
    print(f"load {open('/proc/loadavg').read().split()[0]}, {a.threads} threads, {a.dtype}, "
          f"{'forward' if a.no_grad else 'forward + backward'}")
    print("| map | entries | fused | plain | max difference | training picks |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, B, Lq, Lk, S in SHAPES:
        q, k = (torch.randn(B, 8, L, 32, generator=g).to(dtype) for L in (Lq, Lk))
        v = torch.randn(B, 8, Lk, 32 * S, generator=g).to(dtype)
        mask = torch.ones(B, Lk, dtype=torch.bool)
        mask[-1, Lk * 3 // 4:] = False  # the last sample padded
        tf, of = time_call(fused, q, k, v, mask, not a.no_grad, a.reps)
        tp, op = time_call(plain, q, k, v, mask, not a.no_grad, a.reps)
        with torch.enable_grad():
            pick = "plain" if prefers_plain_map(q, Lk) else "fused"
        print(f"| {name} | {B * 8 * Lq * Lk / 1e6:.1f}M | {1000 * tf:.1f} ms | {1000 * tp:.1f} ms | "
              f"{(of.float() - op.float()).abs().max():.1e} | {pick} |", flush=True)


if __name__ == "__main__":
    main()
