"""SGTT data: mesh shards encoded on the fly by the frozen VAE, or cached latent shards.

``SGTTDataModule(source="raw")`` is exactly ``MeshDataModule``: the SGTT module sees a mesh
batch and encodes it with its frozen VAE. ``source="latents"`` streams the shards that
``python -m amm_lightning.encode_latents`` wrote (latent_shards.py), bucketed by chunk
count and token count, and refuses shards encoded by another VAE bundle than
``vae_bundle`` (compared by bundle hash at setup). Stages, curriculum, rank/worker
splitting and the trainer settings are those of MeshDataModule (datamodule.py).

Latent batch (collate_latents), one chunk count per batch:
    shape_latent (B, n, D) float32   V0^n, padding 0
    mu, logvar   (B, C, n, D) float32 posterior moments, padding 0
    token_mask   (B, n) bool;  chunk_mask (B, C) bool
    num_tokens, num_chunks, num_frames (B,) int64
    text (B, L, D_text) float32 + text_mask (B, L) bool: only when every sample has cached text
    rest_vertices list of (N_i, 3) float32, rest_faces list of (M_i, 3) int64 (sampling runs)
    center (B, 3), scale (B,), captions, keys, skipped
"""

from __future__ import annotations

from dataclasses import replace
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch

from amm_lightning.data.datamodule import MeshDataModule
from amm_lightning.bundles import bundle_hash, legacy_bundle_hash
from amm_lightning.data.latent_shards import (MANIFEST_NAME, LatentSample, LatentShardError,
                                              check_latent_shards, decode_latent_sample, encode_command,
                                              read_latent_manifest)
from amm_lightning.data.pipeline import MeshStream, SkipCounter, StreamSpec
from amm_lightning.data.sources import is_subset_name, join_path
from data_prep.schema import num_chunks

# n = N / 8 tokens for the vertex buckets of datamodule.DEFAULT_VERTEX_BUCKETS
DEFAULT_TOKEN_BUCKETS = (8, 16, 32, 64, 96, 128, 192, 256, 384, 512, 768, 1024)


def collate_latents(samples: list[LatentSample], skipped: int = 0) -> dict:
    """Pad to the batch's largest token count (and text length); one chunk count."""
    if not samples:
        raise ValueError("empty batch")
    C = samples[0].num_chunks
    if any(s.num_chunks != C for s in samples):
        raise ValueError("a latent batch must have one chunk count")
    B, D = len(samples), samples[0].shape_latent.shape[1]
    n = max(s.num_tokens for s in samples)
    shape = np.zeros((B, n, D), np.float32)
    mu = np.zeros((B, C, n, D), np.float32)
    logvar = np.zeros((B, C, n, D), np.float32)
    token_mask = np.zeros((B, n), bool)
    for b, s in enumerate(samples):
        k = s.num_tokens
        shape[b, :k], mu[b, :, :k], logvar[b, :, :k] = s.shape_latent, s.mu, s.logvar
        token_mask[b, :k] = True
    batch = {
        "shape_latent": torch.from_numpy(shape),
        "mu": torch.from_numpy(mu),
        "logvar": torch.from_numpy(logvar),
        "token_mask": torch.from_numpy(token_mask),
        "chunk_mask": torch.ones(B, C, dtype=torch.bool),
        "num_tokens": torch.tensor([s.num_tokens for s in samples], dtype=torch.int64),
        "num_chunks": torch.full((B,), C, dtype=torch.int64),
        "num_frames": torch.tensor([int(s.meta["num_frames"]) for s in samples], dtype=torch.int64),
        "rest_vertices": [torch.from_numpy(s.rest) for s in samples],
        "rest_faces": [torch.from_numpy(s.faces) for s in samples],
        "center": torch.tensor([list(map(float, s.meta["center"])) for s in samples], dtype=torch.float32),
        "scale": torch.tensor([float(s.meta["scale"]) for s in samples], dtype=torch.float32),
        "captions": [s.caption for s in samples],
        "keys": [s.key for s in samples],
        "skipped": torch.tensor(int(skipped), dtype=torch.int64),
    }
    if all(s.token_idx is not None for s in samples):  # the tokens' rest positions (SGTT token_pos_bands)
        pos = np.zeros((B, n, 3), np.float32)
        for b, s in enumerate(samples):
            pos[b, :s.num_tokens] = s.token_pos
        batch["token_pos"] = torch.from_numpy(pos)
    if all(s.text is not None for s in samples):
        L, Dt = max(s.text.shape[0] for s in samples), samples[0].text.shape[1]
        if any(s.text.shape[1] != Dt for s in samples):
            raise ValueError("cached text states of different widths in one batch")
        text = np.zeros((B, L, Dt), np.float32)
        text_mask = np.zeros((B, L), bool)
        for b, s in enumerate(samples):
            text[b, :s.text.shape[0]] = s.text
            text_mask[b, :s.text.shape[0]] = True
        batch["text"], batch["text_mask"] = torch.from_numpy(text), torch.from_numpy(text_mask)
    return batch


