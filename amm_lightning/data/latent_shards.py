"""Latent shards: the frozen VAE's encoding of mesh shards, for SGTT training (writer:
``amm_lightning.encode_latents``; reader: ``latent_datamodule``). The one definition of
the layout; both sides import it.

Layout: one folder per source subset, same name as the raw subset, so the stage configs of
conf/data/ resolve unchanged against the latent root::

    OUT/<subset>/<subset>-latents-000000.tar
    OUT/<subset>/manifest.json       (the LATENT_MANIFEST_FIELDS below)

Tar members per sample (arrays as .npy without pickle, as data_prep/schema.py does):

    <key>.shape_latent.npy  (n, 32) float32  deterministic shape latent V0^n
    <key>.mu.npy            (C, n, 32) float32  posterior mean per chunk
    <key>.logvar.npy        (C, n, 32) float32  posterior log-variance per chunk
    <key>.rest.npy          (N, 3) float32   rest pose (normalised), for sampling runs
    <key>.faces.npy         (M, 3) int32     faces of the rest pose
    <key>.token_idx.npy     (n,) int32       optional: each token's FPS vertex (index into rest):
                                             token_pos = rest[token_idx] (SGTT token_pos_bands)
    <key>.text.npy          (L, D) float16   optional: frozen text encoder states of the
                                             caption (valid tokens only)
    <key>.texts.npy         (K, L, D) float16  optional, with text_lengths.npy (K,) int32: the
                                             states of every caption of the clip (meta
                                             "captions", K >= 2; row 0 is the caption's),
                                             zero-padded to the longest; a training stream
                                             draws one per visit (LatentSample.with_caption)
    <key>.meta.json         key, caption, num_chunks, num_tokens, num_frames, num_vertices,
                            center, scale

Only the n valid tokens of a sample are stored (FPS puts them first), so the token mask is
``arange(n_batch) < num_tokens``; every one of the C = ceil(T/16) stored chunks holds real
frames, so the chunk mask is ``arange(C_batch) < num_chunks``. Latents are stored raw (not
normalised): the trainer normalises them with the VAE bundle's latent statistics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from data_prep.schema import npy_bytes, npy_load

LATENT_FORMAT_VERSION = 1
LATENT_KIND = "sgtt_latents"
MANIFEST_NAME = "manifest.json"  # same name as raw subsets: sources.resolve_shards reads it

SHAPE_KEY = "shape_latent.npy"
MU_KEY = "mu.npy"
LOGVAR_KEY = "logvar.npy"
REST_KEY = "rest.npy"
FACES_KEY = "faces.npy"
TEXT_KEY = "text.npy"
TOKEN_IDX_KEY = "token_idx.npy"
TEXTS_KEY = "texts.npy"
TEXT_LENGTHS_KEY = "text_lengths.npy"
META_KEY = "meta.json"
REQUIRED_MEMBERS = (SHAPE_KEY, MU_KEY, LOGVAR_KEY, REST_KEY, FACES_KEY, META_KEY)
META_FIELDS = ("caption", "num_chunks", "num_tokens", "num_frames", "num_vertices", "center", "scale")

LATENT_MANIFEST_FIELDS = (
    "kind",  # "sgtt_latents"
    "latent_format_version",
    "subset",  # folder name (the raw subset it came from)
    "vae_bundle",  # path of the bundle as given to encode_latents (informative)
    "vae_bundle_hash",  # bundle_hash() of it: what readers check
    "latent_dim",
    "text_encoder",  # null, or {"name", "weights_hash", "dim"} when text.npy is present
    "num_samples",
    "shards",
    "shard_samples",
    "chunk_histogram",
    "token_histogram",
    "source_shards",
    "normalise",  # "rest" or "prep" (encode_latents --normalise)
    "encode_settings",  # what a rerun compares to keep the folder (VAE, text encoder, sources, options)
)


class LatentShardError(ValueError):
    """A latent sample or manifest that does not follow this format (message names it)."""


class VAEMismatchError(LatentShardError):
    """Latent shards encoded with a different VAE bundle than the one in use."""


@dataclass
class LatentSample:
    key: str
    shape_latent: np.ndarray  # (n, D) float32
    mu: np.ndarray  # (C, n, D) float32
    logvar: np.ndarray  # (C, n, D) float32
    rest: np.ndarray  # (N, 3) float32
    faces: np.ndarray  # (M, 3) int64
    meta: dict[str, Any]
    text: np.ndarray | None = None  # (L, D_text) float32
    token_idx: np.ndarray | None = None  # (n,) int64, rows of rest
    texts: np.ndarray | None = None  # (K, L, D_text) float32: every caption's states, zero-padded
    text_lengths: np.ndarray | None = None  # (K,) int64 valid tokens per row of texts

    @property
    def num_tokens(self) -> int:
        return self.shape_latent.shape[0]

    @property
    def num_chunks(self) -> int:
        return self.mu.shape[0]

    @property
    def token_pos(self) -> np.ndarray | None:
        """(n, 3) each token's rest position, or None (latents written before token_idx.npy)."""
        return None if self.token_idx is None else self.rest[self.token_idx]

    @property
    def caption(self) -> str:
        return str(self.meta.get("caption", ""))

    @property
    def num_captions(self) -> int:
        """How many captions the sample has cached states of (1 without texts.npy)."""
        return 1 if self.texts is None else int(self.texts.shape[0])

    def with_caption(self, i: int) -> "LatentSample":
        """The same sample conditioned on its i-th caption (meta "captions"[i], texts[i]):
        the draw a training stream makes, so each visit of a clip may read another phrasing."""
        if self.texts is None or self.text_lengths is None:
            raise IndexError(f"{self.key}: no cached states of more than one caption")
        meta = {**self.meta, "caption": str(self.meta["captions"][i])}
        text = self.texts[i, :int(self.text_lengths[i])]
        return replace(self, meta=meta, text=text)


