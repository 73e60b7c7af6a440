"""DyMeshVAE-Flex CPU benchmark: train-step time (forward + backward + AdamW) and peak RSS.

    python bench/vae_bench.py --n 4096 --batch 2 --frames 16 --steps 3
    python bench/vae_bench.py --n 50000 --batch 1 --frames 16 --forward-only

The mesh is a triangulated grid cropped to --n vertices (or --mesh dragon: the real
static dragon, 8,160 welded vertices). Hop bands and the sparse PLTA layout depend only on the
mesh: the model caches them per sample topology (TOPOLOGY_CACHE), so they are timed
separately ("topology") from the network step; --hop-in-step clears the cache before
every step (cold topology, e.g. a stream of never-seen meshes).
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
from amm_lightning.modules.losses import gaussian_kl
from amm_lightning.models.topology import TOPOLOGY_CACHE
from amm_lightning.models.hop_bands import hop_bands
from amm_lightning.utils.cpu_memory import set_mmap_threshold
from bench_utils import gemm_gflops, peak_rss_mb  # noqa: E402  (bench/ is on sys.path)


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


def build_parser() -> argparse.ArgumentParser:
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
    p.add_argument("--ckpt", default="off", choices=["off", "all", "decoder"], help="gradient checkpointing")
    p.add_argument("--mmap-threshold-mb", type=float, default=None,
                   help="fix glibc's mmap threshold (the train.py key malloc_mmap_threshold_mb)")
    return p


def main():
    a = build_parser().parse_args()
    set_mmap_threshold(a.mmap_threshold_mb)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    v, f = dragon_mesh() if a.mesh == "dragon" else grid_mesh(a.n)
    N = len(v)
    batch = make_batch(v, f, a.batch, a.frames)
    net = DyMeshVAEFlex(a.preset, plta_impl=a.plta_impl, grad_checkpoint={"off": False, "all": True, "decoder": "decoder"}[a.ckpt])
    nparam = sum(p.numel() for p in net.parameters())
    print(f"load average {open('/proc/loadavg').read().split()[0]}, {gemm_gflops():.0f} GFLOPS fp32 GEMM "
          f"(this VM's speed drifts; compare runs at similar GEMM rates)")
    # topology analysis, once per mesh (then served from the model's TOPOLOGY_CACHE): the
    # per-sample plan (hop bands + sparse layout); the bands alone are timed after the steps
    t0 = time.perf_counter()
    plan = net.plta_plan(batch["vertex_mask"], batch["edge_index"]) if len(net.plta) else None
    t_topo = time.perf_counter() - t0
    desc = "" if plan is None else f"plta={plan.mode} work={plan.work / (a.batch * N * N):.3f}xdense "
    print(f"mesh={a.mesh} N={N} B={a.batch} T={a.frames} preset={a.preset} params={nparam / 1e6:.2f}M "
          f"plta_impl={a.plta_impl} mmap_threshold={a.mmap_threshold_mb} MB {desc}"
          f"topology (bands + plan, all samples, cached) {t_topo:.2f}s")
    del plan  # the bench keeps nothing the model does not (the model caches what it needs)

    def report_hop_bands():
        t0 = time.perf_counter()
        hop = hop_bands(torch.from_numpy(one_ring_edges(f, N)), N, net.l_hop)
        print(f"hop bands alone (one sample): {time.perf_counter() - t0:.2f}s, "
              f"{hop.num_pairs / N:.0f} pairs/vertex")

    kw = dict(normals=batch["normals"])
    args = (batch["vertices"], batch["vertex_mask"], batch["edge_index"])
    times, cpu = [], []
    if a.forward_only:
        net.eval()
        for _ in range(max(1, a.steps)):
            if a.hop_in_step:
                TOPOLOGY_CACHE.clear()
            with torch.no_grad():
                t0, c0 = time.perf_counter(), time.process_time()
                enc = net.encode(*args, **kw)
                t1 = time.perf_counter()
                traj = net.decode(enc, enc.mu, a.frames)
                t2 = time.perf_counter()
            times.append(t2 - t0)
            cpu.append(time.process_time() - c0)
            print(f"  encode {t1 - t0:.2f}s  decode {t2 - t1:.2f}s")
        assert torch.isfinite(traj).all()
        print(f"forward-only: {np.mean(times):.2f}s/iter (min {np.min(times):.2f}, CPU {np.min(cpu):.2f}s) "
              f"peak RSS {peak_rss_mb():.0f} MB  tokens={enc.shape.token_mask.shape[1]}")
        report_hop_bands()
        return
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4)
    net.train()
    for i in range(a.steps + 1):  # first step is warm-up
        if a.hop_in_step:
            TOPOLOGY_CACHE.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        out = net(*args, **kw)
        kl = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask)
        loss = (out.vertices_rec - batch["vertices"]).square().mean() + 1e-6 * kl.mean()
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
    report_hop_bands()


if __name__ == "__main__":
    main()