class LatentStream(MeshStream):
    """IterableDataset of collated latent batches (same splitting/shuffling/quota rules as
    MeshStream: training resamples shards forever, evaluation reads each sample once).
    In its StreamSpec, ``vertex_buckets`` holds token-count bucket edges and ``max_tokens``
    bounds padded tokens x chunks x batch size."""

    def _decoded(self, raws: Iterable[dict], rng: np.random.Generator,
                 counter: SkipCounter) -> Iterator[LatentSample]:
        s = self.spec
        for raw in raws:
            try:
                sample = decode_latent_sample(raw)
            except LatentShardError as exn:
                counter.skip(str(exn), "bad latent sample")
                continue
            counter.ok()
            if s.max_vertices is not None and sample.rest.shape[0] > s.max_vertices:
                counter.filter(f"more than max_vertices={s.max_vertices} vertices")
                continue
            if sample.num_chunks > num_chunks(s.frames):
                # encoded windows cannot be cropped: a longer one means the stage names the
                # wrong folder (counted, so a stream of only such samples stops with an error)
                counter.skip(f"{raw.get('__url__', '?')}:{sample.key}: {sample.num_chunks} chunks, more than "
                             f"the stage's {s.frames} frames allow (encode that stage's own subset)",
                             "more chunks than the stage's frames")
                continue
            if s.clip_start_only and sample.meta.get("start") != 0:
                if "start" not in sample.meta:
                    counter.skip(f"{raw.get('__url__', '?')}:{sample.key}: no window start recorded (encoded before "
                                 "clip_start_only existed): re-encode with encode_latents", "no window start")
                else:
                    counter.filter("window does not start at frame 0 of its clip (clip_start_only)")
                continue
            drawn = s.caption_draw(sample.num_captions, rng)  # another phrasing of the clip per visit
            if drawn is not None:
                sample = sample.with_caption(drawn)
            yield sample

    # MeshStream's iteration (endless persistent training stream, evaluation split) with
    # latent buckets and collation
    def _size_of(self, sample: LatentSample) -> tuple[int, int]:
        return sample.num_tokens, sample.num_chunks

    def _collate(self, group: list, skipped: int) -> dict:
        return collate_latents(group, skipped=skipped)


