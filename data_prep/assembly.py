"""Assembly: the staged records of a run -> every subset's shards and manifest.

Pass 1 decides, in sorted source order, which window goes to which subset (and
drops duplicate keys); pass 2 writes each subset in its shuffle_order (samples of
one source end up spread over all the subset's shards, so a loader's shuffle buffer
mixes sources), reading each sample's arrays from the staging blobs, into a working
folder. Only when every subset is complete are they published (renamed into place),
then splits.json. The output depends on the records and options only, never on -j
or on resuming.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Callable

import numpy as np

from data_prep import schema
from data_prep.captions import CaptionIndex
from data_prep.process import PrepConfig, subsets_for
from data_prep.sources import SourceSpec
from data_prep.splits import SPLITS_NAME, assign_splits, identity_of
from data_prep.staging import CACHE_DIR, SourceRecord, Span, StagedClip, StagedWindow, blob_path
from data_prep.types import Progress
from data_prep.writer import SubsetWriter, clean_stale_folders, write_json_atomic


def shuffle_order(keys: list[str], seed: int | None, subset: str) -> list[int]:
    """Write order of a subset's samples: a permutation that depends only on the seed,
    the subset name and the sample keys (not on -j, resuming or numpy's RNG streams).
    seed None keeps the given (source-sorted) order."""
    if seed is None:
        return list(range(len(keys)))
    salt = f"{int(seed)}/{subset}/".encode()
    rank = [hashlib.blake2b(salt + k.encode(), digest_size=8).digest() for k in keys]
    return sorted(range(len(keys)), key=rank.__getitem__)


def read_span(path: Path, span: Span) -> np.ndarray:
    """One array of a staging blob, read without loading the whole blob."""
    with open(path, "rb") as fh:
        fh.seek(span[0])
        data = fh.read(span[1])
    if len(data) != span[1]:
        raise OSError(f"{path}: staging blob is truncated (re-run with --force)")
    return schema.npy_load(data)  # the reader's fast header parse; never unpickles


def sample_meta(r: SourceRecord, s: StagedWindow, clip: StagedClip, identity: str, split: str,
                captions: CaptionIndex) -> dict:
    """meta.json of one sample, less "subset" (schema.META_FIELDS plus statistics; "captions"
    when the clip has more than one phrasing)."""
    caps = captions.lookup_all(r.source, identity, clip.clip, (clip.caption, *clip.captions))
    return {
        "source": r.source, "source_id": identity, "clip": clip.clip, "start": s.start,
        "reversed": s.reversed, "fps": clip.fps, "T": s.T, "N": clip.N, "M": clip.M,
        "num_chunks": schema.num_chunks(s.T),
        "caption": caps[0], **({"captions": list(caps)} if len(caps) > 1 else {}),
        "center": s.center, "scale": s.scale, "licence": clip.licence,
        "synthetic": bool(clip.synthetic), "split": split,
        "max_step": s.max_step, "max_from_first": s.max_from_first, "clip_frames": clip.frames,
    }


def assemble(out_dir: Path, records: list[SourceRecord], cfg: PrepConfig,
             captions: CaptionIndex, rejected_inputs: list[dict],
             on_progress: Callable[[Progress], None] = lambda p: None) -> dict:
    """Write every subset (module docstring); returns the summary's assembly part.
    Call under the exclusive output lock."""
    cache_dir = out_dir / CACHE_DIR
    clean_stale_folders(out_dir)
    records = sorted(records, key=lambda r: r.source)
    identities = [identity_of(SourceSpec(r.source).stem, cfg) for r in records]
    split_of = assign_splits((i for r, i in zip(records, identities) if r.samples), cfg)

    rejected = list(rejected_inputs) + [e for r in records for e in r.rejected]
    rejected.sort(key=lambda e: (e["source"], e.get("clip", ""), e["reason"]))
    subsets = [schema.subset_name(m, t, s) for m in sorted(cfg.subset_max_vertices)
               for t in sorted(cfg.windows) for s in schema.SPLITS]
    # subset -> [(record index, window index)], in sorted source order
    members: dict[str, list[tuple[int, int]]] = {name: [] for name in subsets}
    keys_seen: dict[str, set] = {name: set() for name in subsets}
    duplicate_keys = 0
    for ri, r in enumerate(records):
        if not r.samples:
            continue
        split = split_of[identities[ri]]
        for si, s in enumerate(r.samples):
            if s.reversed and split != "train":
                continue  # reverse-order copies are augmentation: train only
            for m in subsets_for(r.clips[s.clip].N, cfg):
                t = schema.subset_name(m, s.T, split)
                if t not in members:
                    continue
                if s.key in keys_seen[t]:
                    duplicate_keys += 1
                    continue
                keys_seen[t].add(s.key)
                members[t].append((ri, si))

    prep_config = cfg.to_json()
    manifests, writers = {}, []
    state = Progress("assemble", 0, sum(len(m) for m in members.values()))
    on_progress(state)
    for name in subsets:
        writer = SubsetWriter(out_dir, name, cfg.shard_max_samples, cfg.shard_max_bytes)
        refs = members[name]
        for i in shuffle_order([records[ri].samples[si].key for ri, si in refs],
                               cfg.shuffle_seed, name):
            ri, si = refs[i]
            r = records[ri]
            s, clip = r.samples[si], r.clips[r.samples[si].clip]
            meta = sample_meta(r, s, clip, identities[ri], split_of[identities[ri]], captions)
            blob = blob_path(cache_dir, r.source)
            sample = schema.encode_sample(s.key, read_span(blob, s.vertices),
                                          read_span(blob, clip.faces),
                                          {**meta, "subset": name}, cfg.vertex_dtype)
            writer.write(sample, meta)
        manifests[name] = writer.close(prep_config, rejected, {"captions": captions.to_json()})
        writers.append(writer)
        state.done += len(refs)
        state.item, state.item_done = name, len(refs)
        on_progress(state)
    for writer in writers:  # only now, so a failed run replaces no subset at all
        writer.publish()
    split_table = {i: split_of[i] for i in sorted(split_of)}
    write_json_atomic(out_dir / SPLITS_NAME, split_table)
    filtered: dict[str, int] = {}
    for r in records:
        for k, v in r.filtered.items():
            filtered[k] = filtered.get(k, 0) + v
    return {
        "subsets": {n: m["num_samples"] for n, m in manifests.items()},
        "rejected": rejected,
        "windows_filtered": dict(sorted(filtered.items())),
        "duplicate_keys": duplicate_keys,
        "splits": {s: sum(1 for v in split_table.values() if v == s) for s in schema.SPLITS},
    }
