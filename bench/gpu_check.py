"""The timing half of bench/gpu_check.sh: one table of what a GPU machine needs to show.

    python bench/gpu_check.py --device cuda            # the real check (bench/gpu_check.sh)
    python bench/gpu_check.py --device cpu --tiny      # smoke mode: tiny sizes, seconds on a CPU

Rows (each has its own try: a failing row says FAIL and why, the others still run; exit 1 if any
failed):
  vae step      DyMeshVAE-Flex train step (forward + loss + backward + AdamW), paper preset, B=2,
                16 frames, fp32 and bf16 autocast, 4,096 and 8,192 vertices: ms per step, peak MiB
  plta flex     PLTA block forward + backward with plta_impl="flex" (FlexAttention) against the
                dense formula on the same plan: max relative error of output and gradients, ms
                each (CUDA only: FlexAttention has no CPU backward)
  sgtt sample   animate() with the base SGTT + paper VAE (untrained weights: timings depend on
                the sizes only; a precomputed-text encoder), 16 / 32 / 64 frames: ms per CFG
                step and the whole sample at 64 steps (extrapolated from --sample-steps)
  50K forward   VAE encode + decode (no grad) of a 50,000-vertex mesh: topology plan and forward
                seconds, peak MiB
--tiny shrinks every size (tiny presets, hundreds of vertices, 2,000 instead of 50,000) so the
script itself is checked on a CPU by a fast test (tests/test_gpu_check_smoke.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

ROWS: list[tuple[str, str, str, str]] = []  # (check, config, result, note)


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _peak_mib(device) -> str:
    if torch.device(device).type != "cuda":
        return "-"
    return f"{torch.cuda.max_memory_allocated() / 2 ** 20:.0f}"


def _reset_peak(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def row(check: str, config: str, fn) -> None:
    """Run one check; record its result or FAIL with the one-line reason."""
    t = time.perf_counter()
    try:
        result, note = fn()
    except Exception as e:  # a row that fails must not stop the table
        result, note = "FAIL", f"{type(e).__name__}: {' '.join(str(e).split())[:120]}"
    ROWS.append((check, config, result, f"{note} [{time.perf_counter() - t:.1f} s]"))
    print(f"  {check:<12} {config:<30} {result:<28} {note}", flush=True)


def _vae(preset: str, tiny: bool, device, **kw):
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

    size = dict(preset="tiny", width=32, num_heads=2, dec_blocks=2) if tiny else dict(preset=preset)
    return DyMeshVAEFlex(**size, **kw).to(device)


def _batch(n: int, B: int, T: int, device):
    from vae_bench import grid_mesh, make_batch

    v, f = grid_mesh(n)
    return {k: x.to(device) for k, x in make_batch(v, f, B, T).items()}


def vae_step(n: int, dtype: str, args) -> tuple[str, str]:
    from amm_lightning.modules.losses import gaussian_kl

    dev = args.device
    torch.manual_seed(0)
    net = _vae("paper", args.tiny, dev)
    b = _batch(n, 2, 16, dev)
    plan = net.plta_plan(b["vertex_mask"].cpu(), b["edge_index"].cpu()).to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4)
    _reset_peak(dev)
    times, losses = [], []
    for i in range(args.repeats + 1):  # the first step warms up (kernels, allocator)
        _sync(dev)
        t = time.perf_counter()
        with torch.autocast(torch.device(dev).type, dtype=torch.bfloat16, enabled=dtype == "bf16"):
            out = net(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"], plan=plan)
            kl = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask, reduction="mean")
            loss = (out.vertices_rec.float() - b["vertices"]).norm(dim=-1).mean() + 1e-6 * kl.mean()
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        _sync(dev)
        times.append(time.perf_counter() - t)
        losses.append(loss.item())
    if not all(map(lambda x: x == x and abs(x) < 1e6, losses)):
        raise FloatingPointError(f"loss not finite: {losses}")
    return f"{1e3 * min(times[1:]):.1f} ms/step", f"peak {_peak_mib(dev)} MiB, PLTA {plan.mode}, loss {losses[-1]:.4f}"


def plta_flex(args) -> tuple[str, str]:
    from amm_lightning.geometry import one_ring_edges
    from amm_lightning.models.hop_bands import hop_bands
    from amm_lightning.models.plta import PLTABlock
    from amm_lightning.models.topology import build_plan
    from vae_bench import grid_mesh

    dev = args.device
    if torch.device(dev).type != "cuda":
        return "n/a", "FlexAttention has no CPU backward (tests/models/test_plta.py checks the CPU forward)"
    n = 512 if args.tiny else 4096
    v, f = grid_mesh(n)
    hb = hop_bands(torch.from_numpy(one_ring_edges(f, n)), n, 4)
    mask = torch.ones(1, n, dtype=torch.bool)
    torch.manual_seed(0)
    blk = PLTABlock(64, 2.0, num_heads=1, l_hop=4, gamma=0.5).to(dev)
    x = torch.randn(1, n, 64, device=dev)
    w = torch.randn_like(x)
    res = {}
    for mode in ("dense", "flex"):
        plan = build_plan(hb, mask, mode, skip_far=False).to(dev)
        ms = []
        for _ in range(args.repeats + 1):
            blk.zero_grad()
            xi = x.clone().requires_grad_(True)
            _sync(dev)
            t = time.perf_counter()
            out = blk(xi, plan)
            (out * w).sum().backward()
            _sync(dev)
            ms.append(1e3 * (time.perf_counter() - t))
        res[mode] = (min(ms[1:]), [out.detach(), xi.grad] + [p.grad.clone() for p in blk.parameters()])
    err = max(float((a - b).abs().max() / max(a.abs().max().item(), 1e-12))
              for a, b in zip(res["dense"][1], res["flex"][1]))
    if err > 1e-3:
        raise AssertionError(f"flex differs from the dense formula: max relative error {err:.2e}")
    return f"flex {res['flex'][0]:.1f} ms, dense {res['dense'][0]:.1f} ms", f"N={n}, max rel. err {err:.1e}"


def _sampler(args):
    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS
    from amm_lightning.models.text_encoder import build_text_encoder

    torch.manual_seed(0)
    sgtt = SGTT(**SGTT_PRESETS["tiny" if args.tiny else "base"], text_dim=384).to(args.device).eval()
    with torch.no_grad():
        sgtt.final.linear.weight.normal_(0.0, 0.02)  # a fresh SGTT outputs 0: make it move
    vae = _vae("paper", args.tiny, args.device).eval()
    return sgtt, vae, build_text_encoder("precomputed", dim=384, source="gpu_check", device=args.device)


class _Text:
    """The precomputed encoder fed with fixed random states for any prompt (no model needed)."""

    def __init__(self, enc, length: int = 12):
        self.enc, self.length = enc, length

    def __call__(self, prompts):
        g = torch.Generator().manual_seed(0)
        return self.enc(torch.randn(len(prompts), self.length, 384, generator=g))

    def null(self, batch_size: int):
        return self.enc.null(batch_size)


def sgtt_sample(frames: int, nets, args) -> tuple[str, str]:
    import trimesh

    from amm_lightning.animate import animate

    sgtt, vae, enc = nets
    sphere = trimesh.creation.icosphere(subdivisions=3 if args.tiny else 5)  # 642 / 10,242 vertices
    v, f = sphere.vertices.astype("float32"), sphere.faces
    stats = {k: {"mean": [0.0] * 32, "std": [1.0] * 32} for k in ("vertex", "traj")}
    calls = []
    orig = sgtt.forward

    def timed(*a, **k):
        _sync(args.device)
        t = time.perf_counter()
        out = orig(*a, **k)
        _sync(args.device)
        calls.append(time.perf_counter() - t)
        return out
    sgtt.forward = timed
    try:
        _sync(args.device)
        t = time.perf_counter()
        out = animate(vae, sgtt, _Text(enc), v, f, "a sphere bounces", frames, latent_stats=stats,
                      steps=args.sample_steps, device=args.device)
        _sync(args.device)
        total = time.perf_counter() - t
    finally:
        sgtt.forward = orig
    if not torch.isfinite(out).all():
        raise FloatingPointError("sampled vertices are not finite")
    step = min(calls[1:] or calls)
    at64 = total - sum(calls) + 64 * step
    return f"{1e3 * step:.1f} ms/CFG step", f"{len(v)} vertices, 64 steps ~{at64:.1f} s (measured {args.sample_steps})"


def forward_50k(args) -> tuple[str, str]:
    dev = args.device
    n = 2000 if args.tiny else 50_000
    torch.manual_seed(0)
    net = _vae("paper", args.tiny, dev).eval()
    b = _batch(n, 1, 16, dev)
    t = time.perf_counter()
    plan = net.plta_plan(b["vertex_mask"].cpu(), b["edge_index"].cpu()).to(dev)
    t_plan = time.perf_counter() - t
    _reset_peak(dev)
    with torch.no_grad():
        for i in range(2):  # the second pass is timed
            _sync(dev)
            t = time.perf_counter()
            enc = net.encode(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"], plan=plan)
            traj = net.decode(enc, enc.mu, 16)
            _sync(dev)
            t_fwd = time.perf_counter() - t
    if not torch.isfinite(traj).all():
        raise FloatingPointError("decoded trajectory is not finite")
    return f"{t_fwd:.2f} s forward", f"N={n}, plan {t_plan:.1f} s (CPU), PLTA {plan.mode}, peak {_peak_mib(dev)} MiB"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--tiny", action="store_true", help="smoke mode: tiny sizes (CPU, seconds)")
    p.add_argument("--repeats", type=int, default=3, help="timed repetitions after a warm-up")
    p.add_argument("--sample-steps", type=int, default=8, help="ODE steps sampled (64-step time extrapolated)")
    args = p.parse_args(argv)
    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        print("gpu_check: error: --device cuda but torch.cuda.is_available() is False "
              f"(torch {torch.__version__}); install a CUDA torch wheel", file=sys.stderr)
        return 2
    name = torch.cuda.get_device_name() if torch.device(args.device).type == "cuda" else "cpu"
    print(f"gpu_check: torch {torch.__version__}, device {args.device} ({name}){', tiny sizes' if args.tiny else ''}")
    sizes = (256, 512) if args.tiny else (4096, 8192)
    for n in sizes:
        for dtype in ("fp32", "bf16"):
            row("vae step", f"N={n} B=2 T=16 {dtype}", lambda n=n, dtype=dtype: vae_step(n, dtype, args))
    row("plta flex", "fwd+bwd vs dense", lambda: plta_flex(args))
    try:
        nets = _sampler(args)
    except Exception as e:
        nets = e
    for frames in (16, 32, 64):
        fn = (lambda: (_ for _ in ()).throw(nets)) if isinstance(nets, Exception) else \
            (lambda frames=frames: sgtt_sample(frames, nets, args))
        row("sgtt sample", f"{'tiny' if args.tiny else 'base'} {frames} frames", fn)
    row("50K forward", "paper VAE, no grad" if not args.tiny else "tiny VAE, 2K vertices", lambda: forward_50k(args))
    print("\n" + "\n".join(f"{c:<12} | {cfg:<30} | {r:<28} | {note}" for c, cfg, r, note in ROWS))
    failed = [r for r in ROWS if r[2] == "FAIL"]
    print(f"\ngpu_check: {len(ROWS) - len(failed)} of {len(ROWS)} rows ok" + (f", {len(failed)} FAILED" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