class SGTTDataModule(MeshDataModule):
    """MeshDataModule with a ``source`` switch (see the module docstring).

    Args (besides MeshDataModule's):
        source: "raw" (mesh shards, the module encodes) or "latents" (encode_latents output;
            ``data_dir`` is then the latent root and stage specs name its folders).
        vae_bundle: the VAE bundle the model uses; latent shards whose manifest records a
            different bundle hash are refused at setup. None skips the check (not advised).
        token_buckets: token-count bucket edges for latent batches.
        text_encoder_id: {"name", "weights_hash"} of the model's text encoder; cached text
            states of another encoder are refused (None: not checked).
    """

    def __init__(self, *args, source: str = "raw", vae_bundle: str | None = None,
                 token_buckets: Sequence[int] = DEFAULT_TOKEN_BUCKETS,
                 text_encoder_id: dict | None = None, **kwargs):
        # generator data is normalised as at sampling (by the rest pose): see MeshDataModule
        kwargs.setdefault("normalise", "rest")
        super().__init__(*args, **kwargs)
        if source not in ("raw", "latents"):
            raise ValueError(f"data.source must be 'raw' or 'latents', got {source!r}")
        self.source = source
        self.vae_bundle = None if vae_bundle is None else str(vae_bundle)
        self.token_buckets = sorted(int(e) for e in token_buckets)
        self.text_encoder_id = text_encoder_id
        self.manifests: list[dict] = []
        self._vae_hash: str | None = None

    @property
    def vae_hash(self) -> str | None:
        if self._vae_hash is None and self.vae_bundle is not None:
            self._vae_hash = bundle_hash(self.vae_bundle)
        return self._vae_hash

    def setup(self, stage: str | None = None) -> None:
        super().setup(stage)
        if self.source != "latents":
            return
        urls: list[str] = []
        for key in list(self._urls):
            urls.extend(self._urls[key])
        accepted = None if self.vae_bundle is None else (self.vae_hash, legacy_bundle_hash(self.vae_bundle))
        self.manifests = check_latent_shards(urls, accepted, self.text_encoder_id,  # accepted: pre-v2 latents too
                                             self.vae_bundle)

    def _resolve(self, spec) -> list[str]:
        """Latent specs: a folder named by its subset name must hold a latent manifest
        (checked before its shards are listed), a spec that resolves to nothing says how to
        make the latents, and ``pipe:`` shards are refused (no folder, so no manifest to check
        the VAE bundle against). Every refusal is one LatentShardError line."""
        if self.source != "latents" or repr(spec) in self._urls:
            return super()._resolve(spec)
        parts = [str(x).strip() for item in ([spec] if isinstance(spec, str) else list(spec))
                 for x in str(item).split("::") if str(x).strip()]
        for part in parts:
            if is_subset_name(part) and self.data_dir is not None:
                read_latent_manifest(join_path(self.data_dir, part), self.vae_bundle)
        try:
            urls = super()._resolve(spec)
        except FileNotFoundError as e:
            folder = join_path(self.data_dir or ".", parts[0] if parts else "?")
            raise LatentShardError(f"{' '.join(str(e).split())} (encode the latents: "
                                   f"{encode_command(folder, self.vae_bundle)})") from None
        piped = [u for u in urls if u.startswith("pipe:")]
        if piped:
            raise LatentShardError(f"{piped[0]}: a pipe: shard has no folder, so no {MANIFEST_NAME} to check the "
                                   "VAE bundle against (name the latent folder itself: a local path, or an "
                                   "fsspec URL such as s3://bucket/latents)")
        return urls

    def latent_stats_batches(self, max_batches: int | None = None) -> Iterator[dict]:
        """One read (no shuffling, this rank's share) of every stage's training subset, for
        the SGTT's own latent statistics; at most ``max_batches`` in all, split evenly over
        the stages so every chunk count of the curriculum counts."""
        seen: set = set()
        stages = [st for st in self.stages if repr(st.train) not in seen and not seen.add(repr(st.train))]
        per_stage = None if max_batches is None else max(1, int(max_batches) // max(1, len(stages)))
        r, w = self._rank_world()
        for st in stages:
            spec = StreamSpec(urls=self._resolve(st.train), frames=st.frames, vertex_buckets=self.vertex_buckets,
                              batch_size=st.batch_size, max_tokens=st.max_tokens, train=False, seed=self.seed,
                              rank=r, world_size=w, min_frames=self.min_frames, max_vertices=self.max_vertices,
                              compute_normals=self.compute_normals, stage_name=st.name, normalise=self.normalise,
                              clip_start_only=self.clip_start_only)
            stream = MeshStream(spec) if self.source == "raw" else self._latent_stream(spec)
            for i, batch in enumerate(stream):
                if per_stage is not None and i >= per_stage:
                    break
                yield batch

    def _latent_stream(self, spec: StreamSpec) -> LatentStream:
        return LatentStream(replace(spec, vertex_buckets=self.token_buckets))

    def train_stream(self, global_step: int, epoch: int = 0, accumulate: int = 1,
                     rank: int | None = None, world_size: int | None = None) -> MeshStream:
        stream = super().train_stream(global_step, epoch, accumulate, rank, world_size)
        spec = replace(stream.spec, draw_captions=True)  # each visit of a clip: one of its phrasings
        return MeshStream(spec) if self.source == "raw" else self._latent_stream(spec)

    def eval_stream(self, split: str, stage_index: int | None = None, rank: int | None = None,
                    world_size: int | None = None) -> MeshStream | None:
        stream = super().eval_stream(split, stage_index, rank, world_size)
        if stream is None or self.source == "raw":
            return stream
        return self._latent_stream(stream.spec)
