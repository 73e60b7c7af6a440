"""DyMeshVAE-Flex vs the official conference DyMeshVAE: train-step time and peak RSS, one run.

    git clone https://github.com/JarrentWu1031/AnimateAnyMesh /path/to/AnimateAnyMesh
    pip install -e ".[compare]"                         # einops: the official model imports it
    python bench/official_compare.py --official-repo /path/to/AnimateAnyMesh
    python bench/official_compare.py --official-repo ... --cases grid4096x2   # one case
    python bench/official_compare.py --official-repo ... --ours plta_mlp=false  # ours in the paper's form
    python bench/official_compare.py --official-repo ... --rounds 3   # alternate the two 3 times: median ratio

Both models train on the same mesh and motion, fp32 (``--dtype bf16``: both under CPU
bf16 autocast), AdamW (lr 2e-4), 16 frames, one
process per (model, case) so that peak RSS (VmHWM) is the model's own. Timed: forward +
loss + backward + optimizer step, after one warm-up step; what depends on the mesh only is
built once before timing for both (ours: the topology plan that the loader workers build;
official: the dense 1-ring adjacency its training loop builds per batch). Losses are the
conference code's: mean L2 distance per vertex + 1e-6 x the KL mean. This VM's speed drifts by up to
1.5x within an hour, so ``--rounds R`` runs ours, official, ours, official ... R times each and reports
the ratio of the two medians next to each round's own ratio (each round: the two processes back to back).

The official model runs from the given checkout (networks/dymeshvae.py, its
defaults: 8 encoder + 8 decoder blocks, width 256, 512 trajectory tokens). It needs
pytorch3d only for ``sample_farthest_points``; when pytorch3d is not importable (CPU
machines), this script provides that one function, backed by this repo's batched
feature FPS (amm_lightning.models.fps), so neither side pays for a slow FPS.
Its attention calls request CUDA kernels only (``sdp_kernel(enable_math=False)``); the
script makes that context a no-op so SDPA picks a CPU kernel. Nothing of the official code
is copied here; the script imports the checkout.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from bench_utils import parse_fields  # noqa: E402  (bench/ is on sys.path)

CASES = {  # name -> (mesh, N for the grid, batch)
    "grid4096x2": ("grid", 4096, 2),
    "dragon x1": ("dragon", 0, 1),
}


def _fps_stub() -> types.ModuleType:
    """A ``pytorch3d.ops`` stand-in with the one function the official VAE calls."""
    import torch

    from amm_lightning.models.fps import farthest_point_sampling

    def sample_farthest_points(points, lengths=None, K=50, random_start_point=False):
        B, N, _ = points.shape
        lengths = torch.full((B,), N, dtype=torch.long) if lengths is None else lengths
        mask = torch.arange(N, device=points.device)[None] < lengths[:, None]
        idx, tmask = farthest_point_sampling(points, mask, count=int(K))
        idx = torch.where(tmask, idx, torch.full_like(idx, -1))  # pytorch3d pads with -1
        return points.gather(1, idx.clamp(min=0)[..., None].expand(-1, -1, points.shape[-1])), idx

    ops = types.ModuleType("pytorch3d.ops")
    ops.sample_farthest_points = sample_farthest_points
    pkg = types.ModuleType("pytorch3d")
    pkg.ops = ops
    return pkg


def worker(model: str, case: str, steps: int, threads: int, official_repo: str | None, dtype: str,
           ours: dict | None = None) -> dict:
    import numpy as np
    import torch

    from bench_utils import gemm_gflops, peak_rss_mb
    from vae_bench import dragon_mesh, grid_mesh, make_batch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    mesh, n, B = CASES[case]
    v, f = dragon_mesh() if mesh == "dragon" else grid_mesh(n)
    N = len(v)
    batch = make_batch(v, f, B, 16)
    verts, vm = batch["vertices"], batch["vertex_mask"]

    def l2_loss(rec):  # mean L2 distance per vertex and frame (every vertex is real here)
        return (rec.float() - verts).norm(dim=-1).mean()

    if model == "ours":
        from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
        from amm_lightning.modules.losses import gaussian_kl

        net = DyMeshVAEFlex("paper", **(ours or {}))
        plan = net.plta_plan(vm, batch["edge_index"])  # what a loader worker hands over

        def step_loss():
            out = net(verts, vm, batch["edge_index"], normals=batch["normals"], plan=plan)
            kl = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask)
            return l2_loss(out.vertices_rec) + 1e-6 * kl.mean()
        desc = f"PLTA {plan.mode}" + "".join(f", {k}={v}" for k, v in (ours or {}).items())
    else:
        if official_repo is None:
            raise SystemExit("official_compare: --official-repo is required for the official model")
        try:
            import pytorch3d.ops  # noqa: F401
        except ImportError:
            stub = _fps_stub()
            sys.modules["pytorch3d"], sys.modules["pytorch3d.ops"] = stub, stub.ops
        # its attention calls run inside torch.backends.cuda.sdp_kernel(enable_math=False), a
        # CUDA kernel choice; on CPU that leaves no kernel for the Sync attention's wider values,
        # so the CPU port lets SDPA choose (the one change this bench makes to its behaviour)
        import contextlib

        torch.backends.cuda.sdp_kernel = lambda *args, **kw: contextlib.nullcontext()
        sys.path.insert(0, official_repo)
        try:
            from networks.dymeshvae import DyMeshVAE
        except ImportError as e:
            raise SystemExit(f"official_compare: cannot import networks.dymeshvae from {official_repo}: {e} "
                             f"(pip install einops)")
        net = DyMeshVAE(T=16, output_dim=48)
        # dense 1-ring adjacency with self loops, (B, N, N) float (log(adj + 1e-9) inside)
        e = batch["edge_index"]
        adj = torch.zeros(B, N, N)  # built in place: no (B N)^2 temporary in the measured peak RSS
        adj[e[0] // N, e[0] % N, e[1] % N] = 1.0  # collate's edges never cross samples
        adj[:, torch.arange(N), torch.arange(N)] = 1.0

        def step_loss():
            out = net(verts, verts[:, 0], valid_mask=vm, adj_matrix=adj)
            return l2_loss(out["recon_pc"]) + 1e-6 * out["kl_temp"].mean()
        desc = "dense 1-ring mask"
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4)
    net.train()
    times = []
    for i in range(steps + 1):  # step 0 is the warm-up
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bf16"):
            loss = step_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    return dict(model=model, case=case, N=N, B=B, params_m=sum(p.numel() for p in net.parameters()) / 1e6,
                step_s=float(np.mean(times)), step_min_s=float(np.min(times)), peak_rss_mb=peak_rss_mb(),
                gemm_gflops=gemm_gflops(), note=desc, loss=loss.item())


def _run_worker(model: str, case: str, a) -> dict | None:
    """One (model, case) in its own process -> its RESULT record, or None (the failure printed)."""
    cmd = [sys.executable, __file__, "--worker", model, case, "--steps", str(a.steps),
           "--threads", str(a.threads), "--dtype", a.dtype, "--official-repo", str(Path(a.official_repo).resolve()),
           *(["--ours", *a.ours] if a.ours else [])]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        print(f"official_compare: {model} / {case} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}",
              file=sys.stderr)
        return None
    return json.loads(lines[-1][7:])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--official-repo", default=os.environ.get("AMM_OFFICIAL_REPO"),
                   help="checkout of JarrentWu1031/AnimateAnyMesh (or env AMM_OFFICIAL_REPO)")
    p.add_argument("--cases", nargs="*", default=list(CASES), help=f"of {list(CASES)}")
    p.add_argument("--steps", type=int, default=3, help="timed steps per model and case")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"],
                   help="bf16: both models under torch.autocast(cpu, bfloat16) (weights and AdamW stay fp32)")
    p.add_argument("--ours", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="DyMeshVAEConfig fields for our model on top of the paper preset (e.g. plta_mlp=false)")
    p.add_argument("--rounds", type=int, default=1, help="alternate ours / official this many times per case")
    p.add_argument("--worker", nargs=2, metavar=("MODEL", "CASE"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.worker:
        print("RESULT " + json.dumps(worker(a.worker[0], a.worker[1], a.steps, a.threads, a.official_repo, a.dtype,
                                            parse_fields(a.ours, "official_compare: --ours"))))
        return 0
    if not a.official_repo or not (Path(a.official_repo) / "networks" / "dymeshvae.py").is_file():
        print(f"official_compare: error: --official-repo {a.official_repo!r} has no networks/dymeshvae.py "
              f"(clone JarrentWu1031/AnimateAnyMesh)", file=sys.stderr)
        return 2
    parse_fields(a.ours, "official_compare: --ours")  # a malformed --ours fails here, before any model runs
    unknown = [c for c in a.cases if c not in CASES]
    if unknown:
        p.error(f"unknown cases {unknown}; choose from {list(CASES)}")
    print(f"load average {open('/proc/loadavg').read().split()[0]}, {a.threads} threads, {a.dtype}, AdamW", flush=True)
    if a.rounds < 1:
        p.error("--rounds must be >= 1")
    rows = []
    for case in a.cases:
        for rnd in range(a.rounds):
            for model in ("ours", "official"):
                r = _run_worker(model, case, a)
                if r is None:
                    return 1
                rows.append({**r, "round": rnd})
                print(f"  {case:11s} {model:8s} {r['step_s']:.2f} s/step (min {r['step_min_s']:.2f}), "
                      f"peak RSS {r['peak_rss_mb']:.0f} MB, {r['params_m']:.2f}M params, {r['note']}, "
                      f"GEMM {r['gemm_gflops']:.0f} GFLOPS", flush=True)
    print("\n| case | N | B | ours s/step | official s/step | ratio | per round | ours peak RSS | official peak RSS |")
    print("|---|---|---|---|---|---|---|---|---|")
    for case in a.cases:
        mine, theirs = ([x for x in rows if x["case"] == case and x["model"] == m] for m in ("ours", "official"))
        o, r = statistics.median(x["step_s"] for x in mine), statistics.median(x["step_s"] for x in theirs)
        pairs = " ".join(f"{x['step_s'] / y['step_s']:.2f}" for x, y in zip(mine, theirs))
        print(f"| {case} | {mine[0]['N']:,} | {mine[0]['B']} | {o:.2f} | {r:.2f} | {o / r:.2f} | {pairs} | "
              f"{max(x['peak_rss_mb'] for x in mine) / 1024:.2f} GB | {max(x['peak_rss_mb'] for x in theirs) / 1024:.2f} GB |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