def encode_latent_sample(key: str, shape_latent: np.ndarray, mu: np.ndarray, logvar: np.ndarray,
                         rest: np.ndarray, faces: np.ndarray, meta: dict[str, Any],
                         text: np.ndarray | None = None, token_idx: np.ndarray | None = None,
                         texts: list[np.ndarray] | None = None) -> dict[str, Any]:
    """The dict webdataset's TarWriter takes (member name -> bytes). Validates first.
    ``texts``: the states (L_k, D) of every caption in meta["captions"] (two or more; the
    first is ``text``'s caption), stored padded as texts.npy + text_lengths.npy."""
    padded, lengths = None, None
    if texts is not None and len(texts) > 1:
        lengths = np.array([len(t) for t in texts], np.int64)
        padded = np.zeros((len(texts), int(lengths.max()), np.asarray(texts[0]).shape[-1]), np.float32)
        for i, t in enumerate(texts):
            padded[i, :len(t)] = np.asarray(t, np.float32)
    sample = LatentSample(key, np.asarray(shape_latent, np.float32), np.asarray(mu, np.float32),
                          np.asarray(logvar, np.float32), np.asarray(rest, np.float32),
                          np.asarray(faces).astype(np.int64), dict(meta),
                          None if text is None else np.asarray(text, np.float32),
                          None if token_idx is None else np.asarray(token_idx).astype(np.int64),
                          padded, lengths)
    validate_latent_sample(key, sample)
    raw = {
        "__key__": key,
        SHAPE_KEY: npy_bytes(sample.shape_latent),
        MU_KEY: npy_bytes(sample.mu),
        LOGVAR_KEY: npy_bytes(sample.logvar),
        REST_KEY: npy_bytes(sample.rest),
        FACES_KEY: npy_bytes(sample.faces.astype(np.int32)),
        META_KEY: json.dumps(sample.meta, sort_keys=True).encode("utf-8"),
    }
    if sample.text is not None:
        raw[TEXT_KEY] = npy_bytes(sample.text.astype(np.float16))
    if sample.token_idx is not None:
        raw[TOKEN_IDX_KEY] = npy_bytes(sample.token_idx.astype(np.int32))
    if sample.texts is not None:
        raw[TEXTS_KEY] = npy_bytes(sample.texts.astype(np.float16))
        raw[TEXT_LENGTHS_KEY] = npy_bytes(sample.text_lengths.astype(np.int32))
    return raw


