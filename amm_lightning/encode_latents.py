"""Encode mesh shards once with a frozen DyMeshVAE-Flex bundle into latent shards for SGTT:

    python -m amm_lightning.encode_latents --bundle exports/vae_tiny \\
        --data-dir data/demo --shards DM_4096v_16f_train DM_4096v_16f_val \\
        --out data/latents/vae_tiny [--text-encoder minilm] [--batch-size 8] [--device cpu]

One output folder per input shard folder (same name), holding ``<name>-latents-NNNNNN.tar``
and a ``manifest.json`` that records the VAE bundle hash (see data/latent_shards.py for the
layout). SGTT then trains with ``data.source=latents data.data_dir=<out>``: no VAE encoder
pass per step. ``models.vae_batch.encode_mesh_batch`` is the one mesh-batch -> latent-batch
function; the SGTT module calls it too when it encodes on the fly, so both paths see the same latents.

Nothing already written is lost, as with data_prep (whose machinery this reuses): each folder
is written hidden (OUT/.<name>.partial-<pid>), manifest last, and published by rename, so a
killed run leaves the previous folder as it was; the run holds OUT/.prep.lock (a second run
waits, or exits 3 after --lock-timeout naming the holder); a rerun removes what a killed run
left and keeps the folders that are already up to date (same VAE bundle, text encoder, source
shards and options; --force re-encodes them).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from amm_lightning.bundles import FrozenVAE, load_frozen_vae
from amm_lightning.data.latent_shards import (LATENT_FORMAT_VERSION, LATENT_KIND, MANIFEST_NAME,
                                              encode_latent_sample, shard_folder)
from amm_lightning.models.vae_batch import encode_mesh_batch
from data_prep.lock import OutputBusy, output_lock
from data_prep.writer import PARTIAL_TAG, ShardTar, clean_stale_folders, replace_folder, write_json_atomic


class EncodeError(ValueError):
    """A bad argument or input of encode_latents (one line; the CLI exits 2)."""


# --------------------------------------------------------------------------------- writing

# test hook: "<n>:<folder>:<marker path>" makes the writer of <folder> stop right after its
# n-th sample, with that shard half written (flushed, not closed), create the marker and
# sleep, so a test can kill a real run at that point
PAUSE_ENV = "AMM_ENCODE_LATENTS_PAUSE"


class LatentFolderWriter:
    """Rotating latent shards of one output folder, then its manifest (written last), in a
    hidden working folder next to the target (OUT/.<name>.partial-<pid>, the data_prep
    layout); publish() then replaces OUT/<name> by rename, so a reader only ever finds a
    complete folder with its manifest, whether the run finishes, fails or is killed."""

    def __init__(self, out_root: Path, name: str, max_samples: int = 1000):
        self.name = name
        self.target = Path(out_root) / name
        self.dir = Path(out_root) / f".{name}{PARTIAL_TAG}{os.getpid()}"
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        self.max_samples = int(max_samples)
        self.shards: list[str] = []
        self.shard_samples: list[int] = []
        self.chunks: Counter = Counter()
        self.tokens: list[int] = []
        self._tar: ShardTar | None = None
        at, _, rest = os.environ.get(PAUSE_ENV, "").partition(":")
        folder, _, mark = rest.partition(":")
        self._pause = (int(at), Path(mark)) if at.isdigit() and folder == name and mark else None

    def write(self, raw: dict, num_chunks: int, num_tokens: int) -> None:
        if self._tar is None or self.shard_samples[-1] >= self.max_samples:
            self._close()
            fname = f"{self.name}-latents-{len(self.shards):06d}.tar"
            self._tar = ShardTar(self.dir / fname)
            self.shards.append(fname)
            self.shard_samples.append(0)
        self._tar.write(raw)
        self.shard_samples[-1] += 1
        self.chunks[int(num_chunks)] += 1
        self.tokens.append(int(num_tokens))
        if self._pause is not None and sum(self.shard_samples) == self._pause[0]:
            self._tar.flush()
            self._pause[1].touch()
            time.sleep(3600)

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
        write_json_atomic(self.dir / MANIFEST_NAME, manifest)
        return manifest

    def publish(self) -> None:
        """Move the closed folder into place (the previous version goes only now)."""
        replace_folder(self.dir, self.target)

    def discard(self) -> None:
        self._close()
        shutil.rmtree(self.dir, ignore_errors=True)


def _source_stat(urls: Sequence[str]) -> list[list[int]] | None:
    """[size, mtime_ns] of every local source shard; None when one is remote (never reused)."""
    from amm_lightning.data.sources import is_remote

    if any(is_remote(u) for u in urls):
        return None
    return [[os.stat(u).st_size, os.stat(u).st_mtime_ns] for u in urls]


def _current_folder(target: Path, settings: dict) -> dict | None:
    """The manifest of a published latent folder, when it is already what this run would
    write (same VAE, text encoder, source shards unchanged, same options); else None.
    Refuses a folder that holds something else than latents (never replaced)."""
    manifest_path = target / MANIFEST_NAME
    if target.exists() and not target.is_dir():
        raise EncodeError(f"{target}: exists and is not a folder; choose another --out")
    if not manifest_path.is_file():
        return None
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None  # unreadable: re-encoded
    if not isinstance(manifest, dict) or manifest.get("kind") != LATENT_KIND:
        raise EncodeError(f"{target}: holds something else than latent shards (its {MANIFEST_NAME} is "
                          "not a latent manifest, mesh shards?); choose another --out")
    if settings.get("source_stat") is None or manifest.get("encode_settings") != settings:
        return None
    if not all((target / str(s)).is_file() for s in manifest.get("shards") or []):
        return None
    return manifest


def _caption_states(encoder, caption_lists: list[list[str]]) -> list[list[np.ndarray]]:
    """The text states (L, D) of every phrasing of every sample (valid tokens only), each
    distinct sentence encoded once."""
    distinct = list(dict.fromkeys(c for caps in caption_lists for c in caps))
    out = encoder(distinct)
    tokens, mask = out.tokens.float().cpu(), out.mask.bool().cpu()
    states = {c: tokens[i][mask[i]].numpy() for i, c in enumerate(distinct)}
    return [[states[c] for c in caps] for caps in caption_lists]


def encode_shards(bundle: str | Path, shards: Sequence[str], out_dir: str | Path, data_dir: str | None = None,
                  batch_size: int = 8, device: str = "cpu", text_encoder: str | None = None,
                  max_vertices: int | None = None, num_workers: int = 0, shard_samples: int = 1000,
                  progress: bool = False, normalise: str = "rest", lock_timeout: float | None = None,
                  force: bool = False, log=None, clip_start_only: bool = False) -> list[dict]:
    """Stream ``shards`` (any spec resolve_shards takes) through the frozen VAE once.
    ``normalise``: "rest" (default) re-scales each clip by its rest pose first, as animate()
    normalises a mesh at sampling (geometry.rest_normalise; the stored rest pose, center and
    scale are the re-scaled ones), "prep" keeps data_prep's coordinates.
    ``clip_start_only``: encode only the windows that begin at frame 0 of their clip (what a
    generator trained with data.clip_start_only reads; every latent records its window start).
    The run holds out_dir's lock (data_prep.lock: one writer at a time, data_prep included;
    OutputBusy after ``lock_timeout`` seconds), removes what killed runs left, keeps a
    published folder that is already up to date (unless ``force``) and writes each other
    folder hidden, publishing it by rename when complete. ``log`` receives status lines.
    Returns the manifests of the output folders (written or kept), one per folder."""
    from amm_lightning.data.pipeline import NORMALISE_MODES
    from amm_lightning.data.sources import resolve_shards

    if batch_size < 1:
        raise EncodeError(f"--batch-size must be >= 1, got {batch_size}")
    if normalise not in NORMALISE_MODES:
        raise EncodeError(f"--normalise must be one of {NORMALISE_MODES}, got {normalise!r}")
    log = log or (lambda line: None)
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
    out_root.mkdir(parents=True, exist_ok=True)
    manifests = []
    with output_lock(out_root, timeout=lock_timeout, log=log, tool="encode_latents"):
        for line in clean_stale_folders(out_root, ".*"):
            log(line)
        for name, group_urls in groups.items():
            settings = {"vae_bundle_hash": vae.hash, "text_encoder": encoder_id, "source_shards": group_urls,
                        "source_stat": _source_stat(group_urls), "normalise": normalise,
                        "max_vertices": max_vertices, "shard_samples": int(shard_samples),
                        "token_idx": True}  # folders written before token_idx.npy are re-encoded
            if clip_start_only:  # only when set, so folders encoded before the option stay up to date
                settings["clip_start_only"] = True
            if encoder_id is not None:  # text folders written before texts.npy (every phrasing) are re-encoded
                settings["every_caption"] = True
            current = _current_folder(out_root / name, settings)
            if current is not None and not force:
                log(f"{out_root / name}: up to date (same VAE bundle, sources and options), kept")
                manifests.append(current)
                continue
            info = {"vae_bundle": str(bundle), "vae_bundle_hash": vae.hash,
                    "latent_dim": int(getattr(vae.net, "latent_dim", 32)), "text_encoder": encoder_id,
                    "source_shards": group_urls, "normalise": normalise, "encode_settings": settings}
            writer = LatentFolderWriter(out_root, name, shard_samples)
            try:
                skipped = _encode_folder(vae, encoder, group_urls, writer, batch_size, device, max_vertices,
                                         num_workers, normalise, progress, clip_start_only)
                manifests.append(writer.close({**info, "skipped": skipped}))
                writer.publish()
            except BaseException:
                writer.discard()  # a failed folder leaves its previous version
                raise
    return manifests


def _encode_folder(vae: FrozenVAE, encoder, urls: list[str], writer: LatentFolderWriter, batch_size: int,
                   device: str, max_vertices: int | None, num_workers: int, normalise: str,
                   progress: bool, clip_start_only: bool = False) -> int:
    """Encode the mesh shards ``urls`` into ``writer``; -> the number of samples skipped."""
    from torch.utils.data import DataLoader

    from amm_lightning.data.datamodule import DEFAULT_VERTEX_BUCKETS
    from amm_lightning.data.pipeline import MeshStream, StreamSpec

    stream = MeshStream(StreamSpec(urls=urls, frames=1 << 20, vertex_buckets=DEFAULT_VERTEX_BUCKETS,
                                   batch_size=batch_size, train=False, max_vertices=max_vertices,
                                   compute_normals=True, normalise=normalise, clip_start_only=clip_start_only))
    skipped, t0 = 0, time.time()
    for batch in DataLoader(stream, batch_size=None, num_workers=num_workers):
        skipped += int(batch.get("skipped", 0))
        dev = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
        lat = {k: v.cpu() for k, v in encode_mesh_batch(vae.net, dev).items()}
        caption_lists = batch["caption_lists"]  # first of each: the caption
        texts = _caption_states(encoder, caption_lists) if encoder is not None else None
        for b, key in enumerate(batch["keys"]):
            nv = int(batch["num_vertices"][b])
            k = int(lat["token_mask"][b].sum())
            c = int(lat["chunk_mask"][b].sum())
            faces = batch["faces"][b]
            meta = {
                "key": key, "caption": batch["captions"][b], "num_chunks": c, "num_tokens": k,
                **({"captions": caption_lists[b]} if len(caption_lists[b]) > 1 else {}),
                "num_frames": int(batch["frame_mask"][b].sum()), "num_vertices": nv,
                "start": int(batch["starts"][b]),
                "center": [float(x) for x in batch["center"][b]], "scale": float(batch["scale"][b]),
            }
            raw = encode_latent_sample(
                key, lat["shape_latent"][b, :k].numpy(), lat["mu"][b, :c, :k].numpy(),
                lat["logvar"][b, :c, :k].numpy(), batch["vertices"][b, 0, :nv].numpy(),
                faces[(faces >= 0).all(-1)].numpy(), meta,
                None if texts is None else texts[b][0], lat["token_idx"][b, :k].numpy(),
                None if texts is None or len(texts[b]) < 2 else texts[b])
            writer.write(raw, c, k)
        if progress:
            print(f"\r[encode_latents] {writer.name}: {sum(writer.shard_samples)} samples "
                  f"({time.time() - t0:.0f}s)", end="", file=sys.stderr)
    if progress:
        print(file=sys.stderr)
    return skipped


def _log(line: str) -> None:
    print(f"encode_latents: {line}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    """Exit status 0 done, 2 bad input, 3 when another run holds --out past --lock-timeout."""
    from amm_lightning.data.pipeline import NORMALISE_MODES
    from data_prep.helpfmt import DefaultsHelpFormatter

    p = argparse.ArgumentParser(prog="python -m amm_lightning.encode_latents", description=__doc__.split("\n\n")[0],
                                formatter_class=DefaultsHelpFormatter)
    p.add_argument("--bundle", required=True, help="VAE bundle folder (amm_lightning.export output)")
    p.add_argument("--shards", required=True, nargs="+", help="shard specs: subset names, paths, globs, URLs")
    p.add_argument("--data-dir", default=None, help="root that subset names resolve under")
    p.add_argument("--out", required=True, help="latent root to write (one folder per input folder)")
    p.add_argument("--batch-size", type=int, default=8, help="samples per batch")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ...")
    p.add_argument("--text-encoder", default=None,
                   help="also cache this frozen text encoder's states of each caption (of every phrasing, for "
                        "a clip that has several) (e.g. minilm)")
    p.add_argument("--max-vertices", type=int, default=None, help="skip larger meshes (None: keep all)")
    p.add_argument("--num-workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--shard-samples", type=int, default=1000, help="samples per output shard")
    p.add_argument("--normalise", default="rest", choices=list(NORMALISE_MODES),
                   help="rest: scale each clip by its rest pose, as sampling does; prep: as data_prep wrote it")
    p.add_argument("--clip-start-only", action="store_true",
                   help="only windows that begin at frame 0 of their clip (for data.clip_start_only)")
    p.add_argument("--lock-timeout", type=float, default=None, metavar="SECONDS",
                   help="when another run (encode_latents, data_prep) uses --out, wait at most this long, "
                        "then exit 3 (0: do not wait; None: wait until it is done)")
    p.add_argument("--force", action="store_true",
                   help="re-encode folders that are already up to date (same VAE, sources and options)")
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
                                  progress=not args.quiet and sys.stderr.isatty(), normalise=args.normalise,
                                  lock_timeout=args.lock_timeout, force=args.force, log=_log,
                                  clip_start_only=args.clip_start_only)
    except OutputBusy as e:
        print(f"encode_latents: error: {e}", file=sys.stderr)
        return 3
    except (EncodeError, FileNotFoundError, ValueError) as e:
        print(f"encode_latents: error: {e}", file=sys.stderr)
        return 2
    for m in manifests:
        print(f"[encode_latents] {Path(args.out) / m['subset']}: {m['num_samples']} samples in "
              f"{len(m['shards'])} shard(s), VAE {m['vae_bundle_hash'][:12]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
