"""The preparation run: collect sources, stage each one (read + process, cached per
source so a re-run skips finished sources), then assemble the shards of every subset:
samples are assigned in sorted source order and written in a seeded shuffled order
across the subset's shards (so the output does not depend on -j or on resuming).

Split rule: a source identity goes to test when sha1(identity) maps below
test_fraction, to val below test_fraction + val_fraction, else train. Identities
named in val_sources / test_sources are forced there. If a split then has fewer
than min_val_sources / min_test_sources identities, the train identities with the
smallest hash are moved into it, as long as train keeps at least one; this keeps
a tiny corpus (a demo) from ending up without a validation set. The result depends
only on the set of identities in the run.
"""

from __future__ import annotations

import fnmatch
import glob
import hashlib
import io
import json
import os
import re
import time
from dataclasses import dataclass, field, fields
from pathlib import Path, PurePosixPath
from typing import Callable, Iterable, Iterator

import numpy as np

from data_prep import schema
from data_prep.captions import CaptionIndex
from data_prep.process import PrepConfig, Rejected, clean_clip, iter_windows, subsets_for
from data_prep.readers import ReadError, read_any
from data_prep.sources import SourceSpec, collect_sources
from data_prep.synthetic import make_clip
from data_prep.types import AnimatedMesh
from data_prep.lock import output_lock
from data_prep.writer import SubsetWriter, clean_stale_folders, write_json_atomic

CACHE_DIR = "_work"
SUMMARY_NAME = "prep_summary.json"
SPLITS_NAME = "splits.json"
# bump when the staging code changes what a source turns into (invalidates caches)
STAGE_VERSION = 2


# --------------------------------------------------------------------------- staging

def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def processing_hash(cfg: PrepConfig) -> str:
    text = json.dumps({"stage_version": STAGE_VERSION, **cfg.processing_json()}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _stat(spec: SourceSpec) -> list[int]:
    if spec.path is None:
        return [0, 0]
    p = Path(spec.path)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.is_file()]
        return [sum(f.stat().st_size for f in files), max((f.stat().st_mtime_ns for f in files), default=0)]
    st = p.stat()
    return [st.st_size, st.st_mtime_ns]


def load_source(spec: SourceSpec, cfg: PrepConfig) -> list[AnimatedMesh]:
    if spec.synthetic is not None:
        return [make_clip(*spec.synthetic, fps=cfg.fps)]
    return read_any(spec.path, fps=cfg.fps, max_frames=cfg.max_frames)