def decode_latent_sample(raw: dict[str, Any]) -> LatentSample:
    """Raw tar member group -> LatentSample. Raises LatentShardError naming shard and key."""
    key = raw.get("__key__", "?")
    where = f"{raw.get('__url__', '?')}:{key}"
    missing = [m for m in REQUIRED_MEMBERS if m not in raw]
    if missing:
        raise LatentShardError(f"{where}: missing members {missing} (not a latent shard? "
                               "make one with python -m amm_lightning.encode_latents)")
    try:
        sample = LatentSample(
            key=key,
            shape_latent=npy_load(raw[SHAPE_KEY]).astype(np.float32),
            mu=npy_load(raw[MU_KEY]).astype(np.float32),
            logvar=npy_load(raw[LOGVAR_KEY]).astype(np.float32),
            rest=npy_load(raw[REST_KEY]).astype(np.float32),
            faces=npy_load(raw[FACES_KEY]).astype(np.int64),
            meta=json.loads(raw[META_KEY].decode("utf-8")),
            text=npy_load(raw[TEXT_KEY]).astype(np.float32) if TEXT_KEY in raw else None,
            token_idx=npy_load(raw[TOKEN_IDX_KEY]).astype(np.int64) if TOKEN_IDX_KEY in raw else None,
            texts=npy_load(raw[TEXTS_KEY]).astype(np.float32) if TEXTS_KEY in raw else None,
            text_lengths=npy_load(raw[TEXT_LENGTHS_KEY]).astype(np.int64) if TEXT_LENGTHS_KEY in raw else None,
        )
    except Exception as e:  # corrupt member
        raise LatentShardError(f"{where}: unreadable member ({type(e).__name__}: {e})") from e
    validate_latent_sample(where, sample)
    return sample


def validate_latent_sample(where: str, s: LatentSample) -> None:
    if s.shape_latent.ndim != 2:
        raise LatentShardError(f"{where}: shape_latent must be (n, D), got {s.shape_latent.shape}")
    n, D = s.shape_latent.shape
    if n < 1:
        raise LatentShardError(f"{where}: no latent tokens")
    if s.mu.ndim != 3 or s.mu.shape[1:] != (n, D) or s.mu.shape[0] < 1:
        raise LatentShardError(f"{where}: mu must be (C, {n}, {D}), got {s.mu.shape}")
    if s.logvar.shape != s.mu.shape:
        raise LatentShardError(f"{where}: logvar {s.logvar.shape} != mu {s.mu.shape}")
    for name, a in (("shape_latent", s.shape_latent), ("mu", s.mu), ("logvar", s.logvar), ("rest", s.rest)):
        if not np.isfinite(a).all():
            raise LatentShardError(f"{where}: {name} contains NaN or Inf")
    if s.rest.ndim != 2 or s.rest.shape[1] != 3 or s.rest.shape[0] < n:
        raise LatentShardError(f"{where}: rest must be (N >= {n}, 3), got {s.rest.shape}")
    if s.faces.ndim != 2 or s.faces.shape[1] != 3 or (s.faces.size and (s.faces.min() < 0
                                                                          or s.faces.max() >= s.rest.shape[0])):
        raise LatentShardError(f"{where}: faces must be (M, 3) with indices in [0, {s.rest.shape[0]})")
    if s.token_idx is not None and (s.token_idx.shape != (n,) or (s.token_idx.min() < 0
                                                                  or s.token_idx.max() >= s.rest.shape[0])):
        raise LatentShardError(f"{where}: token_idx must be ({n},) with indices in [0, {s.rest.shape[0]}), "
                               f"got shape {s.token_idx.shape}")
    if s.text is not None and (s.text.ndim != 2 or s.text.shape[0] < 1 or not np.isfinite(s.text).all()):
        raise LatentShardError(f"{where}: text must be finite (L >= 1, D), got {s.text.shape}")
    if not isinstance(s.meta, dict):
        raise LatentShardError(f"{where}: meta.json is not an object")
    if (s.texts is None) != (s.text_lengths is None):
        raise LatentShardError(f"{where}: {TEXTS_KEY} and {TEXT_LENGTHS_KEY} come together")
    if s.texts is not None:
        _validate_texts(where, s)
    lacking = [f for f in META_FIELDS if f not in s.meta]
    if lacking:
        raise LatentShardError(f"{where}: meta.json lacks {lacking}")
    if (int(s.meta["num_chunks"]), int(s.meta["num_tokens"])) != (s.mu.shape[0], n):
        raise LatentShardError(f"{where}: meta num_chunks/num_tokens {s.meta['num_chunks']}/"
                               f"{s.meta['num_tokens']} do not match arrays {s.mu.shape[0]}/{n}")


