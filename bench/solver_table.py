"""Quality versus ODE steps: Euler 64 (the paper's sampler) against Euler / midpoint / Heun at
8 / 16 / 32 steps, on the text-alignment benchmark's meshes, prompts and measures.

    OMP_NUM_THREADS=1 python bench/solver_table.py --bundle exports/final/sgtt_tiny \\
        [--meshes alien box5 torus7 figure5] [--frames 32] [--steps 8 16 32]

Every row samples the same (mesh, word) prompts with the same seed (amm_lightning.benchmark:
held-out meshes, paraphrased prompts), so rows differ only by the solver. Columns:
  nfe        network evaluations per sample (CFG calls; midpoint / Heun take 2 per step)
  d_e64      mean per-vertex L2 to Euler 64's result, relative trajectories in the rest pose's
             unit-cube coordinates (benchmark.distance); the row "euler 64 seed 1" is the
             seed-to-seed distance, the scale at which two samples are simply different draws
  rel        d_e64 / mean displacement of Euler 64's motion
  acc        benchmark accuracy (nearest ground-truth motion is the prompted word; chance 1/9)
  d_own      mean distance to the prompted word's ground truth
  amd rho lre sir   generation metrics (modules/generation_metrics.py), means over samples
  s          seconds of sampling for the row
A solver setting "matches Euler 64" here when its d_e64 is under --match (default 0.1) of the
seed-to-seed distance and its metrics are within --metric-tol (default 5 %) of Euler 64's.
"""

from __future__ import annotations

import argparse
import subprocess
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def sample_all(bundle, encoder, meshes, words, frames: int, steps: int, sampler: str, seed: int):
    """{mesh name: (P, T, N, 3) float64} for the benchmark prompts of each mesh, and seconds."""
    from amm_lightning.animate import animate
    from amm_lightning.benchmark import prompt_for

    out, t0 = {}, time.perf_counter()
    for m in meshes:
        prompts = [prompt_for(w, m["obj"]) for w in words]
        out[m["name"]] = animate(bundle.vae.net, bundle.sgtt, encoder, m["vertices"].astype(np.float32), m["faces"],
                                 prompts, frames, latent_stats=bundle.latent_stats, steps=steps, sampler=sampler,
                                 seed=seed).numpy().astype(np.float64)
    return out, time.perf_counter() - t0


def measure(gen: dict, ref: dict, meshes, words, frames: int) -> dict:
    """The row's columns (see the module docstring) against the reference samples ``ref``."""
    from amm_lightning.benchmark import distance, ground_truth, motion_metrics, relative

    d_ref, disp, hits, d_own, mets = [], [], [], [], []
    for m in meshes:
        rest = m["vertices"]
        rel_gt = [relative(ground_truth(m, w, frames), rest) for w in words]
        for i in range(len(words)):
            rel, rel_ref = relative(gen[m["name"]][i], rest), relative(ref[m["name"]][i], rest)
            d_ref.append(distance(rel, rel_ref))
            disp.append(float(np.linalg.norm(rel_ref, axis=-1).mean()))
            d = [distance(rel, g) for g in rel_gt]
            hits.append(int(np.argmin(d)) == i)
            d_own.append(d[i])
            mets.append(motion_metrics(gen[m["name"]][i], m["faces"], rest))
    row = {"d_e64": float(np.mean(d_ref)), "rel": float(np.mean(d_ref) / max(np.mean(disp), 1e-12)),
           "acc": float(np.mean(hits)), "d_own": float(np.mean(d_own))}
    row.update({k: float(np.mean([x[k] for x in mets])) for k in ("amd", "rho_abn2", "lre", "sir")})
    return row


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--static-dir", default=str(REPO.parent / "shared/data/real/static"))
    p.add_argument("--meshes", nargs="+", default=["alien", "box5", "torus7", "figure5"])
    p.add_argument("--words", nargs="*", default=None, help="motion words (default: all)")
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--steps", type=int, nargs="+", default=[8, 16, 32])
    p.add_argument("--solvers", nargs="+", default=["euler", "midpoint", "heun"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--match", type=float, default=0.1, help="d_e64 / seed-to-seed distance that counts as a match")
    p.add_argument("--metric-tol", type=float, default=0.05, help="relative metric difference that counts as a match")
    args = p.parse_args(argv)
    from amm_lightning.benchmark import MOTIONS, held_out_meshes
    from amm_lightning.bundles import load_sgtt_bundle

    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    bundle = load_sgtt_bundle(args.bundle)
    encoder = bundle.text_encoder()
    meshes = held_out_meshes(Path(args.static_dir), args.meshes)
    words = args.words or list(MOTIONS)
    print(f"load: {load}\n{args.bundle}: {len(meshes)} meshes ({', '.join(m['name'] for m in meshes)}) x "
          f"{len(words)} words, {args.frames} frames, seed {args.seed}, CFG 3.0")
    ref, t_ref = sample_all(bundle, encoder, meshes, words, args.frames, 64, "euler", args.seed)
    other, t_other = sample_all(bundle, encoder, meshes, words, args.frames, 64, "euler", args.seed + 1)
    rows = [("euler", 64, 64, measure(ref, ref, meshes, words, args.frames), t_ref),
            ("euler 64 seed+1", 64, 64, measure(other, ref, meshes, words, args.frames), t_other)]
    for solver in args.solvers:
        for steps in args.steps:
            gen, secs = sample_all(bundle, encoder, meshes, words, args.frames, steps, solver, args.seed)
            nfe = steps * (1 if solver == "euler" else 2)
            rows.append((solver, steps, nfe, measure(gen, ref, meshes, words, args.frames), secs))
    cols = ["d_e64", "rel", "acc", "d_own", "amd", "rho_abn2", "lre", "sir"]
    print(f"{'solver':<16}{'steps':>6}{'nfe':>5}" + "".join(f"{c:>10}" for c in cols) + f"{'s':>8}")
    for solver, steps, nfe, r, secs in rows:
        print(f"{solver:<16}{steps:>6}{nfe:>5}" + "".join(f"{r[c]:>10.4g}" for c in cols) + f"{secs:>8.1f}")
    seed_d, base = rows[1][3]["d_e64"], rows[0][3]
    ok = [(nfe, s, st) for s, st, nfe, r, _ in rows[2:]
          if r["d_e64"] <= args.match * seed_d
          and all(abs(r[k] - base[k]) <= args.metric_tol * abs(base[k]) + 1e-12 for k in ("amd", "rho_abn2", "lre", "sir"))]
    best = min(ok) if ok else None
    print(f"cheapest setting matching Euler 64 (d_e64 <= {args.match:g} x seed-to-seed {seed_d:.4g}, metrics "
          f"within {args.metric_tol:.0%}): " + (f"{best[1]} {best[2]} steps ({best[0]} NFE)" if best else "none"))
    print(f"load after: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")


if __name__ == "__main__":
    main()
