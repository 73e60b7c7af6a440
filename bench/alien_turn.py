"""Centre lift and turn about +y (benchmark.lift_and_turn) and rho_abn^2 of one SGTT bundle's
animations of a static mesh, for several prompts and seeds: the issue's "jumps lifts >= 20%,
spins turns >= 90 degrees" check with the demo's own prompts (the benchmark uses paraphrases).

    python bench/alien_turn.py --bundle exports/sgtt_tiny [--guidance 3] [--rigidity 0] [--prompt "it spins around" ...]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

PROMPTS = ["it spins around", "it jumps up and down", "the alien whirls round and round on the spot"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True)
    p.add_argument("--mesh", default="../shared/data/real/static/alien.glb")
    p.add_argument("--prompt", action="append", default=None)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--guidance", type=float, default=None, help="default: the bundle's")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rigidity", type=float, default=None,
                   help="ARAP projection (amm_lightning/arap.py; default: the bundle's); SIR is printed too")
    args = p.parse_args()
    from amm_lightning.animate import animate
    from amm_lightning.benchmark import lift_and_turn
    from amm_lightning.bundles import load_sgtt_bundle
    from amm_lightning.io.mesh_input import load_static_mesh
    from amm_lightning.modules.generation_metrics import rho_abn_vs_rest, self_intersection_rate
    from amm_lightning.sampling import resolve_rigidity

    torch.set_num_threads(args.threads)
    bundle = load_sgtt_bundle(args.bundle)
    enc = bundle.text_encoder("cpu")
    mesh = load_static_mesh(args.mesh)
    rest, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    guidance = bundle.sampling.get("guidance", 5.0) if args.guidance is None else args.guidance
    prompts = args.prompt or PROMPTS
    rigidity = resolve_rigidity(bundle.sampling, args.rigidity)
    print(f"{args.mesh}: {len(rest)} vertices; guidance {guidance} (t <= {bundle.sampling.get('guidance_max_t')}); "
          f"ARAP rigidity {rigidity:g}")
    for seed in range(args.seeds):
        out = animate(bundle.vae.net, bundle.sgtt, enc, rest.astype(np.float32), faces, prompts, args.frames,
                      latent_stats=bundle.latent_stats, steps=args.steps, guidance=guidance,
                      guidance_max_t=bundle.sampling.get("guidance_max_t", 1.0), seed=seed, rigidity=rigidity).numpy()
        for prompt, x in zip(prompts, out):
            lift, turn = lift_and_turn(x, rest)
            rho, sir = rho_abn_vs_rest(x, rest, faces), self_intersection_rate(x, rest, faces).sir
            print(f"seed {seed}  {prompt!r:50s} lift {100 * lift:5.1f}%  turn {turn:6.1f} deg  rho_abn^2 {rho:.4f}"
                  f"  SIR {sir:.4f}")


if __name__ == "__main__":
    main()