def _validate_texts(where: str, s: LatentSample) -> None:
    """texts.npy (K, L, D) against text_lengths.npy (K,), meta "captions" (K) and text.npy."""
    caps = s.meta.get("captions")
    K = s.texts.shape[0] if s.texts.ndim == 3 else -1
    if K < 2 or s.text_lengths.shape != (K,) or not isinstance(caps, list) or len(caps) != K:
        raise LatentShardError(f"{where}: texts must be (K >= 2, L, D) with K text_lengths and K meta captions, "
                               f"got {s.texts.shape}, {s.text_lengths.shape}, "
                               f"{len(caps) if isinstance(caps, list) else caps!r} captions")
    if s.text_lengths.min() < 1 or s.text_lengths.max() > s.texts.shape[1] or not np.isfinite(s.texts).all():
        raise LatentShardError(f"{where}: text_lengths must be in [1, {s.texts.shape[1]}] and texts finite")
    if s.text is not None and s.text.shape[1] != s.texts.shape[2]:
        raise LatentShardError(f"{where}: texts width {s.texts.shape[2]} != text width {s.text.shape[1]}")


# ------------------------------------------------------------------------ manifests

def encode_command(folder: str, vae_bundle: str | None, manifest: dict | None = None,
                   text_encoder: str | None = None) -> str:
    """The encode_latents command line that (re)makes latent folder ``folder`` with
    ``vae_bundle``: the mesh shards it came from when its manifest names them."""
    from amm_lightning.data.sources import is_subset_name

    root, name = shard_folder(folder), folder.rstrip("/").rsplit("/", 1)[-1]
    sources = (manifest or {}).get("source_shards") or [None]
    src = shard_folder(sources[0]) if isinstance(sources[0], str) else None
    if src is None:
        shards = f"--data-dir <mesh shard root> --shards {name}"
    elif is_subset_name(src.rsplit("/", 1)[-1]):
        shards = f"--data-dir {shard_folder(src)} --shards {src.rsplit('/', 1)[-1]}"
    else:
        shards = f"--shards '{src}/*.tar'"
    text = f" --text-encoder {text_encoder}" if text_encoder else ""
    return (f"python -m amm_lightning.encode_latents --bundle {vae_bundle or '<VAE bundle>'} {shards} "
            f"--out {root}{text}")


