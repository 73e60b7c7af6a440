"""`python -m data_prep <inputs...> --out DIR` (console script `amm-prep`).

Exit status: 0 when at least one sample was written (rejected inputs are listed, not
fatal), 1 when nothing at all was accepted, 2 on usage errors, 3 when another run
holds the output folder for longer than --lock-timeout. An array-job slice
(--task-index) exits 0 whatever it staged: the assembling run decides."""

from __future__ import annotations

import argparse
import glob as globmod
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, TextIO

from data_prep.helpfmt import DefaultsHelpFormatter
from data_prep.lock import OutputBusy
from data_prep.pipeline import prepare
from data_prep.process import DISPLACEMENT_MODES, PrepConfig
from data_prep.synthetic import ORIENTATIONS, mesh_synthetic_sources, synthetic_sources


def _log(line: str) -> None:
    print(f"amm-prep: {line}", file=sys.stderr, flush=True)


def _out_refusal(out: str, inputs: list[str], captions: list[str]) -> str | None:
    """--out must not be an input (file or folder, globs expanded, symlinks resolved), lie
    inside an input folder (the next run would read its own shards) or be an existing file."""
    real_out = os.path.realpath(out)
    for spec in list(inputs) + list(captions):
        for found in (globmod.glob(spec, recursive=True) if globmod.has_magic(spec) else [spec]):
            real_in = os.path.realpath(found)
            if real_out == real_in:
                return f"--out {out}: is the input {found}; write the shards elsewhere"
            if os.path.isdir(found) and real_out.startswith(real_in.rstrip(os.sep) + os.sep):
                return f"--out {out}: lies inside the input folder {found}; write the shards elsewhere"
    if os.path.exists(out) and not os.path.isdir(out):
        return f"--out {out}: is a file; give a folder"
    return None


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.replace(",", " ").split())
    except ValueError:
        # nargs="+" swallows a following input path: say how to avoid that
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an integer (put inputs before --windows/--subsets, or write "
            f"the list with commas: 16,32)") from None


def _flat(groups) -> tuple[int, ...]:
    """nargs="+" of _ints: `--windows 16 32` and `--windows 16,32` give (16, 32)."""
    if not groups or isinstance(groups[0], int):
        return tuple(groups or ())
    return tuple(x for g in groups for x in g)


def _strides(text: str) -> dict[int, int]:
    """'16:8,32:16' -> {16: 8, 32: 16}; a single number applies to every window."""
    if ":" not in text:
        return {w: int(text) for w in (16, 32, 64, 128, 256)}
    return {int(a): int(b) for a, b in (p.split(":") for p in text.split(","))}


def _names(text: str) -> tuple[str, ...]:
    return tuple(x for x in text.split(",") if x)


def _add_synthetic_args(p: argparse.ArgumentParser) -> None:
    """The procedural clips (data_prep.synthetic) a run adds to its inputs."""
    p.add_argument("--synthetic", type=int, default=0, metavar="K",
                   help="also add K procedural clips (data_prep.synthetic) to this run")
    p.add_argument("--synthetic-meshes", nargs="+", default=[], metavar="FILE",
                   help="also add procedural motions on the first frame of each FILE (any input format; "
                        "random rotation and scale as every synthetic clip): more shapes for the VAE")
    p.add_argument("--synthetic-mesh-clips", type=int, default=8, metavar="K",
                   help="clips per --synthetic-meshes file")
    p.add_argument("--synthetic-orientation", choices=ORIENTATIONS, default=PrepConfig.synthetic_orientation,
                   help="random rotation of procedural clips: about +y only (up stays up, as in "
                        "captioned data) or any 3-D rotation")
    p.add_argument("--synthetic-stretch", type=float, default=PrepConfig.synthetic_stretch, metavar="S",
                   help="scale each procedural clip's rest pose per axis by a random factor in "
                        "[e^-S, e^S] before its motion (more shapes than the seven families and "
                        "the --synthetic-meshes; 0: not)")
    p.add_argument("--synthetic-seed", type=int, default=0, metavar="S",
                   help="seed of the procedural clips (clip i of seed S is always the same)")


