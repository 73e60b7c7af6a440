"""Where the wall time of one `amm-sample` run goes, and what one CFG step costs per part.

    python bench/profile_sampling.py --bundle exports/final/sgtt_tiny --mesh alien.glb \\
        --prompt "an alien waves" --frames 32 --steps 32 [--tokens 64 256 1024]

Three tables:
1. the real command (``python -m amm_lightning.sample ... --out X.glb --preview X.gif``) in a
   subprocess: its wall time and the stage timings it records in X_metrics.json (load_mesh,
   load_bundle, animate.{encode,text,flow,decode}, write, preview, metrics); the gap between
   wall and the recorded total is the interpreter start plus the imports at the top;
2. the same command under ``-X importtime``: seconds per top-level package imported (lightning,
   hydra or torchmetrics there mean the sampling path imports training code);
3. one CFG step (the SGTT forward on the batch [cond; null]) split into temporal attention,
   spatial attention, joint attention (its projections and the SDPA call), FFN, and the rest
   (AdaLN modulation, norms, residuals, masking, embeddings), for the mesh's token count and
   each --tokens count. Parts are timed with module hooks and a wrapper around the SDPA
   helper, so the network code measured is the one sampling runs.

Run with OMP_NUM_THREADS=1 on a shared machine and quote the load (printed first).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

STAGES = ("load_mesh", "load_bundle", "animate", "write", "preview", "metrics")  # run()'s top-level stages
HEAVY = ("lightning", "hydra", "omegaconf", "torchmetrics", "transformers", "scipy", "matplotlib", "pandas")


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "uptime n/a"


def _command(args, out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "amm_lightning.sample", "--bundle", args.bundle, "--mesh", args.mesh,
           "--prompt", args.prompt, "--frames", str(args.frames), "--steps", str(args.steps),
           "--sampler", args.sampler, "--out", str(out / "x.glb"), "-q"]
    return cmd + (["--preview", str(out / "x.gif")] if not args.no_preview else [])


def end_to_end(args) -> dict:
    """Wall seconds of the real command and the stage seconds it recorded."""
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run(_command(args, Path(tmp)), check=True)
        wall = time.perf_counter() - t
        timings = json.loads((Path(tmp) / "x_metrics.json").read_text())["timings_s"]
    return {"wall": wall, **timings}


def import_times(args) -> dict[str, float]:
    """Seconds per top-level package under -X importtime: the self time of every module,
    summed by its top-level package (so torch imported by lightning counts as torch)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = _command(args, Path(tmp))
        p = subprocess.run(cmd[:1] + ["-X", "importtime"] + cmd[1:], capture_output=True, text=True, check=True)
    per: dict[str, float] = defaultdict(float)
    for line in p.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        own, _, name = line[len("import time:"):].split("|", 2)
        if own.strip().isdigit():
            per[name.strip().split(".")[0]] += int(own) / 1e6
    return dict(per)


# ----------------------------------------------------------------------------- one CFG step

class _PartTimer:
    """Wall seconds per part of SGTT blocks: hooks on the attention / FFN modules, plus the SDPA
    helper (models.sgtt.attend) wrapped, booked to the module it runs in (joint when outside)."""

    def __init__(self, sgtt):
        import amm_lightning.models.sgtt as sgtt_mod

        self.seconds: dict[str, float] = defaultdict(float)
        self._stack: list[tuple[str, float]] = []
        self._handles = []
        self._mod, self._attend = sgtt_mod, sgtt_mod.attend
        for blk in sgtt.blocks:
            for name, part in (("attn_t", "temporal"), ("attn_s", "spatial"), ("qkv_x", "joint"),
                               ("qkv_c", "joint"), ("proj_x", "joint"), ("proj_c", "joint"),
                               ("mlp", "ffn"), ("mlp_c", "ffn")):
                if hasattr(blk, name):
                    self._hook(getattr(blk, name), part)
        timer = self

        def attend(*a, **k):
            if timer._stack:  # inside attn_t / attn_s: already booked there
                return timer._attend(*a, **k)
            t = time.perf_counter()
            try:
                return timer._attend(*a, **k)
            finally:
                timer.seconds["joint"] += time.perf_counter() - t
        sgtt_mod.attend = attend

    def _hook(self, module, part: str) -> None:
        def pre(_m, _a):
            self._stack.append((part, time.perf_counter()))

        def post(_m, _a, _o):
            p, t = self._stack.pop()
            self.seconds[p] += time.perf_counter() - t
        self._handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    def close(self) -> None:
        self._mod.attend = self._attend
        for h in self._handles:
            h.remove()