def read_latent_manifest(folder: str, vae_bundle: str | None = None) -> dict:
    """manifest.json of a latent folder (local or fsspec URL); LatentShardError, one line
    "<folder>: <problem> (<what to run>)", when it is missing, is not a latent manifest or
    names shards outside its folder. ``vae_bundle`` goes into the suggested command."""
    from amm_lightning.data.sources import read_manifest

    try:
        manifest = read_manifest(folder)
    except FileNotFoundError as e:  # not JSON
        raise LatentShardError(f"{e} (re-encode: {encode_command(folder, vae_bundle)})") from None
    except Exception as e:  # a URL fsspec cannot open
        raise LatentShardError(f"{folder}: cannot read {MANIFEST_NAME} ({type(e).__name__}: {e})") from None
    if manifest is None:
        raise LatentShardError(f"{folder}: no {MANIFEST_NAME}, so not a finished encode_latents output (a killed "
                               f"or running one publishes nothing) (encode them: {encode_command(folder, vae_bundle)})")
    if not isinstance(manifest, dict) or manifest.get("kind") != LATENT_KIND:
        kind = manifest.get("kind") if isinstance(manifest, dict) else None
        raise LatentShardError(f"{folder}: {MANIFEST_NAME} is not a latent manifest (kind={kind!r}; mesh "
                               "shards?) (train on mesh shards with data.source=raw, or encode them: "
                               f"{encode_command(folder, vae_bundle)})")
    version = manifest.get("latent_format_version")
    if version != LATENT_FORMAT_VERSION:
        raise LatentShardError(f"{folder}: {MANIFEST_NAME} has latent_format_version {version!r}, this code "
                               f"reads {LATENT_FORMAT_VERSION} (re-encode: "
                               f"{encode_command(folder, vae_bundle, manifest)})")
    shards = manifest.get("shards")
    odd = [s for s in shards if not isinstance(s, str) or not s or "/" in s or "\\" in s or ":" in s] \
        if isinstance(shards, list) else [shards]
    if odd:  # e.g. "pipe:..." (a command), "../x.tar": a manifest lists the files of its own folder
        raise LatentShardError(f"{folder}: {MANIFEST_NAME} names shard {odd[0]!r:.80}, not a file of this folder "
                               f"(re-encode: {encode_command(folder, vae_bundle, manifest)})")
    return manifest


def shard_folder(url: str) -> str:
    return url.rsplit("/", 1)[0] if "/" in url else "."


def check_latent_shards(urls: list[str], vae_hash: str | None, text_encoder: dict | None = None,
                        vae_bundle: str | None = None) -> list[dict]:
    """Read the manifest of every folder the shards come from and refuse a mismatch:
    latents made by another VAE bundle (VAEMismatchError), or cached text states of another
    encoder (LatentShardError). ``vae_hash``: the hash, or the hashes accepted (the current and
    the pre-v2 one, see bundle_hash_matches); None skips the VAE check (tools only);
    ``vae_bundle`` (the path) goes into the suggested command. Returns the manifests, each
    with its folder under "folder"."""
    manifests = []
    for folder in dict.fromkeys(shard_folder(u) for u in urls):
        m = read_latent_manifest(folder, vae_bundle)
        accepted = (vae_hash,) if isinstance(vae_hash, str) or vae_hash is None else tuple(vae_hash)
        if vae_hash is not None and m.get("vae_bundle_hash") not in accepted:
            cached = m.get("text_encoder") or {}
            in_use = f"{vae_bundle} " if vae_bundle else ""
            raise VAEMismatchError(
                f"{folder}: latents were encoded by VAE bundle {m.get('vae_bundle')!r} (hash "
                f"{str(m.get('vae_bundle_hash'))[:12]}...), not the bundle in use {in_use}(hash "
                f"{accepted[0][:12]}...) (re-encode with this VAE bundle: "
                f"{encode_command(folder, vae_bundle, m, cached.get('name'))})")
        m = {**m, "folder": folder}
        cached = m.get("text_encoder")
        if cached and text_encoder and cached.get("weights_hash") != text_encoder.get("weights_hash"):
            raise LatentShardError(text_mismatch(m, text_encoder, vae_bundle))
        manifests.append(m)
    return manifests


def text_mismatch(manifest: dict, ours: dict, vae_bundle: str | None) -> str:
    """The one-line refusal of a latent folder (a manifest of check_latent_shards) whose cached
    text states come from another encoder than ``ours`` ({name, weights_hash})."""
    cached, folder = manifest.get("text_encoder") or {}, str(manifest.get("folder") or manifest.get("subset"))
    return (f"{folder}: the latent shards cache text states of encoder {cached.get('name')!r} (weights "
            f"{str(cached.get('weights_hash'))[:12]}...), the model uses {ours.get('name')!r} (weights "
            f"{str(ours.get('weights_hash'))[:12]}...) (re-encode with this text encoder: "
            f"{encode_command(folder, vae_bundle, manifest, ours.get('name'))})")
