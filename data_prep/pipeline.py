"""The preparation run, `prepare()`: collect the sources (data_prep.sources), stage
each one (read + process, cached per source so a re-run skips finished sources;
data_prep.staging), then assign splits (data_prep.splits) and write the shards of
every subset (data_prep.assembly), all under the output folder's lock
(data_prep.lock). Printing is the CLI's: progress and status go to callbacks.
"""

from __future__ import annotations

import time
from dataclasses import fields
from pathlib import Path
from typing import Callable, Iterable

from data_prep.assembly import assemble
from data_prep.captions import CaptionIndex
from data_prep.lock import output_lock
from data_prep.process import PrepConfig
from data_prep.sources import SourceSpec, collect_sources
from data_prep.staging import CACHE_DIR, SourceRecord, cached_record, processing_hash, run_stage
from data_prep.types import Progress
from data_prep.writer import write_json_atomic

SUMMARY_NAME = "prep_summary.json"

__all__ = ["prepare", "Progress", "SourceSpec", "SUMMARY_NAME"]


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
    records: dict[str, SourceRecord] = {}
    todo: list[SourceSpec] = []
    for spec in mine:
        rec = None if force else cached_record(spec, cache_dir, phash)
        if rec is None:
            todo.append(spec)
        else:
            records[spec.source] = rec
    skipped = len(records)
    state = Progress("stage", 0, len(mine))

    def note(rec: SourceRecord, report: bool = True) -> None:
        records[rec.source] = rec
        state.done += 1
        state.accepted += bool(rec.samples)
        state.rejected += not rec.samples
        state.windows += len(rec.samples)
        state.item = rec.source
        if report:
            on_progress(state)

    for rec in list(records.values()):
        note(rec, report=False)
    state.item = ""
    run_stage(todo, cfg, cache_dir, jobs, note, started=lambda: on_progress(state))

    staged_now = [records[name] for name in {s.source for s in todo}]
    summary: dict = {
        "out_dir": str(out_dir), "sources": len(mine), "skipped_finished": skipped,
        "accepted_sources": sum(1 for r in records.values() if r.samples),
        "rejected_sources": sum(1 for r in records.values() if not r.samples) + len(rejected_inputs),
        "windows": sum(len(r.samples) for r in records.values()),
        "frames_read": sum(r.frames_read for r in staged_now),
        "bytes_in": sum(r.bytes_in for r in staged_now),
        "stage_seconds": round(time.perf_counter() - t_start, 3),
    }
    if task_index is not None:
        summary["task"] = [int(task_index), int(num_tasks or 1)]
        summary["rejected"] = rejected_inputs + [e for r in records.values() for e in r.rejected]
        return summary
    summary.update(assemble(out_dir, list(records.values()), cfg, caption_index, rejected_inputs,
                            on_progress))
    summary["seconds"] = round(time.perf_counter() - t_start, 3)
    summary["samples_written"] = sum(summary["subsets"].values())
    summary["bytes_out"] = sum(p.stat().st_size for p in out_dir.glob("DM_*/*.tar"))
    write_json_atomic(out_dir / SUMMARY_NAME, summary)
    return summary
