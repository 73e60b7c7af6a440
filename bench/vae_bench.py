"""DyMeshVAE-Flex CPU benchmark: train-step time (forward + backward + AdamW) and peak RSS.

    python bench/vae_bench.py --n 4096 --batch 2 --frames 16 --steps 3
    python bench/vae_bench.py --n 50000 --batch 1 --frames 16 --forward-only

The mesh is a triangulated grid cropped to --n vertices (or --mesh dragon: the real
static dragon, 8,160 welded vertices). Hop bands depend only on the mesh, so they are
timed separately ("hop") from the network step; pass --hop-in-step to recompute them
inside every step as the model does when the loader does not precompute them.
Peak RSS is the process high-water mark (VmHWM), so run one configuration per process.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import sys

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from amm_lightning.geometry import one_ring_edges, vertex_normals_np
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def grid_mesh(n: int):
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    yy, xx = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    v = np.stack([xx.ravel() / cols - 0.5, yy.ravel() / cols - 0.5, np.zeros(rows * cols)], 1)
    v[:, 2] = 0.05 * np.sin(6 * v[:, 0]) * np.cos(5 * v[:, 1])
    i = (yy[:-1, :-1] * cols + xx[:-1, :-1]).ravel()
    f = np.concatenate([np.stack([i, i + 1, i + cols], 1), np.stack([i + 1, i + cols + 1, i + cols], 1)])
    f = f[(f < n).all(1)]
    return v[:n].astype(np.float32), f


def dragon_mesh():
    import trimesh

    path = Path(__file__).resolve().parents[1].parent / "shared/data/real/static/dragon.glb"
    m = trimesh.load(path, force="mesh", process=False)
    v, inv = np.unique(np.asarray(m.vertices), axis=0, return_inverse=True)
    f = inv.reshape(-1)[np.asarray(m.faces)]
    v = (v - v.mean(0)) / (np.abs(v - v.mean(0)).max() * 2)
    return v.astype(np.float32), f


def make_batch(v, f, B, T):
    N = len(v)
    e = torch.from_numpy(one_ring_edges(f, N))
    v0 = torch.from_numpy(v)
    t = torch.linspace(0, 1, T)[:, None, None]
    verts = (v0 + 0.05 * torch.sin(4 * t + 3 * v0)).unsqueeze(0).repeat(B, 1, 1, 1)
    return dict(vertices=verts, vertex_mask=torch.ones(B, N, dtype=torch.bool),
                edge_index=torch.cat([e + b * N for b in range(B)], 1),
                normals=torch.from_numpy(vertex_normals_np(v, f)).unsqueeze(0).repeat(B, 1, 1))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--forward-only", action="store_true")
    p.add_argument("--preset", default="paper")
    p.add_argument("--plta-impl", default="auto")
    p.add_argument("--mesh", default="grid", choices=["grid", "dragon"])
    p.add_argument("--hop-in-step", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--ckpt", action="store_true", help="gradient checkpointing on")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    v, f = dragon_mesh() if a.mesh == "dragon" else grid_mesh(a.n)
    N = len(v)
    batch = make_batch(v, f, a.batch, a.frames)
    net = DyMeshVAEFlex(a.preset, plta_impl=a.plta_impl, grad_checkpoint=a.ckpt)
    nparam = sum(p.numel() for p in net.parameters())
    t0 = time.perf_counter()
    hop = net.compute_hop_bands(batch["edge_index"], a.batch * N)
    t_hop = time.perf_counter() - t0
    print(f"load average {open('/proc/loadavg').read().split()[0]}")
    print(f"mesh={a.mesh} N={N} B={a.batch} T={a.frames} preset={a.preset} params={nparam / 1e6:.2f}M "
          f"plta_impl={a.plta_impl} hop_pairs/vertex={hop.num_pairs / (a.batch * N):.0f} hop={t_hop:.2f}s")
    kw = dict(normals=batch["normals"], hop=None if a.hop_in_step else hop)
    args = (batch["vertices"], batch["vertex_mask"], batch["edge_index"])
    times, cpu = [], []
    if a.forward_only:
        net.eval()
        for _ in range(max(1, a.steps)):
            t0, c0 = time.perf_counter(), time.process_time()
            with torch.no_grad():
                out = net(*args, sample_posterior=False, **kw)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        assert torch.isfinite(out.traj_rec).all()
        print(f"forward-only: {np.mean(times):.2f}s/iter (min {np.min(times):.2f}, CPU {np.min(cpu):.2f}s) "
              f"peak RSS {peak_rss_mb():.0f} MB  tokens={out.token_mask.shape[1]}")
        return
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4)
    net.train()
    for i in range(a.steps + 1):  # first step is warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        out = net(*args, **kw)
        loss = (out.vertices_rec - batch["vertices"]).square().mean() + 1e-6 * net.kl_loss(out).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    print("per-step wall:", " ".join(f"{t:.2f}" for t in times), " CPU:", " ".join(f"{c:.2f}" for c in cpu))
    print(f"train step: {np.mean(times):.2f}s (min {np.min(times):.2f}, {a.steps} steps after warm-up; "
          f"process CPU {np.min(cpu):.2f}s over {a.threads} threads) "
          f"peak RSS {peak_rss_mb():.0f} MB  loss={loss.item():.4g}")


if __name__ == "__main__":
    main()
