"""Reconstruction ladder as a benchmark (issue 17): the motions of amm_lightning.ladder on
the repository's static meshes plus held-out procedural shapes, printed as one table.

    python bench/vae_ladder.py --bundle exports/vae_tiny [--frames 16 32 64] [--out exports/ladder]

Every mesh here is one the demo VAE never trained on: the bundled static meshes and
trimesh primitives that data_prep.synthetic does not make (icosphere, capsule, cone).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def held_out_meshes(real_dir: Path, dragon: bool):
    import trimesh

    from amm_lightning.ladder import load_meshes

    files = [real_dir / "static" / "alien.glb"] + ([real_dir / "static" / "dragon.glb"] if dragon else [])
    meshes = load_meshes([str(f) for f in files if f.is_file()])
    for name, m in (("icosphere", trimesh.creation.icosphere(subdivisions=3)),
                    ("capsule", trimesh.creation.capsule(height=1.0, radius=0.3, count=[24, 24])),
                    ("cone", trimesh.creation.cone(radius=0.4, height=1.0, sections=32))):
        meshes.append((name, m.vertices.copy(), m.faces.copy()))
    return meshes


def main() -> int:
    p = argparse.ArgumentParser(formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bundle", default="exports/vae_tiny")
    p.add_argument("--real-data", default=str(REPO.parent / "shared" / "data" / "real"))
    p.add_argument("--frames", nargs="+", type=int, default=[16, 32, 64])
    p.add_argument("--dragon", action="store_true", help="also the 8,160-vertex dragon (slow on CPU)")
    p.add_argument("--out", default=None, help="contact sheets folder")
    p.add_argument("--json", default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--normalise", default="prep", choices=("prep", "rest"))
    args = p.parse_args()
    import json

    import torch

    from amm_lightning.bundles import load_bundle
    from amm_lightning.ladder import format_table, run_ladder, summary

    torch.set_num_threads(args.threads)
    net = load_bundle(args.bundle).net
    meshes = held_out_meshes(Path(args.real_data), args.dragon)
    rungs = run_ladder(net, meshes, frames=args.frames, out_dir=args.out, normalise=args.normalise)
    print(f"bundle {args.bundle}; meshes: {', '.join(m[0] for m in meshes)}; frames {args.frames}; "
          f"{args.normalise} coordinates")
    print(format_table(rungs))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary(rungs),
                                               "rungs": [dict(vars(r), ratio=r.ratio) for r in rungs]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
