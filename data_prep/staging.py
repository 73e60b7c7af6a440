"""Staging: read and process one source into the run's cache, OUT/_work/<name>.blob
(the npy bytes of every window's vertices and every clip's faces) and <name>.json
(its SourceRecord, written last: it marks the source finished). A re-run with the
same processing options and an unchanged input file reuses the record."""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from data_prep import schema
from data_prep.process import PrepConfig, Rejected, clean_clip, iter_windows
from data_prep.readers import ReadError, read_any
from data_prep.sources import SourceSpec
from data_prep.synthetic import make_clip
from data_prep.types import AnimatedMesh
from data_prep.writer import write_json_atomic

CACHE_DIR = "_work"
# bump when the staging code changes what a source turns into (invalidates caches)
STAGE_VERSION = 3  # 3: a clip keeps every phrasing of its motion (StagedClip.captions)

Span = list  # [offset, length] of one npy array in a source's blob


@dataclass
class StagedWindow:
    """One accepted window of one clip (a future sample)."""

    key: str
    clip: int  # index into SourceRecord.clips
    start: int
    T: int
    reversed: bool
    center: list[float]
    scale: float
    max_step: float
    max_from_first: float
    vertices: Span  # (T, N, 3) float32, normalised


@dataclass
class StagedClip:
    """One cleaned clip of a source (shared by its windows)."""

    clip: str
    fps: float
    frames: int  # after capping
    frames_in: int
    N: int
    M: int
    N_in: int  # before welding
    M_in: int
    licence: str
    caption: str
    synthetic: bool
    faces: Span  # (M, 3) int32
    captions: list[str] = field(default_factory=list)  # further phrasings (AnimatedMesh.captions)


@dataclass
class SourceRecord:
    """What staging made of one source; the JSON of the cache file."""

    source: str
    path: str | None = None
    processing_hash: str = ""
    synthetic: bool = False
    stat: list[int] = field(default_factory=lambda: [0, 0])  # [size, mtime_ns] of the input
    # None where a clip of the file was rejected, so indices follow the file's clips
    clips: list[StagedClip | None] = field(default_factory=list)
    samples: list[StagedWindow] = field(default_factory=list)
    rejected: list[dict[str, str]] = field(default_factory=list)  # {source, clip, reason}
    filtered: dict[str, int] = field(default_factory=dict)  # windows dropped, by reason
    frames_read: int = 0
    bytes_in: int = 0
    seconds: float = 0.0
    unsaved: bool = False  # the cache write itself failed (staged again next run)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        if not self.unsaved:
            del d["unsaved"]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "SourceRecord":
        """Raises KeyError/TypeError on a record of another layout."""
        d = dict(d)
        d["clips"] = [None if c is None else StagedClip(**c) for c in d["clips"]]
        d["samples"] = [StagedWindow(**s) for s in d["samples"]]
        return cls(**d)


def processing_hash(cfg: PrepConfig) -> str:
    text = json.dumps({"stage_version": STAGE_VERSION, **cfg.processing_json()}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def input_stat(spec: SourceSpec) -> list[int]:
    """[bytes, newest mtime_ns] of the input (a frame folder: of its files)."""
    if spec.path is None:
        return [0, 0]
    p = Path(spec.path)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.is_file()]
        return [sum(f.stat().st_size for f in files), max((f.stat().st_mtime_ns for f in files), default=0)]
    st = p.stat()
    return [st.st_size, st.st_mtime_ns]


def blob_path(cache_dir: Path, source: str) -> Path:
    return Path(cache_dir) / f"{SourceSpec(source).cache_name}.blob"


def load_source(spec: SourceSpec, cfg: PrepConfig) -> list[AnimatedMesh]:
    if spec.synthetic is not None:
        seed, index, *mesh = spec.synthetic  # (seed, index) or (seed, index, rest-mesh file)
        return [make_clip(seed, index, fps=cfg.fps, mesh=mesh[0] if mesh else None,
                          orientation=cfg.synthetic_orientation, stretch=cfg.synthetic_stretch)]
    return read_any(spec.path, fps=cfg.fps, max_frames=cfg.max_frames)