def cached_record(spec: SourceSpec, cache_dir: Path, phash: str) -> dict | None:
    """The finished record of a source, or None when it must be (re)staged."""
    rec_path = cache_dir / f"{spec.cache_name}.json"
    if not rec_path.is_file():
        return None
    try:
        rec = json.loads(rec_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    try:
        stat = _stat(spec)
    except OSError:
        return None
    if rec.get("processing_hash") != phash or rec.get("stat") != stat or rec.get("source") != spec.source:
        return None
    if rec["samples"] and not (cache_dir / f"{spec.cache_name}.blob").is_file():
        return None
    return rec


def stage_source(spec: SourceSpec, cfg: PrepConfig, cache_dir: Path) -> dict:
    """Read and process one source into cache_dir/<name>.blob + .json (the .json,
    written last, marks the source finished). Never raises for bad input."""
    t_start = time.perf_counter()
    phash = processing_hash(cfg)
    rec: dict = {"source": spec.source, "path": spec.path, "processing_hash": phash,
                 "synthetic": spec.synthetic is not None, "clips": [], "samples": [],
                 "rejected": [], "filtered": {}, "frames_read": 0, "bytes_in": 0}
    try:
        rec["stat"] = _stat(spec)
        rec["bytes_in"] = rec["stat"][0]
    except OSError as e:
        rec["stat"] = [0, 0]
        rec["rejected"].append({"source": spec.source, "clip": "", "reason": f"cannot stat: {e}"})
    blob = bytearray()

    def put(data: bytes) -> list[int]:
        span = [len(blob), len(data)]
        blob.extend(data)
        return span

    meshes: list[AnimatedMesh] = []
    if not rec["rejected"]:
        try:
            meshes = load_source(spec, cfg)
        except ReadError as e:
            rec["rejected"].append({"source": spec.source, "clip": "", "reason": str(e)})
        except Exception as e:  # never let one file stop the run
            rec["rejected"].append({"source": spec.source, "clip": "",
                                    "reason": f"{type(e).__name__}: {e}"})
    for ci, mesh in enumerate(meshes):
        rec["frames_read"] += mesh.num_frames
        try:
            clip = clean_clip(mesh, cfg)
            n_before = len(rec["samples"])
            for w in iter_windows(clip, cfg):
                rec["samples"].append({
                    "key": schema.sample_key(spec.key_base, mesh.clip, w.start, w.frames, w.reversed),
                    "clip": ci, "start": w.start, "T": w.frames, "reversed": w.reversed,
                    "center": [float(c) for c in w.center], "scale": float(w.scale),
                    "max_step": round(w.max_step, 6),
                    "max_from_first": round(w.max_from_first, 6),
                    "vertices": put(_npy_bytes(w.vertices)),
                })
            for reason, count in clip.filtered.items():
                rec["filtered"][reason] = rec["filtered"].get(reason, 0) + count
            if len(rec["samples"]) == n_before:
                detail = ", ".join(f"{c} x {r}" for r, c in sorted(clip.filtered.items()))
                raise Rejected(f"no window passed the filters ({detail or 'no window fits'})")
        except Rejected as e:
            rec["rejected"].append({"source": spec.source, "clip": mesh.clip, "reason": str(e)})
            continue
        except Exception as e:
            rec["rejected"].append({"source": spec.source, "clip": mesh.clip,
                                    "reason": f"processing failed: {type(e).__name__}: {e}"})
            continue
        while len(rec["clips"]) < ci:
            rec["clips"].append(None)  # keep clip indices aligned with the file's clips
        rec["clips"].append({
            "clip": mesh.clip, "fps": mesh.fps, "frames": int(clip.vertices.shape[0]),
            "frames_in": clip.frames_in, "N": int(clip.vertices.shape[1]),
            "M": int(len(clip.faces)), "N_in": clip.vertices_in, "M_in": clip.faces_in,
            "licence": mesh.licence, "caption": mesh.caption, "synthetic": mesh.synthetic,
            "faces": put(_npy_bytes(clip.faces.astype(np.int32))),
        })
    rec["seconds"] = round(time.perf_counter() - t_start, 4)
    cache_dir.mkdir(parents=True, exist_ok=True)
    blob_path = cache_dir / f"{spec.cache_name}.blob"
    if blob:
        tmp = blob_path.with_name(f"{blob_path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(bytes(blob))
        os.replace(tmp, blob_path)
    write_json_atomic(cache_dir / f"{spec.cache_name}.json", rec)
    return rec


def _stage_task(args) -> dict:
    spec, cfg, cache_dir = args
    try:
        return stage_source(spec, cfg, Path(cache_dir))
    except Exception as e:  # a failure of the cache write itself
        return {"source": spec.source, "clips": [], "samples": [], "filtered": {},
                "frames_read": 0, "bytes_in": 0, "seconds": 0.0, "unsaved": True,
                "rejected": [{"source": spec.source, "clip": "",
                              "reason": f"staging failed: {type(e).__name__}: {e}"}]}


# --------------------------------------------------------------------------- splits

def identity_of(spec_stem: str, cfg: PrepConfig) -> str:
    if cfg.identity_regex:
        m = re.search(cfg.identity_regex, spec_stem)
        if m:
            return m.group(1) if m.groups() else m.group(0)
    return spec_stem


def _unit_hash(identity: str) -> float:
    return int(hashlib.sha1(identity.encode("utf-8")).hexdigest()[:12], 16) / 16 ** 12


def assign_splits(identities: Iterable[str], cfg: PrepConfig) -> dict[str, str]:
    ids = sorted(set(identities))
    forced_val, forced_test = set(cfg.val_sources), set(cfg.test_sources)
    split: dict[str, str] = {}
    for ident in ids:
        h = _unit_hash(ident)
        if ident in forced_test:
            split[ident] = "test"
        elif ident in forced_val:
            split[ident] = "val"
        elif h < cfg.test_fraction:
            split[ident] = "test"
        elif h < cfg.test_fraction + cfg.val_fraction:
            split[ident] = "val"
        else:
            split[ident] = "train"
    for name, minimum in (("val", cfg.min_val_sources), ("test", cfg.min_test_sources)):
        have = sum(1 for s in split.values() if s == name)
        train = sorted((i for i, s in split.items() if s == "train"), key=_unit_hash)
        while have < minimum and len(train) > 1:
            split[train.pop(0)] = name
            have += 1
    return split


# --------------------------------------------------------------------------- assembly

def shuffle_order(keys: list[str], seed: int | None, subset: str) -> list[int]:
    """Write order of a subset's samples: a permutation that depends only on the seed,
    the subset name and the sample keys (not on -j, resuming or numpy's RNG streams).
    seed None keeps the given (source-sorted) order."""
    if seed is None:
        return list(range(len(keys)))
    salt = f"{int(seed)}/{subset}/".encode()
    rank = [hashlib.blake2b(salt + k.encode(), digest_size=8).digest() for k in keys]
    return sorted(range(len(keys)), key=rank.__getitem__)


def _read_span(path: Path, span: list[int]) -> np.ndarray:
    """One array of a staging blob, read without loading the whole blob."""
    with open(path, "rb") as fh:
        fh.seek(span[0])
        data = fh.read(span[1])
    if len(data) != span[1]:
        raise OSError(f"{path}: staging blob is truncated (re-run with --force)")
    return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)


def assemble(out_dir: Path, records: list[dict], cfg: PrepConfig, captions: CaptionIndex,
             rejected_inputs: list[dict],
             on_progress: Callable[[Progress], None] = lambda p: None) -> dict:
    """Write every subset's shards and manifest from the staged records.

    Pass 1 decides, in sorted source order, which sample goes to which subset (and
    drops duplicate keys); pass 2 writes each subset in its shuffle_order, reading
    each sample's arrays from the staging blobs, into a working folder; when every
    subset is complete they are all published (renamed into place), then splits.json.
    Call under the exclusive output lock."""
    cache_dir = out_dir / CACHE_DIR
    clean_stale_folders(out_dir)
    records = sorted(records, key=lambda r: r["source"])
    stems = {r["source"]: SourceSpec(r["source"]).stem for r in records}
    identities = {r["source"]: identity_of(stems[r["source"]], cfg) for r in records}
    split_of = assign_splits((identities[r["source"]] for r in records if r["samples"]), cfg)

    rejected = list(rejected_inputs)
    for r in records:
        rejected.extend(r["rejected"])
    rejected.sort(key=lambda e: (e["source"], e.get("clip", ""), e["reason"]))
    prep_config = cfg.to_json()
    subsets = [schema.subset_name(m, t, s) for m in sorted(cfg.subset_max_vertices)
               for t in sorted(cfg.windows) for s in schema.SPLITS]
    # subset -> [(record index, sample index)], in sorted source order
    members: dict[str, list[tuple[int, int]]] = {name: [] for name in subsets}
    keys_seen: dict[str, set] = {name: set() for name in subsets}
    duplicate_keys = 0
    for ri, r in enumerate(records):
        if not r["samples"]:
            continue
        split = split_of[identities[r["source"]]]
        for si, s in enumerate(r["samples"]):
            if s["reversed"] and split != "train":
                continue  # reverse-order copies are augmentation: train only
            clip = r["clips"][s["clip"]]
            for m in subsets_for(clip["N"], cfg):
                t = schema.subset_name(m, s["T"], split)
                if t not in members:
                    continue
                if s["key"] in keys_seen[t]:
                    duplicate_keys += 1
                    continue
                keys_seen[t].add(s["key"])
                members[t].append((ri, si))

    manifests, writers = {}, []
    state = Progress("assemble", 0, sum(len(m) for m in members.values()))
    on_progress(state)
    for name in subsets:
        writer = SubsetWriter(out_dir, name, cfg.shard_max_samples, cfg.shard_max_bytes)
        refs = members[name]
        order = shuffle_order([records[ri]["samples"][si]["key"] for ri, si in refs],
                              cfg.shuffle_seed, name)
        for i in order:
            ri, si = refs[i]
            r, s = records[ri], records[ri]["samples"][si]
            clip = r["clips"][s["clip"]]
            split = split_of[identities[r["source"]]]
            blob = cache_dir / f"{SourceSpec(r['source']).cache_name}.blob"
            meta = {
                "source": r["source"], "source_id": identities[r["source"]],
                "clip": clip["clip"], "start": s["start"], "reversed": s["reversed"],
                "fps": clip["fps"], "T": s["T"], "N": clip["N"], "M": clip["M"],
                "num_chunks": schema.num_chunks(s["T"]),
                "caption": captions.lookup(r["source"], identities[r["source"]], clip["clip"],
                                           clip["caption"]),
                "center": s["center"], "scale": s["scale"], "licence": clip["licence"],
                "synthetic": bool(clip["synthetic"]), "split": split,
                "max_step": s["max_step"], "max_from_first": s["max_from_first"],
                "clip_frames": clip["frames"],
            }
            sample = schema.encode_sample(s["key"], _read_span(blob, s["vertices"]),
                                          _read_span(blob, clip["faces"]),
                                          {**meta, "subset": name}, cfg.vertex_dtype)
            writer.write(sample, meta)
        manifests[name] = writer.close(prep_config, rejected, {"captions": captions.to_json()})
        writers.append(writer)
        state.done += len(refs)
        state.item = name
        on_progress(state)
    for writer in writers:  # only now, so a failed run replaces no subset at all
        writer.publish()
    split_table = {i: split_of[i] for i in sorted(split_of)}
    write_json_atomic(out_dir / SPLITS_NAME, split_table)
    filtered: dict[str, int] = {}
    for r in records:
        for k, v in r["filtered"].items():
            filtered[k] = filtered.get(k, 0) + v
    return {
        "subsets": {n: m["num_samples"] for n, m in manifests.items()},
        "rejected": rejected,
        "windows_filtered": dict(sorted(filtered.items())),
        "duplicate_keys": duplicate_keys,
        "splits": {s: sum(1 for v in split_table.values() if v == s) for s in schema.SPLITS},
    }


# --------------------------------------------------------------------------- entry point

@dataclass
class Progress:
    """What prepare() reports to its on_progress callback: once when a phase starts
    and after every source staged ("stage") or subset written ("assemble")."""

    phase: str  # "stage" | "assemble"
    done: int  # stage: sources finished (cached ones included); assemble: samples written
    total: int
    accepted: int = 0  # stage: sources with samples so far
    rejected: int = 0
    windows: int = 0
    item: str = ""  # the source or subset just finished ("" at the start of the phase)

def prepare(inputs: Iterable[str | Path] = (), out_dir: str | Path = "data/shards", *,
            jobs: int = 1, captions: Iterable[str | Path] = (),
            task_index: int | None = None, num_tasks: int | None = None,
            sources: list[SourceSpec] | None = None, force: bool = False,
            on_progress: Callable[[Progress], None] | None = None,
            lock_timeout: float | None = None, log: Callable[[str], None] | None = None,
            **options) -> dict:
    """Prepare shards from raw inputs (files, folders, globs) into out_dir.

    Options are PrepConfig fields. With task_index/num_tasks only that slice of the
    sources is staged and no shards are written (for array jobs; a final run
    without them assembles). `sources` adds pre-built SourceSpecs (synthetic clips).
    The run holds out_dir's lock (data_prep.lock; exclusive, shared for a slice) and
    waits for another run that holds it, at most lock_timeout seconds (None: as long
    as it takes), then raises OutputBusy. `log` receives status lines (the lock),
    on_progress a Progress per staged source and per written subset.
    Returns the summary dict (also written to out_dir/prep_summary.json).
    """
    t_start = time.perf_counter()
    known = {f.name for f in fields(PrepConfig)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(f"unknown prep options: {unknown}")
    cfg = PrepConfig(**options)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with output_lock(out_dir, exclusive=task_index is None, timeout=lock_timeout, log=log):
        return _prepare_locked(inputs, out_dir, cfg, jobs, captions, task_index, num_tasks,
                               sources, force, on_progress or (lambda p: None), t_start)


def _prepare_locked(inputs, out_dir: Path, cfg: PrepConfig, jobs, captions, task_index,
                    num_tasks, sources, force, on_progress, t_start) -> dict:
    cache_dir = out_dir / CACHE_DIR
    cache_dir.mkdir(parents=True, exist_ok=True)

    specs, rejected_inputs, sidecars = collect_sources(inputs)
    specs = sorted(specs + list(sources or []), key=lambda s: s.source)
    caption_index = CaptionIndex()
    for c in list(sidecars) + [Path(c) for c in captions]:
        caption_index.load(c)

    mine = specs if task_index is None else specs[int(task_index)::int(num_tasks or 1)]
    phash = processing_hash(cfg)
    records: dict[str, dict] = {}
    todo: list[SourceSpec] = []
    for spec in mine:
        rec = None if force else cached_record(spec, cache_dir, phash)
        if rec is None:
            todo.append(spec)
        else:
            records[spec.source] = rec
    skipped = len(records)
    state = Progress("stage", 0, len(mine))

    def note(rec: dict, report: bool = True) -> None:
        records[rec["source"]] = rec
        state.done += 1
        state.accepted += bool(rec["samples"])
        state.rejected += not rec["samples"]
        state.windows += len(rec["samples"])
        state.item = rec["source"]
        if report:
            on_progress(state)

    for rec in list(records.values()):
        note(rec, report=False)
    state.item = ""
    _run_stage([(spec, cfg, str(cache_dir)) for spec in todo], jobs, note,
               started=lambda: on_progress(state))

    stage_seconds = time.perf_counter() - t_start
    summary: dict = {
        "out_dir": str(out_dir), "sources": len(mine), "skipped_finished": skipped,
        "accepted_sources": sum(1 for r in records.values() if r["samples"]),
        "rejected_sources": sum(1 for r in records.values() if not r["samples"]) + len(rejected_inputs),
        "windows": sum(len(r["samples"]) for r in records.values()),
        "frames_read": sum(r["frames_read"] for r in records.values() if r["source"] in {s.source for s in todo}),
        "bytes_in": sum(r["bytes_in"] for r in records.values() if r["source"] in {s.source for s in todo}),
        "stage_seconds": round(stage_seconds, 3),
    }
    if task_index is not None:
        summary["task"] = [int(task_index), int(num_tasks or 1)]
        summary["rejected"] = rejected_inputs + [e for r in records.values() for e in r["rejected"]]
        return summary
    summary.update(assemble(out_dir, list(records.values()), cfg, caption_index, rejected_inputs,
                            on_progress))
    summary["seconds"] = round(time.perf_counter() - t_start, 3)
    summary["samples_written"] = sum(summary["subsets"].values())
    summary["bytes_out"] = sum(p.stat().st_size for p in out_dir.glob("DM_*/*.tar"))
    write_json_atomic(out_dir / SUMMARY_NAME, summary)
    return summary


def _run_stage(tasks, jobs: int, note, started) -> None:
    """Stage every task (in a pool for jobs > 1), calling started() once the pool
    exists and note(record) as each task ends."""
    jobs = max(1, int(jobs))
    pool = None
    if jobs > 1 and len(tasks) > 1:
        import multiprocessing as mp

        # forked before the first progress report, so before any progress-bar thread
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        pool = mp.get_context(method).Pool(min(jobs, len(tasks)))
        results = pool.imap_unordered(_stage_task, tasks, chunksize=1)
    else:
        results = map(_stage_task, tasks)
    try:
        started()
        for rec in results:
            note(rec)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
