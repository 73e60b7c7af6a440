"""Why is a translation, which every vertex shares, not reconstructed exactly? (issue 17)

For the translation and hop rungs of the reconstruction ladder, split a VAE's error into the
shared part (the mean displacement over vertices against the ground truth's) and the spread
(how far the vertices deviate from moving together), and fit the gain: the factor by which
the reconstructed shared motion scales the true one (1 = exact amplitude).

    python bench/vae_translation_diag.py --bundle exports/vae_tiny [--mesh static/alien.glb]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def split(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """pred, gt (T, N, 3) -> AVE, static AVE, shared-motion error, spread and gain."""
    dg, dr = gt - gt[:1], pred - gt[:1]
    mg, mr = dg.mean(1), dr.mean(1)  # (T, 3) shared displacement
    return {"ave": float(np.linalg.norm(pred - gt, axis=-1).mean()),
            "static": float(np.linalg.norm(dg, axis=-1).mean()),
            "shared": float(np.linalg.norm(mr - mg, axis=-1).mean()),
            "spread": float(np.linalg.norm(dr - mr[:, None], axis=-1).mean()),
            "gain": float((mr * mg).sum() / max((mg * mg).sum(), 1e-12))}


def main() -> int:
    p = argparse.ArgumentParser(formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bundle", default="exports/vae_tiny")
    p.add_argument("--mesh", nargs="+", default=[str(REPO.parent / "shared/data/real/static/alien.glb")])
    p.add_argument("--frames", nargs="+", type=int, default=[16, 32])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    import torch
    import trimesh

    from amm_lightning import ladder
    from amm_lightning.animate import normalise_rest
    from amm_lightning.bundles import load_bundle

    torch.set_num_threads(args.threads)
    net = load_bundle(args.bundle).net
    meshes = ladder.load_meshes(args.mesh)
    ico = trimesh.creation.icosphere(subdivisions=3)
    meshes.append(("icosphere", ico.vertices, ico.faces))
    print(f"{'mesh':<12}{'motion':<13}{'T':>4}{'AVE':>9}{'static':>9}{'shared':>9}{'spread':>9}{'gain':>7}")
    for name, v, f in meshes:
        rest, _, _ = normalise_rest(v)
        for motion in ("translate_x", "translate_y", "hop"):
            for T in args.frames:
                b = ladder.clip_batch(ladder.motion_clip(motion, rest, T), f)
                pred = ladder.reconstruct_clip(net, b)[0].numpy()
                r = split(pred, b["vertices"][0].numpy())
                print(f"{name:<12}{motion:<13}{T:>4}{r['ave']:>9.4f}{r['static']:>9.4f}{r['shared']:>9.4f}"
                      f"{r['spread']:>9.4f}{r['gain']:>7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
