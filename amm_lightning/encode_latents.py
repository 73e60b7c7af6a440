"""Encode mesh shards once with a frozen DyMeshVAE-Flex bundle into latent shards for SGTT:

    python -m amm_lightning.encode_latents --bundle exports/vae_tiny \\
        --data-dir data/demo --shards DM_4096v_16f_train DM_4096v_16f_val \\
        --out data/latents/vae_tiny [--text-encoder minilm] [--batch-size 8] [--device cpu]

One output folder per input shard folder (same name), holding ``<name>-latents-NNNNNN.tar``
and a ``manifest.json`` that records the VAE bundle hash (see data/latent_shards.py for the
layout). SGTT then trains with ``data.source=latents data.data_dir=<out>``: no VAE encoder
pass per step. ``encode_mesh_batch`` is the one mesh-batch -> latent-batch function; the SGTT
module calls it too when it encodes on the fly, so both paths see the same latents.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn

from amm_lightning.data.latent_shards import (LATENT_FORMAT_VERSION, LATENT_KIND, MANIFEST_NAME,
                                              bundle_hash, encode_latent_sample, shard_folder)

CHUNK_FRAMES = 16


class EncodeError(ValueError):
    """A bad argument or input of encode_latents (one line; the CLI exits 2)."""


# ---------------------------------------------------------------------------- the frozen VAE

@dataclass
class FrozenVAE:
    """A VAE bundle loaded for SGTT: the network (eval, no grad), its latent statistics as
    {name: {"mean": (D,), "std": (D,)}} float32 tensors, and the bundle hash."""

    net: nn.Module
    path: str
    hash: str
    config: dict
    latent_stats: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)


def _stats_tensors(raw: dict | None) -> dict[str, dict[str, torch.Tensor]]:
    out: dict[str, dict[str, torch.Tensor]] = {}
    for name, entry in (raw or {}).items():
        if isinstance(entry, dict) and "mean" in entry and "std" in entry:
            out[name] = {"mean": torch.tensor(entry["mean"], dtype=torch.float32),
                         "std": torch.tensor(entry["std"], dtype=torch.float32)}
    return out


def load_frozen_vae(bundle_dir: str | Path, device: str | torch.device = "cpu",
                    require_stats: bool = True) -> FrozenVAE:
    """Load a VAE bundle frozen: eval mode, requires_grad False, through amm_lightning.bundle
    (registry-checked, no code execution; BundleError on anything refused).
    ``require_stats``: the bundle must hold latent_stats.json with "vertex" and "traj"."""
    bundle_dir = Path(bundle_dir)
    if not (bundle_dir / "config.json").is_file() or not (bundle_dir / "model.safetensors").is_file():
        raise FileNotFoundError(f"VAE bundle {bundle_dir}: needs config.json and model.safetensors "
                                "(python -m amm_lightning.export <ckpt> --out DIR)")
    from amm_lightning.bundle import load_bundle

    b = load_bundle(bundle_dir)
    net, config, raw_stats = b.net, dict(b.config), b.latent_stats
    stats = _stats_tensors(raw_stats)
    if require_stats and not {"vertex", "traj"} <= set(stats):
        raise FileNotFoundError(f"VAE bundle {bundle_dir}: no latent_stats.json with 'vertex' and 'traj' "
                                "statistics (the LatentStatsCallback writes them at the end of VAE training; "
                                "export copies them)")
    for entry in stats.values():
        if not (torch.isfinite(entry["std"]).all() and (entry["std"] > 0).all()):
            raise ValueError(f"VAE bundle {bundle_dir}: latent_stats.json has a non-positive or "
                             "non-finite std")
    net = net.to(device).eval().requires_grad_(False)
    return FrozenVAE(net=net, path=str(bundle_dir), hash=bundle_hash(bundle_dir), config=config,
                     latent_stats=stats)


# ------------------------------------------------------------------ mesh batch -> latents

def _encode_kwargs(net: nn.Module, batch: dict) -> dict[str, Any]:
    accepts = set(inspect.signature(net.encode).parameters)
    kwargs: dict[str, Any] = {"frame_mask": batch.get("frame_mask")}
    for key in ("normals", "faces", "hop", "topology_plan"):
        name = "plan" if key == "topology_plan" else key
        if key in batch and name in accepts:
            kwargs[name] = batch[key]
    return kwargs


@torch.no_grad()
def encode_mesh_batch(net: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
    """Collated mesh batch (docs/CONTRACTS.md) -> the latent batch keys of collate_latents:
    shape_latent (B, n, D), mu / logvar (B, C, n, D), token_mask (B, n), chunk_mask (B, C).
    Runs the encoder only (in fp32, whatever the surrounding autocast)."""
    device_type = batch["vertices"].device.type
    with torch.autocast(device_type=device_type, enabled=False):
        enc = net.encode(batch["vertices"].float(), batch["vertex_mask"], batch["edge_index"],
                         **_encode_kwargs(net, batch))
    tok = enc.shape.token_mask.bool()
    cm = enc.chunk_mask.bool()
    valid = (cm[:, :, None] & tok[:, None, :])[..., None]  # (B, C, n, 1)
    # padded token/chunk slots hold whatever the encoder made of padding: zero them, as the
    # latent collate does, so both paths give bit-identical batches
    return {
        "shape_latent": enc.shape.v0_latent.float() * tok[..., None],
        "mu": enc.mu.float() * valid,
        "logvar": enc.logvar.float() * valid,
        "token_mask": tok,
        "chunk_mask": cm,
    }


# --------------------------------------------------------------------------------- writing

class LatentFolderWriter:
    """Rotating latent shards of one output folder, then its manifest."""

    def __init__(self, out_root: Path, name: str, max_samples: int = 1000):
        import webdataset as wds

        self._wds = wds
        self.name = name
        self.dir = out_root / name
        self.dir.mkdir(parents=True, exist_ok=True)
        for old in self.dir.glob(f"{name}-latents-*.tar"):
            old.unlink()
        self.max_samples = int(max_samples)
        self.shards: list[str] = []
        self.shard_samples: list[int] = []
        self.chunks: Counter = Counter()
        self.tokens: list[int] = []
        self._tar = None

    def write(self, raw: dict, num_chunks: int, num_tokens: int) -> None:
        if self._tar is None or self.shard_samples[-1] >= self.max_samples:
            self._close()
            fname = f"{self.name}-latents-{len(self.shards):06d}.tar"
            self._tar = self._wds.TarWriter(str(self.dir / fname), mtime=0, user="amm", group="amm",
                                            mode=0o444, format="PAX_FORMAT")
            self.shards.append(fname)
            self.shard_samples.append(0)
        self._tar.write(raw)
        self.shard_samples[-1] += 1
        self.chunks[int(num_chunks)] += 1
        self.tokens.append(int(num_tokens))

    def _close(self) -> None:
        if self._tar is not None:
            self._tar.close()
            self._tar = None

    def close(self, info: dict) -> dict:
        self._close()
        edges = [0, 16, 32, 64, 128, 256, 512, 1024, 2048, 8192]
        counts = [sum(1 for t in self.tokens if lo < t <= hi) for lo, hi in zip(edges[:-1], edges[1:])]
        manifest = {
            "kind": LATENT_KIND,
            "latent_format_version": LATENT_FORMAT_VERSION,
            "subset": self.name,
            "num_samples": int(sum(self.shard_samples)),
            "shards": self.shards,
            "shard_samples": self.shard_samples,
            "chunk_histogram": {str(k): v for k, v in sorted(self.chunks.items())},
            "token_histogram": {"edges": edges, "counts": counts},
            **info,
        }
        tmp = self.dir / (MANIFEST_NAME + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        tmp.replace(self.dir / MANIFEST_NAME)
        return manifest


def _text_states(encoder, captions: list[str]) -> list[torch.Tensor]:
    states = encoder(captions)
    tokens, mask = states.tokens.float().cpu(), states.mask.bool().cpu()
    return [tokens[b][mask[b]] for b in range(len(captions))]


def encode_shards(bundle: str | Path, shards: Sequence[str], out_dir: str | Path, data_dir: str | None = None,
                  batch_size: int = 8, device: str = "cpu", text_encoder: str | None = None,
                  max_vertices: int | None = None, num_workers: int = 0, shard_samples: int = 1000,
                  progress: bool = False, normalise: str = "rest") -> list[dict]:
    """Stream ``shards`` (any spec resolve_shards takes) through the frozen VAE once.
    ``normalise``: "rest" (default) re-scales each clip by its rest pose first, as animate()
    normalises a mesh at sampling (pipeline.rest_normalise; the stored rest pose, center and
    scale are the re-scaled ones), "prep" keeps data_prep's coordinates.
    Returns the manifests written, one per output folder."""
    from torch.utils.data import DataLoader

    from amm_lightning.data.datamodule import DEFAULT_VERTEX_BUCKETS
    from amm_lightning.data.pipeline import MeshStream, StreamSpec
    from amm_lightning.data.sources import resolve_shards

    if batch_size < 1:
        raise EncodeError(f"--batch-size must be >= 1, got {batch_size}")
    from amm_lightning.data.pipeline import NORMALISE_MODES

    if normalise not in NORMALISE_MODES:
        raise EncodeError(f"--normalise must be one of {NORMALISE_MODES}, got {normalise!r}")
    vae = load_frozen_vae(bundle, device)
    urls: list[str] = []
    for spec in shards:
        urls.extend(resolve_shards(spec, data_dir))
    groups: dict[str, list[str]] = {}
    for u in dict.fromkeys(urls):
        groups.setdefault(Path(shard_folder(u)).name or "latents", []).append(u)
    encoder, encoder_id = None, None
    if text_encoder:
        from amm_lightning.models.text_encoder import build_text_encoder

        encoder = build_text_encoder(text_encoder)
        if hasattr(encoder, "to"):
            encoder = encoder.to(device)
        encoder_id = {"name": encoder.name, "weights_hash": encoder.weights_hash(), "dim": int(encoder.dim)}
    out_root = Path(out_dir)
    manifests = []
    for name, group_urls in groups.items():
        stream = MeshStream(StreamSpec(urls=group_urls, frames=1 << 20, vertex_buckets=DEFAULT_VERTEX_BUCKETS,
                                       batch_size=batch_size, train=False, max_vertices=max_vertices,
                                       compute_normals=True, normalise=normalise))
        loader = DataLoader(stream, batch_size=None, num_workers=num_workers)
        writer = LatentFolderWriter(out_root, name, shard_samples)
        skipped, t0 = 0, time.time()
        for batch in loader:
            skipped += int(batch.get("skipped", 0))
            dev = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
            lat = {k: v.cpu() for k, v in encode_mesh_batch(vae.net, dev).items()}
            texts = _text_states(encoder, batch["captions"]) if encoder is not None else None
            for b, key in enumerate(batch["keys"]):
                nv = int(batch["num_vertices"][b])
                k = int(lat["token_mask"][b].sum())
                c = int(lat["chunk_mask"][b].sum())
                faces = batch["faces"][b]
                meta = {
                    "key": key, "caption": batch["captions"][b], "num_chunks": c, "num_tokens": k,
                    "num_frames": int(batch["frame_mask"][b].sum()), "num_vertices": nv,
                    "center": [float(x) for x in batch["center"][b]], "scale": float(batch["scale"][b]),
                }
                raw = encode_latent_sample(
                    key, lat["shape_latent"][b, :k].numpy(), lat["mu"][b, :c, :k].numpy(),
                    lat["logvar"][b, :c, :k].numpy(), batch["vertices"][b, 0, :nv].numpy(),
                    faces[(faces >= 0).all(-1)].numpy(), meta,
                    None if texts is None else texts[b].numpy())
                writer.write(raw, c, k)
            if progress:
                print(f"\r[encode_latents] {name}: {sum(writer.shard_samples)} samples "
                      f"({time.time() - t0:.0f}s)", end="", file=sys.stderr)
        if progress:
            print(file=sys.stderr)
        manifests.append(writer.close({
            "vae_bundle": str(bundle), "vae_bundle_hash": vae.hash,
            "latent_dim": int(getattr(vae.net, "latent_dim", 32)),
            "text_encoder": encoder_id, "source_shards": group_urls, "skipped": skipped,
            "normalise": normalise,
        }))
    return manifests


def main(argv: list[str] | None = None) -> int:
    from amm_lightning.data.pipeline import NORMALISE_MODES

    p = argparse.ArgumentParser(prog="python -m amm_lightning.encode_latents", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True, help="VAE bundle folder (amm_lightning.export output)")
    p.add_argument("--shards", required=True, nargs="+", help="shard specs: subset names, paths, globs, URLs")
    p.add_argument("--data-dir", default=None, help="root that subset names resolve under")
    p.add_argument("--out", required=True, help="latent root to write (one folder per input folder)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default="cpu")
    p.add_argument("--text-encoder", default=None,
                   help="also cache this frozen text encoder's states of each caption (e.g. minilm)")
    p.add_argument("--max-vertices", type=int, default=None)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--shard-samples", type=int, default=1000, help="samples per output shard")
    p.add_argument("--normalise", default="rest", choices=list(NORMALISE_MODES),
                   help="rest (default): scale each clip by its rest pose, as sampling does; prep: as data_prep wrote it")
    p.add_argument("-q", "--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        from amm_lightning.io.output_paths import OutputPathError, check_latent_out

        check_latent_out(args.out, args.bundle, args.shards, args.data_dir)  # before loading anything
    except (OutputPathError, FileNotFoundError, ValueError) as e:
        print(f"encode_latents: error: {e}", file=sys.stderr)
        return 2
    try:
        manifests = encode_shards(args.bundle, args.shards, args.out, args.data_dir, args.batch_size, args.device,
                                  args.text_encoder, args.max_vertices, args.num_workers, args.shard_samples,
                                  progress=not args.quiet and sys.stderr.isatty(), normalise=args.normalise)
    except (EncodeError, FileNotFoundError, ValueError) as e:
        print(f"encode_latents: error: {e}", file=sys.stderr)
        return 2
    for m in manifests:
        print(f"[encode_latents] {Path(args.out) / m['subset']}: {m['num_samples']} samples in "
              f"{len(m['shards'])} shard(s), VAE {m['vae_bundle_hash'][:12]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
