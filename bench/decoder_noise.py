"""Is the VAE decoder what tears generated motions? (issue 18: which stage limits "whole")

Ground-truth motions of held-out meshes (the benchmark's clip generator) are encoded by an SGTT
bundle's VAE in the SGTT's coordinates; their posterior means get Gaussian noise of s x the SGTT's
latent std per channel (the scale of its standardised latents) and are decoded; rho_abn^2 per s
(two noise draws each). A decoder that tears at small s would explain torn samples; one that stays
whole far beyond the SGTT's error says the generated latents themselves are off.

    python bench/decoder_noise.py --bundle exports/sgtt_tiny [--words spin,jump,twist]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

SCALES = (0.0, 0.05, 0.1, 0.2, 0.4)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True)
    p.add_argument("--words", default="spin,jump,twist")
    p.add_argument("--static-dir", default="../shared/data/real/static")
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    from amm_lightning import benchmark as bm
    from amm_lightning.bundles import load_sgtt_bundle

    torch.set_num_threads(args.threads)
    bundle = load_sgtt_bundle(args.bundle)
    vae = bundle.vae.net.eval()
    std = torch.tensor(np.asarray(bundle.latent_stats["traj"]["std"], np.float32))
    meshes = [m for m in bm.held_out_meshes(Path(args.static_dir), max_vertices=4096) if m["name"] == "alien"]
    meshes += bm.held_out_meshes(None, max_vertices=4096)[:2]
    g = torch.Generator().manual_seed(0)
    for m in meshes:
        for word in args.words.split(","):
            frames = bm.ground_truth(m, word, args.frames)
            b, v, center, scale = bm.motion_batch(frames, m["faces"])
            with torch.no_grad():
                enc = vae.encode(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"],
                                 frame_mask=b["frame_mask"], faces=b["faces"])
                sigma = float((torch.exp(0.5 * enc.logvar) / std).mean())
                row = []
                for sc in SCALES:
                    rhos = []
                    for _ in range(2):
                        z = enc.mu + sc * std * torch.randn(enc.mu.shape, generator=g)
                        traj = vae.decode(enc, z, args.frames)[0].numpy()
                        rec = (v[:1] + traj - traj[:1]) * scale + center
                        rhos.append(bm.motion_metrics(rec, m["faces"], frames[0])["rho_abn2"])
                    row.append(f"{sc:g}: {np.mean(rhos):.4f}")
            print(f"{m['name']:10s} {word:6s} posterior sigma / std {sigma:.3f}; rho_abn^2 at noise "
                  + " | ".join(row), flush=True)


if __name__ == "__main__":
    main()