def build_parser() -> argparse.ArgumentParser:
    d = PrepConfig()
    p = argparse.ArgumentParser(
        prog="amm-prep", formatter_class=DefaultsHelpFormatter,
        description="Convert animated meshes (glTF/GLB, DeformingThings4D .anime, OBJ/PLY frame "
                    "folders, .npz, DyMesh .bin) into WebDataset shards DM_<maxv>v_<T>f_<split>.")
    p.add_argument("inputs", nargs="*", help="files, folders or globs")
    p.add_argument("--out", required=True, help="output folder (shards, manifests, cache)")
    p.add_argument("-j", "--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--captions", action="append", default=[],
                   help="captions.jsonl sidecar (repeatable; captions.jsonl inside input "
                        "folders is picked up automatically)")
    _add_synthetic_args(p)
    p.add_argument("--fps", type=float, default=d.fps, help="glTF sampling rate")
    p.add_argument("--min-frames", type=int, default=d.min_frames, help="drop shorter clips")
    p.add_argument("--max-frames", type=int, default=d.max_frames, help="cap on clip length")
    p.add_argument("--windows", type=_ints, nargs="+", default=d.windows,
                   help="window sizes, e.g. --windows 16 32 64 (or 16,32,64)")
    p.add_argument("--stride", type=_strides, default=None,
                   help="window stride: N for all, or 16:8,32:16,64:32 (None: half a window)")
    p.add_argument("--no-tail-window", dest="tail_window", action="store_false",
                   help="do not add the window that ends on the last frame")
    p.add_argument("--reverse", action="store_true", help="add reverse-order copies (train only)")
    p.add_argument("--displacement-mode", choices=DISPLACEMENT_MODES, default=d.displacement_mode,
                   help="what the displacement bounds measure: from_first = max vertex distance "
                        "from the window's first frame, consecutive = max step "
                        "between consecutive frames")
    p.add_argument("--min-displacement", type=float, default=d.min_displacement,
                   help="drop windows below this displacement (normalised units)")
    p.add_argument("--max-displacement", type=float, default=d.max_displacement,
                   help="drop windows above this displacement (normalised units)")
    p.add_argument("--max-face-vertex-ratio", type=float, default=d.max_face_vertex_ratio,
                   help="drop meshes with more faces per vertex (broken topology)")
    p.add_argument("--subsets", type=_ints, nargs="+", default=d.subset_max_vertices,
                   help="max-vertex subsets, e.g. --subsets 4096 8192 50000 (or 4096,8192)")
    p.add_argument("--exclusive-subsets", dest="cumulative_subsets", action="store_false",
                   help="each mesh only in the smallest subset it fits (without: cumulative)")
    p.add_argument("--float16", action="store_true", help="store vertices as float16")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="share of source identities in val")
    p.add_argument("--test-fraction", type=float, default=d.test_fraction, help="share of source identities in test")
    p.add_argument("--min-val-sources", type=int, default=d.min_val_sources,
                   help="move train identities into val until it has this many")
    p.add_argument("--min-test-sources", type=int, default=d.min_test_sources,
                   help="move train identities into test until it has this many")
    p.add_argument("--val-sources", type=_names, default=(), help="comma list of identities")
    p.add_argument("--test-sources", type=_names, default=(), help="comma list of identities")
    p.add_argument("--identity-regex", default="",
                   help="regex (one group) extracting the split identity from a source id")
    p.add_argument("--shard-max-samples", type=int, default=d.shard_max_samples, help="samples per shard at most")
    p.add_argument("--shard-max-mb", type=float, default=d.shard_max_bytes / 2**20, help="MB per shard at most")
    p.add_argument("--shuffle-seed", type=int, default=d.shuffle_seed, metavar="S",
                   help="seed of the order samples are written in across a subset's shards "
                        "(the same seed gives byte-identical shards)")
    p.add_argument("--no-shuffle", dest="shuffle_seed", action="store_const", const=None,
                   help="write samples in source order (a loader shuffle buffer cannot mix that)")
    p.add_argument("--task-index", type=int, default=None,
                   help="array job: stage only sources i, i+K, ... (no shards written)")
    p.add_argument("--num-tasks", type=int, default=None, help="array job: the number of tasks K")
    p.add_argument("--force", action="store_true", help="re-stage finished sources")
    p.add_argument("--lock-timeout", type=float, default=None, metavar="SECONDS",
                   help="when another run uses --out, wait at most this long, then exit 3 "
                        "(0: do not wait; None: wait until it is done)")
    p.add_argument("--progress-every", type=int, default=50, metavar="N",
                   help="when stdout is not a terminal (a log file), print a progress line "
                        "every N staged sources ...")
    p.add_argument("--progress-seconds", type=float, default=30.0, metavar="S",
                   help="... or every S seconds, whichever comes first")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar or lines, no summary table")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    # intermixed: inputs may also come after options (`DIR --out O DIR2`)
    args = parser.parse_intermixed_args(argv)

    if args.task_index is not None and not args.num_tasks:
        print("amm-prep: error: --task-index needs --num-tasks", file=sys.stderr)
        return 2
    if args.synthetic < 0:
        print("amm-prep: error: --synthetic must be >= 0", file=sys.stderr)
        return 2
    if args.synthetic_mesh_clips < 1:
        print("amm-prep: error: --synthetic-mesh-clips must be >= 1", file=sys.stderr)
        return 2
    for m in args.synthetic_meshes:
        if not Path(m).exists():
            print(f"amm-prep: error: --synthetic-meshes {m}: no such file", file=sys.stderr)
            return 2
    if not args.inputs and not args.synthetic and not args.synthetic_meshes:
        print("amm-prep: error: no inputs (give files/folders/globs and/or --synthetic K)",
              file=sys.stderr)
        return 2
    refused = _out_refusal(args.out, args.inputs, args.captions + list(args.synthetic_meshes))
    if refused:
        print(f"amm-prep: error: {refused}", file=sys.stderr)
        return 2
    try:
        options = dict(
            fps=args.fps, synthetic_orientation=args.synthetic_orientation, synthetic_stretch=args.synthetic_stretch,
            min_frames=args.min_frames, max_frames=args.max_frames,
            windows=_flat(args.windows), strides=args.stride, tail_window=args.tail_window,
            reverse=args.reverse, displacement_mode=args.displacement_mode,
            min_displacement=args.min_displacement, max_displacement=args.max_displacement,
            max_face_vertex_ratio=args.max_face_vertex_ratio,
            subset_max_vertices=_flat(args.subsets), cumulative_subsets=args.cumulative_subsets,
            vertex_dtype="float16" if args.float16 else "float32",
            val_fraction=args.val_fraction, test_fraction=args.test_fraction,
            min_val_sources=args.min_val_sources, min_test_sources=args.min_test_sources,
            val_sources=args.val_sources, test_sources=args.test_sources,
            identity_regex=args.identity_regex, shard_max_samples=args.shard_max_samples,
            shard_max_bytes=int(args.shard_max_mb * 2**20), shuffle_seed=args.shuffle_seed)
        PrepConfig(**options)  # option errors are usage errors, before any work
    except ValueError as e:
        print(f"amm-prep: error: {e}", file=sys.stderr)
        return 2
    report = progress_reporter(args)
    try:
        summary = prepare(
            args.inputs, args.out, jobs=args.jobs, captions=args.captions,
            task_index=args.task_index, num_tasks=args.num_tasks, force=args.force,
            sources=(synthetic_sources(args.synthetic, args.synthetic_seed)
                     + mesh_synthetic_sources(args.synthetic_meshes, args.synthetic_mesh_clips,
                                              args.synthetic_seed)) or None,
            on_progress=report, lock_timeout=args.lock_timeout, log=_log, **options)
    except OutputBusy as e:
        print(f"amm-prep: error: {e}", file=sys.stderr)
        return 3
    finally:
        if report is not None:
            report.close()
    if args.json:
        print(json.dumps(summary, indent=1))
    elif not args.quiet:
        print_summary(summary)
    if args.task_index is None and not summary.get("samples_written"):
        print(f"amm-prep: nothing accepted: no sample written to {args.out} "
              f"({summary['rejected_sources']} inputs rejected; the reasons are in "
              f"{args.out}/prep_summary.json)", file=sys.stderr)
        return 1
    return 0


