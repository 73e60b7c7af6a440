"""Does an SGTT bundle follow "jumps" and "spins"? (issue 18) Two quick checks beside the
benchmark (python -m amm_lightning.benchmark), printing the centre lift (share of the height)
and the turn about +y (degrees) of generated 32-frame motions:

1. in distribution: validation latents of procedural jump / spin clips (their own rest pose
   and training caption) next to the same rest pose prompted with the other word;
2. held-out procedural shapes (resolutions the clip generator never draws, own coordinates)
   prompted with a training caption of each word.

    python bench/sgtt_words.py --bundle exports/sgtt_tiny --latents data/latents/demo/DM_4096v_32f_val
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from amm_lightning.animate import animate
from amm_lightning.benchmark import lift_and_turn
from amm_lightning.bundles import load_sgtt_bundle
from amm_lightning.evaluation.text_use import caption_words, read_latent_samples
from data_prep.synthetic import make_shape

SHAPES = [("cylinder", 4), ("cylinder", 10), ("sphere", 10), ("box", 5), ("torus", 7), ("figure", 5)]
OTHER = {"jump": "a shape spins around", "spin": "a shape jumps up and down"}


def _gen(b, enc, rest, faces, prompts, frames, steps):
    return animate(b.vae.net, b.sgtt, enc, rest, faces, prompts, frames, latent_stats=b.latent_stats,
                   steps=steps, guidance=3.0, seed=0).numpy()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--latents", default=None, help="a 32-frame latent validation subset (check 1)")
    p.add_argument("--samples", type=int, default=6)
    p.add_argument("--steps", type=int, default=16)
    args = p.parse_args(argv)
    warnings.simplefilter("ignore")
    b = load_sgtt_bundle(args.bundle)
    enc = b.text_encoder("cpu")
    if args.latents:
        words = caption_words()
        picks = [s for s in read_latent_samples(args.latents, 400)
                 if words.get(s.caption.lower()) in ("jump", "spin")][:args.samples]
        print("in distribution (validation latents): own caption | other word")
        for s in picks:
            w = words[s.caption.lower()]
            rest = s.rest.astype(np.float32)
            gen = _gen(b, enc, rest, s.faces, [s.caption, OTHER[w]], 16 * s.num_chunks, args.steps)
            (l0, t0), (l1, t1) = lift_and_turn(gen[0], rest), lift_and_turn(gen[1], rest)
            print(f"  {w:<5} {s.caption[:40]:<40} lift {l0:6.1%} turn {t0:4.0f} | lift {l1:6.1%} turn {t1:4.0f}")
    print("held-out shapes, training captions: 'a <shape> jumps up and down' | 'a <shape> spins around'")
    for shape, res in SHAPES:
        v, f, _ = make_shape(shape, res)
        v = (v * 2.0 + np.array([1.0, 3.0, -2.0])).astype(np.float32)
        gen = _gen(b, enc, v, f, [f"a {shape} jumps up and down", f"a {shape} spins around"], 32, args.steps)
        (l0, t0), (l1, t1) = lift_and_turn(gen[0], v), lift_and_turn(gen[1], v)
        print(f"  {shape}{res:<4} {len(v):5d} vertices: jump lift {l0:6.1%} turn {t0:4.0f} | "
              f"spin lift {l1:6.1%} turn {t1:4.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