def cached_record(spec: SourceSpec, cache_dir: Path, phash: str) -> SourceRecord | None:
    """The finished record of a source, or None when it must be (re)staged."""
    rec_path = cache_dir / f"{spec.cache_name}.json"
    if not rec_path.is_file():
        return None
    try:
        rec = SourceRecord.from_json(json.loads(rec_path.read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError):  # unreadable or another layout
        return None
    try:
        stat = input_stat(spec)
    except OSError:
        return None
    if rec.processing_hash != phash or rec.stat != stat or rec.source != spec.source:
        return None
    if rec.samples and not blob_path(cache_dir, spec.source).is_file():
        return None
    return rec


def stage_source(spec: SourceSpec, cfg: PrepConfig, cache_dir: Path) -> SourceRecord:
    """Read and process one source into cache_dir/<name>.blob + .json (the .json,
    written last, marks the source finished). Never raises for bad input."""
    t_start = time.perf_counter()
    rec = SourceRecord(spec.source, spec.path, processing_hash(cfg), spec.synthetic is not None)
    try:
        rec.stat = input_stat(spec)
        rec.bytes_in = rec.stat[0]
    except OSError as e:
        rec.rejected.append({"source": spec.source, "clip": "", "reason": f"cannot stat: {e}"})
    blob = bytearray()

    def put(array: np.ndarray) -> Span:
        data = schema.npy_bytes(array)
        span = [len(blob), len(data)]
        blob.extend(data)
        return span

    meshes: list[AnimatedMesh] = []
    if not rec.rejected:
        try:
            meshes = load_source(spec, cfg)
        except ReadError as e:
            rec.rejected.append({"source": spec.source, "clip": "", "reason": str(e)})
        except Exception as e:  # never let one file stop the run
            rec.rejected.append({"source": spec.source, "clip": "",
                                 "reason": f"{type(e).__name__}: {e}"})
    for ci, mesh in enumerate(meshes):
        rec.frames_read += mesh.num_frames
        try:
            clip = clean_clip(mesh, cfg)
            n_before = len(rec.samples)
            for w in iter_windows(clip, cfg):
                rec.samples.append(StagedWindow(
                    key=schema.sample_key(spec.key_base, mesh.clip, w.start, w.frames, w.reversed),
                    clip=ci, start=w.start, T=w.frames, reversed=w.reversed,
                    center=[float(c) for c in w.center], scale=float(w.scale),
                    max_step=round(w.max_step, 6), max_from_first=round(w.max_from_first, 6),
                    vertices=put(w.vertices)))
            for reason, count in clip.filtered.items():
                rec.filtered[reason] = rec.filtered.get(reason, 0) + count
            if len(rec.samples) == n_before:
                detail = ", ".join(f"{c} x {r}" for r, c in sorted(clip.filtered.items()))
                raise Rejected(f"no window passed the filters ({detail or 'no window fits'})")
        except Rejected as e:
            rec.rejected.append({"source": spec.source, "clip": mesh.clip, "reason": str(e)})
            continue
        except Exception as e:
            rec.rejected.append({"source": spec.source, "clip": mesh.clip,
                                 "reason": f"processing failed: {type(e).__name__}: {e}"})
            continue
        rec.clips.extend([None] * (ci - len(rec.clips)))  # keep clip indices aligned
        rec.clips.append(StagedClip(
            clip=mesh.clip, fps=mesh.fps, frames=int(clip.vertices.shape[0]),
            frames_in=clip.frames_in, N=int(clip.vertices.shape[1]), M=int(len(clip.faces)),
            N_in=clip.vertices_in, M_in=clip.faces_in, licence=mesh.licence,
            caption=mesh.caption, synthetic=mesh.synthetic,
            faces=put(clip.faces.astype(np.int32)), captions=list(mesh.captions)))
    rec.seconds = round(time.perf_counter() - t_start, 4)
    cache_dir.mkdir(parents=True, exist_ok=True)
    if blob:
        path = blob_path(cache_dir, spec.source)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # per process: runs may overlap
        tmp.write_bytes(bytes(blob))
        os.replace(tmp, path)
    write_json_atomic(cache_dir / f"{spec.cache_name}.json", rec.to_json())
    return rec


def _stage_task(args) -> SourceRecord:
    spec, cfg, cache_dir = args
    try:
        return stage_source(spec, cfg, Path(cache_dir))
    except Exception as e:  # a failure of the cache write itself
        return SourceRecord(spec.source, spec.path, unsaved=True, rejected=[
            {"source": spec.source, "clip": "", "reason": f"staging failed: {type(e).__name__}: {e}"}])


def run_stage(specs: Iterable[SourceSpec], cfg: PrepConfig, cache_dir: Path, jobs: int,
              note: Callable[[SourceRecord], None], started: Callable[[], None]) -> None:
    """Stage every source (in a process pool for jobs > 1), calling started() once the
    pool exists and note(record) as each source ends (in completion order)."""
    tasks = [(spec, cfg, str(cache_dir)) for spec in specs]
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