def print_summary(summary: dict) -> None:
    out = sys.stdout
    print(f"sources {summary['sources']} (skipped as finished: {summary['skipped_finished']}), "
          f"accepted {summary['accepted_sources']}, rejected {summary['rejected_sources']}, "
          f"windows {summary['windows']}", file=out)
    for name, n in summary.get("subsets", {}).items():
        if n:
            print(f"  {name}: {n} samples", file=out)
    if summary.get("rejected"):
        print(f"rejected ({len(summary['rejected'])}):", file=out)
        for e in summary["rejected"]:
            clip = f" [{e['clip']}]" if e.get("clip") else ""
            print(f"  {e['source']}{clip}: {e['reason']}", file=out)
    if "seconds" in summary:
        print(f"done in {summary['seconds']:.1f} s -> {summary['out_dir']}", file=out)


# --------------------------------------------------------------------------- progress

def progress_reporter(args) -> "BarReport | LineReport | None":
    """A bar on a terminal, plain lines in a log file (Slurm; on stderr with --json, so
    stdout stays one JSON document), nothing with -q."""
    if args.quiet:
        return None
    if sys.stdout.isatty():
        return BarReport()
    return LineReport(every=args.progress_every, seconds=args.progress_seconds,
                      out=sys.stderr if args.json else None)