def cfg_step_parts(sgtt, tokens: int, chunks: int, text_len: int = 12, null_len: int = 2,
                   reps: int = 3) -> dict[str, float]:
    """Seconds per part of one CFG forward (batch 2: a prompt of text_len real tokens and the
    null condition), median-free mean over ``reps`` after one warm-up."""
    import torch

    torch.manual_seed(0)
    B, L = 2, max(text_len, null_len)
    z = torch.randn(B, chunks, tokens, sgtt.latent_dim)
    shape = torch.randn(B, tokens, sgtt.shape_dim)
    text = torch.randn(B, L, sgtt.text_dim)
    mask = torch.zeros(B, L, dtype=torch.bool)
    mask[0, :text_len], mask[1, :null_len] = True, True
    t = torch.full((B,), 0.5)
    run = lambda: sgtt(z, t, shape_latent=shape, text=text, text_mask=mask)  # noqa: E731
    with torch.no_grad():
        run()
        timer = _PartTimer(sgtt)
        try:
            t0 = time.perf_counter()
            for _ in range(reps):
                run()
            total = (time.perf_counter() - t0) / reps
        finally:
            timer.close()
    parts = {k: v / reps for k, v in timer.seconds.items()}
    parts["other"] = total - sum(parts.values())
    parts["total"] = total
    return parts


def mesh_tokens(bundle: str, mesh: str) -> tuple[int, object]:
    """(latent token count the VAE gives this mesh, the bundle's SGTT)."""
    from amm_lightning.animate import mesh_latents, normalise_rest
    from amm_lightning.bundles import load_sampling_bundle
    from amm_lightning.io import load_static_mesh

    b = load_sampling_bundle(bundle, text_encoder=False)
    m = load_static_mesh(mesh)
    shape, _ = mesh_latents(b["vae"].net, normalise_rest(m.vertices)[0], m.faces)
    return int(shape.token_mask.sum()), b["sgtt"]


def _row(cells, widths) -> str:
    return "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--mesh", required=True)
    p.add_argument("--prompt", default="a creature waves its arms")
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--sampler", default="euler")
    p.add_argument("--tokens", type=int, nargs="*", default=[64, 256, 1024],
                   help="token counts for the CFG-step table (besides the mesh's own)")
    p.add_argument("--no-preview", action="store_true")
    p.add_argument("--skip", nargs="*", default=[], choices=["e2e", "imports", "step"])
    args = p.parse_args(argv)
    print(f"load: {_uptime()}; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    if "e2e" not in args.skip:
        e2e = end_to_end(args)
        recorded = sum(e2e.get(k, 0.0) for k in STAGES)
        print(f"\n1. end to end: {args.mesh}, {args.frames} frames, {args.steps} {args.sampler} steps")
        print(_row(["part", "seconds"], [22, 8]))
        print(_row(["wall (subprocess)", f"{e2e['wall']:.2f}"], [22, 8]))
        print(_row(["start + top imports", f"{e2e['wall'] - recorded:.2f}"], [22, 8]))
        for k, v in e2e.items():
            if k != "wall":
                print(_row([k, f"{v:.2f}"], [22, 8]))
        if "animate.flow" in e2e:
            print(_row(["flow per step", f"{e2e['animate.flow'] / args.steps:.3f}"], [22, 8]))
    if "imports" not in args.skip:
        imp = import_times(args)
        print("\n2. imports (-X importtime: own seconds of the modules of each top-level package, >= 0.05 s)")
        for k, v in sorted(imp.items(), key=lambda kv: -kv[1]):
            if v >= 0.05:
                print(_row([k, f"{v:.2f}"], [22, 8]))
        print("heavy packages imported: " + (", ".join(h for h in HEAVY if h in imp) or "none"))
    if "step" not in args.skip:
        n_mesh, sgtt = mesh_tokens(args.bundle, args.mesh)
        chunks = -(-args.frames // 16)
        print(f"\n3. one CFG step (batch 2), {chunks} chunk(s), seconds per part; mesh tokens = {n_mesh}")
        cols = ["tokens", "joint seq", "temporal", "spatial", "joint", "ffn", "other", "total"]
        widths = [8, 9, 9, 9, 9, 9, 9, 9]
        print(_row(cols, widths))
        for n in sorted({n_mesh, *args.tokens}):
            parts = cfg_step_parts(sgtt, n, chunks)
            print(_row([n, chunks * n + 12] + [f"{parts.get(k, 0.0):.4f}" for k in cols[2:]], widths))
    print(f"\nload after: {_uptime()}")


if __name__ == "__main__":
    main()
