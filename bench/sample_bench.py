"""End-to-end sampling time on CPU, split into load / text / encode / flow steps / decode / write.

    python bench/sample_bench.py --vertices 10000 --frames 16 32 64 --presets tiny --steps 4

Untrained bundles of the chosen presets are written to a temporary folder (timings do not
depend on the weights); the mesh is an icosphere with about --vertices vertices. The stages
are timed by wrapping the networks' methods that animate() calls, so the code measured is
exactly the sampling path of amm-sample. Flow time is linear in the number of ODE steps
(every step is the same batched CFG call), so the table gives the measured time per step and
the time for the paper's 64 steps (per step x 64) next to it.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from safetensors.torch import save_file

from amm_lightning import sample
from amm_lightning.animate import animate
from amm_lightning.bundles import bundle_hash, load_sampling_bundle, write_bundle_config
from amm_lightning.io import load_static_mesh

VAE_PRESET = {"tiny": "tiny", "base": "paper"}  # VAE preset paired with each SGTT preset


def _bundle(root: Path, preset: str, vae_kwargs: dict) -> Path:
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS
    from amm_lightning.bundles import build_text_encoder_from_config, complete_sgtt_bundle, text_encoder_id

    vae_dir = root / f"vae_{preset}"
    vae_dir.mkdir(parents=True)
    kwargs = dict(vae_kwargs, preset=VAE_PRESET[preset])
    vae = DyMeshVAEFlex(**kwargs)
    save_file({k: v.contiguous() for k, v in vae.state_dict().items()}, str(vae_dir / "model.safetensors"))
    write_bundle_config(vae_dir, "DyMeshVAEFlex", kwargs)
    stats = {k: {"mean": [0.0] * 32, "std": [1.0] * 32} for k in ("vertex", "traj")}
    (vae_dir / "latent_stats.json").write_text(json.dumps(stats))
    out = root / f"sgtt_{preset}"
    out.mkdir()
    sk = dict(SGTT_PRESETS[preset])
    save_file({k: v.contiguous() for k, v in SGTT(**sk).state_dict().items()}, str(out / "model.safetensors"))
    write_bundle_config(out, "SGTT", sk)
    enc = build_text_encoder_from_config("minilm")
    return complete_sgtt_bundle(out, {"vae_bundle": str(vae_dir), "vae_bundle_hash": bundle_hash(vae_dir),
                                      "text_encoder": text_encoder_id(enc)})


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--vertices", type=int, default=10000)
    p.add_argument("--frames", type=int, nargs="+", default=[16, 32, 64])
    p.add_argument("--presets", nargs="+", default=["tiny"], choices=list(VAE_PRESET))
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from omegaconf import OmegaConf

    repo = Path(__file__).resolve().parents[1]
    vae_kwargs = OmegaConf.to_container(OmegaConf.load(repo / "conf/model/vae.yaml").net, resolve=True)
    vae_kwargs.pop("_target_")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sub = int(np.clip(np.round(np.log(max(args.vertices - 2, 10) / 10) / np.log(4)), 1, 7))
        sphere = trimesh.creation.icosphere(subdivisions=sub)
        mesh_path = root / "sphere.obj"
        sphere.export(mesh_path)
        print(f"mesh: icosphere, {len(sphere.vertices)} vertices, {len(sphere.faces)} faces; "
              f"{args.steps} Euler steps measured, torch threads {torch.get_num_threads()}")
        print(f"{'preset':<7}{'T':>4}{'load':>8}{'text':>7}{'encode':>8}{'flow/step':>10}"
              f"{'flow x64':>10}{'decode':>8}{'write':>7}{'total@64':>10}")
        for preset in args.presets:
            bundle = _bundle(root, preset, vae_kwargs)
            for T in args.frames:
                t0 = time.perf_counter()
                mesh = load_static_mesh(mesh_path)
                loaded = load_sampling_bundle(bundle)
                load = time.perf_counter() - t0
                vae, sgtt = loaded["vae"].net, loaded["sgtt"]
                timer = sample.StageTimer()  # the same split amm-sample prints
                timer.wrap(vae, "encode_shape", "encode")
                timer.wrap(vae, "decode", "decode")
                timer.wrap(sgtt, "forward", "flow")
                enc = timer.wrap_encoder(loaded["text_encoder"])
                acc = timer.seconds
                frames = animate(vae, sgtt, enc, mesh.vertices, mesh.faces, ["a ball bounces"], T,
                                 latent_stats=loaded["vae"].latent_stats, steps=args.steps)
                t = time.perf_counter()
                sample.write_output(root / f"o_{preset}_{T}.glb", "glb", mesh, frames[0].numpy(), 30.0,
                                    "linear", "bench")
                write = time.perf_counter() - t
                per_step = acc["flow"] / args.steps
                total = load + acc["text"] + acc["encode"] + 64 * per_step + acc["decode"] + write
                print(f"{preset:<7}{T:>4}{load:>8.2f}{acc['text']:>7.2f}{acc['encode']:>8.2f}"
                      f"{per_step:>10.3f}{64 * per_step:>10.1f}{acc['decode']:>8.2f}{write:>7.2f}"
                      f"{total:>10.1f}", flush=True)


if __name__ == "__main__":
    main()