def _stats(p) -> str:
    return f"accepted {p.accepted}  rejected {p.rejected}  windows {p.windows}"


class BarReport:
    """rich progress bar, one per phase (staging sources, writing subsets)."""

    def __init__(self):
        self.bar = self.task = self.phase = None

    def __call__(self, p) -> None:
        if p.phase != self.phase:
            self.close()
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                       TimeElapsedColumn, TimeRemainingColumn)

            self.phase = p.phase
            label = "prep" if p.phase == "stage" else "write"
            self.bar = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[stats]}"), TimeElapsedColumn(),
                                TimeRemainingColumn(), transient=False)
            self.bar.start()
            self.task = self.bar.add_task(label, total=max(p.total, 1), completed=p.done, stats="")
        stats = _stats(p) if p.phase == "stage" else p.item
        self.bar.update(self.task, completed=p.done, stats=stats)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


class LineReport:
    """Plain progress lines for a log file: when a phase starts, then every `every`
    staged sources or `seconds` seconds (whichever first), after every subset
    written, and when staging ends."""

    def __init__(self, every: int = 50, seconds: float = 30.0, out: TextIO | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.every, self.seconds = max(1, int(every)), float(seconds)
        self.out, self.clock = out, clock
        self.phase = None

    def _print(self, text: str) -> None:
        print(f"amm-prep: {text}", file=self.out or sys.stdout, flush=True)

    def __call__(self, p) -> None:
        now = self.clock()
        if p.phase != self.phase:
            self.phase, self.t0, self.done0 = p.phase, now, p.done
            self.last_t, self.last_done = now, p.done
            if p.phase == "stage":
                self._print(f"staging {p.total} sources ({p.done} finished before)")
            else:
                self._print(f"writing {p.total} samples")
            return
        if p.phase == "stage" and p.done < p.total and p.done - self.last_done < self.every \
                and now - self.last_t < self.seconds:
            return
        self.last_t, self.last_done = now, p.done
        elapsed = now - self.t0
        pct = 100 * p.done // max(p.total, 1)
        if p.phase == "stage":
            rate = (p.done - self.done0) / elapsed if elapsed > 0 else 0.0
            eta = f", eta {_duration((p.total - p.done) / rate)}" if rate > 0 and p.done < p.total else ""
            self._print(f"staged {p.done}/{p.total} sources ({pct}%): {_stats(p)}; "
                        f"{rate:.2f} sources/s, {_duration(elapsed)}{eta}")
        else:
            empty = " (empty: no source in this split)" if p.item_done == 0 else ""
            self._print(f"wrote {p.item}: {p.item_done} samples{empty}; {p.done}/{p.total} of all "
                        f"written ({pct}%), {_duration(elapsed)}")

    def close(self) -> None:
        pass


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m"
