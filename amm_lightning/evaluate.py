"""Evaluate an exported VAE bundle on a shard split, or generated animations (paper Sec.
"Evaluation Metrics").

    python -m amm_lightning.evaluate --bundle exports/vae_tiny --shards data/demo/DM_4096v_16f_test \
        [--frames 16] [--batch-size 4] [--max-batches N] [--write-glb OUT --num-glb 4] [--preview]
        [--json out.json]
    python -m amm_lightning.evaluate --generated out/samples/ [more.npz ...] [--json out.json]

Reads the split through the datamodule's deterministic test stream, reconstructs each
batch with the posterior mean (sample_posterior=False) and reports AVE, rho_abn (2/5/10),
AMD (reconstruction and ground truth) and static_ave (the AVE of predicting frame 0 for
every frame: a model that learned motion beats it) from amm_lightning.modules.metrics, averaged
over samples (every clip weighs the same, as in validation). Metrics are in shard
(unit-cube) units; GLBs are written in original coordinates (v * scale + center).
``--preview [DIR]`` renders the same samples as ground truth | reconstruction side by side
(amm_lightning/render: <key>_preview.gif and <key>_preview_sheet.png, a PNG contact sheet),
into DIR or else the --write-glb folder.

``--generated`` scores generated animations instead: the .npz files amm-sample writes
(vertices (T, N, 3), faces (M, 3); the rest pose is the array ``rest`` (N, 3) when the file
has one, else frame 0), or folders of them. It reports the generation metrics of
modules/generation_metrics.py (AMD, rho_abn^2 against the rest pose, LRE, SIR), averaged over
files, next to the paper's values (Table 1, AnimateAnyMesh++). ``--json -`` prints the JSON
document on stdout (the table then goes to stderr).

Exit status: 0 ok, 1 no sample evaluated, 2 usage errors / missing or refused bundle
(amm_lightning.bundles: one-line reason, --debug for the traceback) / missing shards / a
generated file that is missing, not an npz, or holds wrong shapes or non-finite values.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Iterable, Iterator

import torch

from amm_lightning.modules.metrics import RHO_TAUS, metric_names, reconstruction_metrics

DEFAULT_FRAMES = 64  # a spec without DM_<maxv>v_<T>f_<split> in its name


def shard_source(shards: str, data_dir: str | None = None) -> tuple[str, str | None, int | None]:
    """--shards -> (spec for the datamodule, its data_dir, frames named by the subset).
    A subset folder (DM_4096v_16f_test/) becomes its name under its parent, so the
    subset's manifest decides the shard list; anything else (globs, URLs, subset names
    with --data-dir) is passed on as a shard spec."""
    from data_prep import schema

    path = Path(shards)
    frames = None
    name = path.name.rstrip("/")
    try:
        frames = schema.parse_subset_name(name)[1]
    except ValueError:
        pass
    if path.is_dir():
        if frames is not None:
            return name, str(path.parent), frames
        return str(path / "*.tar"), None, None
    return shards, data_dir, frames


def build_test_loader(spec: str, data_dir: str | None, frames: int, batch_size: int,
                      num_workers: int = 0, compute_normals: bool = True):
    """The datamodule's deterministic evaluation loader over one shard spec."""
    from amm_lightning.data.datamodule import MeshDataModule

    dm = MeshDataModule(
        stages=[{"name": "eval", "train": spec, "test": spec, "frames": frames,
                 "steps": None, "batch_size": batch_size}],
        data_dir=data_dir, num_workers=num_workers, val_num_workers=num_workers,
        compute_normals=compute_normals, prefetch_factor=None, rank=0, world_size=1)
    dm.setup("test")  # resolves the spec: a missing one raises FileNotFoundError here
    return dm.test_dataloader()


def _to_device(batch: dict, device: torch.device) -> dict:
    out = {}
    for k, v in batch.items():
        out[k] = v.to(device) if isinstance(v, torch.Tensor) else v
    return out


def reconstruct(net: torch.nn.Module, batch: dict):
    """The net's deterministic reconstruction of a batch (posterior mean)."""
    from amm_lightning.models.vae_batch import run_vae

    return run_vae(net, batch, sample_posterior=False)


def batch_metrics(pred: torch.Tensor, batch: dict,
                  taus: Iterable[float] = RHO_TAUS) -> dict[str, torch.Tensor]:
    """Per-sample metrics {name: (B,)} on the valid vertices/frames of one batch
    (the module's validation uses the same function: modules/metrics.py)."""
    return reconstruction_metrics(pred, batch, tuple(taus))


def _safe_name(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]+", "-", key).strip("-") or "sample"


def sample_arrays(batch: dict, pred: torch.Tensor, b: int):
    """Sample b of a padded batch, valid frames and vertices only, in shard coordinates:
    (gt (T, N, 3), rec (T, N, 3), faces (M, 3), center (3,), scale)."""
    n = int(batch["num_vertices"][b])
    t = int(batch["frame_mask"][b].sum())
    faces = batch["faces"][b].cpu().numpy()
    faces = faces[(faces >= 0).all(axis=1)]
    gt = batch["vertices"][b, :t, :n].detach().float().cpu().numpy()
    rec = pred[b, :t, :n].detach().float().cpu().numpy()
    return gt, rec, faces, batch["center"][b].cpu().numpy(), float(batch["scale"][b])


def write_sample_glbs(out_dir: Path, batch: dict, pred: torch.Tensor, b: int, fps: float) -> list[str]:
    """Ground truth and reconstruction of sample b, valid frames and vertices only,
    in original coordinates."""
    from amm_lightning.io import write_animated_glb

    gt, rec, faces, center, scale = sample_arrays(batch, pred, b)
    name = _safe_name(batch["keys"][b])
    paths = []
    for kind, v in (("gt", gt), ("rec", rec)):
        p = write_animated_glb(out_dir / f"{name}_{kind}.glb", v, faces, fps=fps,
                               name=f"{name}_{kind}", center=center, scale=scale)
        paths.append(str(p))
    return paths


def write_sample_preview(out_dir: Path, batch: dict, pred: torch.Tensor, b: int, fps: float,
                         size: int = 192) -> list[str]:
    """<key>_preview.gif (ground truth | reconstruction, one shared camera) and its PNG
    contact sheet <key>_preview_sheet.png, in original coordinates like the GLBs."""
    from amm_lightning.render import render_comparison, write_preview

    gt, rec, faces, center, scale = sample_arrays(batch, pred, b)
    video = render_comparison([("ground truth", gt * scale + center),
                               ("reconstruction", rec * scale + center)], faces, size=size)
    name = _safe_name(batch["keys"][b])
    return [str(p) for p in write_preview(Path(out_dir) / f"{name}_preview.gif", video,
                                          fps=min(fps, 30.0))]


def evaluate(net: torch.nn.Module, loader, device: torch.device | str = "cpu",
             max_batches: int | None = None, glb_dir: str | Path | None = None,
             num_glb: int = 4, fps: float = 30.0,
             taus: Iterable[float] = RHO_TAUS, preview_dir: str | Path | None = None,
             preview_size: int = 192) -> dict:
    """Run net over the loader; returns {"metrics", "num_samples", "num_batches",
    "samples" (per-sample values), "glb" and "previews" (written paths), "skipped"}.
    The first num_glb samples get GLBs (glb_dir) and previews (preview_dir)."""
    device = torch.device(device)
    taus = tuple(taus)
    names = metric_names(taus)
    net = net.to(device).eval()
    per_sample: list[dict] = []
    sums = {k: 0.0 for k in names}
    glbs: list[str] = []
    previews: list[str] = []
    batches = skipped = 0
    with torch.no_grad():
        for batch in _limited(loader, max_batches):
            batch = _to_device(batch, device)
            out = reconstruct(net, batch)
            values = batch_metrics(out.vertices_rec, batch, taus)
            frames = batch["frame_mask"].sum(dim=1)
            for b, key in enumerate(batch["keys"]):
                row = {"key": key, "frames": int(frames[b]), "vertices": int(batch["num_vertices"][b])}
                for k in names:
                    row[k] = float(values[k][b])
                    sums[k] += row[k]
                if len(per_sample) < num_glb:
                    if glb_dir is not None:
                        glbs += write_sample_glbs(Path(glb_dir), batch, out.vertices_rec, b, fps)
                    if preview_dir is not None:
                        previews += write_sample_preview(Path(preview_dir), batch, out.vertices_rec,
                                                         b, fps, preview_size)
                per_sample.append(row)
            skipped += int(batch.get("skipped", 0) or 0)
            batches += 1
    count = len(per_sample)
    result = {
        "metrics": {k: (sums[k] / count if count else math.nan) for k in names},
        "num_samples": count,
        "num_batches": batches,
        "skipped": skipped,
        "glb": glbs,
        "previews": previews,
        "samples": per_sample,
    }
    return result


def _limited(loader, max_batches: int | None) -> Iterator[dict]:
    for i, batch in enumerate(loader):
        if max_batches is not None and i >= max_batches:
            return
        yield batch


def format_table(result: dict) -> str:
    rows = [("metric", "value")] + [(k, f"{v:.6g}") for k, v in result["metrics"].items()]
    width = max(len(r[0]) for r in rows)
    lines = [f"{a:<{width}}  {b}" for a, b in rows]
    lines.insert(1, "-" * (width + 12))
    lines.append(f"{result['num_samples']} samples in {result['num_batches']} batches"
                 + (f", {result['skipped']} skipped" if result["skipped"] else ""))
    return "\n".join(lines)


# ------------------------------------------------------------------ generated animations


class GeneratedInputError(ValueError):
    """A generated-results file that cannot be scored; str(e) is one line naming it."""


def generated_files(specs: Iterable[str]) -> list[Path]:
    """--generated arguments -> .npz paths: a file as given, a folder -> its *.npz
    (recursive, sorted). A missing path or a folder without .npz files is an error."""
    files: list[Path] = []
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            found = sorted(q for q in path.rglob("*.npz") if q.is_file())
            if not found:
                raise GeneratedInputError(f"{path}: folder holds no .npz file")
            files += found
        elif path.is_file():
            files.append(path)
        else:
            raise GeneratedInputError(f"{path}: no such file or folder")
    return files


def load_generated(path: str | Path) -> dict:
    """One generated animation: {"vertices" (T, N, 3), "faces" (M, 3), "rest" (N, 3) or
    None} as float64 / int64, checked (no pickle: object arrays are refused)."""
    import zipfile

    import numpy as np

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(6)
    except OSError as e:
        raise GeneratedInputError(f"{path}: cannot read ({e.strerror or e})") from None
    if magic.startswith(b"\x93NUMPY"):
        raise GeneratedInputError(f"{path}: a single .npy array, not an npz archive with "
                                  f"vertices and faces")
    if not magic.startswith(b"PK"):  # np.load would take anything else for a pickle
        raise GeneratedInputError(f"{path}: not an npz file" + (" (empty)" if not magic else ""))
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("vertices", "faces") if k not in data.files]
            if missing:
                raise GeneratedInputError(f"{path}: npz has no {' or '.join(missing)} array "
                                          f"(has: {', '.join(data.files) or 'nothing'})")
            v, f = data["vertices"], data["faces"]
            rest = data["rest"] if "rest" in data.files else None
    except GeneratedInputError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        reason = "holds pickled objects" if "pickle" in str(e).lower() else "not a readable npz file"
        raise GeneratedInputError(f"{path}: {reason} ({' '.join(str(e).split())[:120]})") from None
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise GeneratedInputError(f"{path}: vertices must be numbers, got dtype {v.dtype}")
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[0] < 2 or v.shape[1] < 3:
        raise GeneratedInputError(f"{path}: vertices must be (T >= 2, N >= 3, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise GeneratedInputError(f"{path}: faces must be (M >= 1, 3) integers, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[1]:
        raise GeneratedInputError(f"{path}: face index out of range [0, {v.shape[1]})")
    v = v.astype(np.float64)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=(1, 2)).sum())
        raise GeneratedInputError(f"{path}: vertices hold NaN/Inf in {bad} of {len(v)} frames")
    if rest is not None:
        if rest.shape != v.shape[1:] or not np.issubdtype(rest.dtype, np.number):
            raise GeneratedInputError(f"{path}: rest must be (N, 3) = {v.shape[1:]}, got {rest.shape}")
        rest = rest.astype(np.float64)
        if not np.isfinite(rest).all():
            raise GeneratedInputError(f"{path}: rest pose holds NaN/Inf")
    r = v[0] if rest is None else rest
    if not np.ptp(r, axis=0).max() > 0:
        raise GeneratedInputError(f"{path}: rest pose has zero spatial extent")
    return {"vertices": v, "faces": f.astype(np.int64), "rest": rest}


def write_generated_preview(out_dir: Path, path: Path, anim: dict, fps: float,
                            size: int = 192) -> list[str]:
    """<file stem>_preview.gif: rest pose | generated animation, and its contact sheet."""
    import numpy as np

    from amm_lightning.render import render_comparison, write_preview

    v = anim["vertices"]
    rest = v[0] if anim["rest"] is None else anim["rest"]
    video = render_comparison([("rest pose", np.broadcast_to(rest, v.shape)), ("generated", v)],
                              anim["faces"], size=size)
    return [str(p) for p in write_preview(Path(out_dir) / f"{_safe_name(path.stem)}_preview.gif",
                                          video, fps=min(fps, 30.0))]


def evaluate_generated(files: Iterable[str | Path], sir_max_frames: int | None = None,
                       preview_dir: str | Path | None = None, num_preview: int = 4,
                       fps: float = 30.0, preview_size: int = 192) -> dict:
    """Generation metrics of each file (modules/generation_metrics.generation_metrics, in the
    rest pose's unit-cube coordinates) and their mean over files (every animation weighs the
    same). Returns {"metrics", "paper_reference", "num_samples", "samples", "previews"}."""
    from amm_lightning.modules.generation_metrics import (PAPER_REFERENCE, SIR_MAX_FRAMES,
                                                          generation_metrics, mean_metrics)

    rows, previews = [], []
    for path in map(Path, files):
        anim = load_generated(path)
        values = generation_metrics(anim["vertices"], anim["faces"], rest=anim["rest"],
                                    sir_max_frames=sir_max_frames or SIR_MAX_FRAMES)
        rows.append({"file": str(path), "frames": int(anim["vertices"].shape[0]),
                     "vertices": int(anim["vertices"].shape[1]),
                     "rest": "rest" if anim["rest"] is not None else "frame 0", **values})
        if preview_dir is not None and len(rows) <= num_preview:
            previews += write_generated_preview(Path(preview_dir), path, anim, fps, preview_size)
    metric_keys = [k for k in rows[0] if k not in ("file", "frames", "vertices", "rest")] if rows else []
    return {"metrics": mean_metrics([{k: r[k] for k in metric_keys} for r in rows]),
            "paper_reference": dict(PAPER_REFERENCE), "num_samples": len(rows),
            "samples": rows, "previews": previews}


def format_generated_table(result: dict) -> str:
    from amm_lightning.modules.generation_metrics import format_table as metrics_table

    return (metrics_table(result["metrics"])
            + f"\n{result['num_samples']} generated animation(s); paper: AnimateAnyMesh++, Table 1")


# ------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    from data_prep.helpfmt import DefaultsHelpFormatter

    p = argparse.ArgumentParser(prog="amm-eval", description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter)
    p.add_argument("--bundle", default=None, help="exported VAE bundle folder (amm-export)")
    p.add_argument("--shards", default=None,
                   help="subset folder (data/demo/DM_4096v_16f_test), subset name with "
                        "--data-dir, glob / brace pattern of .tar shards, or URL")
    p.add_argument("--generated", nargs="+", default=None, metavar="NPZ_OR_DIR",
                   help="score generated animations (amm-sample --format npz files, or folders "
                        "of them) with the generation metrics instead of a bundle on shards")
    p.add_argument("--sir-frames", type=int, default=None,
                   help="frames evaluated for SIR per animation (None: 8, evenly spaced)")
    p.add_argument("--data-dir", default=None, help="shard root for a subset name in --shards")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per sequence (None: the subset's T, else 64); longer "
                        "sequences are cut to their first FRAMES frames")
    p.add_argument("--batch-size", type=int, default=4, help="samples per batch")
    p.add_argument("--max-batches", type=int, default=None, help="stop after N batches")
    p.add_argument("--num-workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu, cuda, cuda:1, ...")
    p.add_argument("--write-glb", default=None, metavar="OUTDIR",
                   help="write <key>_gt.glb and <key>_rec.glb of the first samples here")
    p.add_argument("--num-glb", type=int, default=4, help="how many samples get GLBs / previews")
    p.add_argument("--preview", nargs="?", const="", default=None, metavar="OUTDIR",
                   help="render <key>_preview.gif (ground truth | reconstruction; with "
                        "--generated: rest pose | generated) + a PNG contact sheet of the first "
                        "--num-glb samples into OUTDIR (none given: the --write-glb folder)")
    p.add_argument("--preview-size", type=int, default=192, help="pixels per preview panel")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the written GLBs")
    p.add_argument("--json", default=None, metavar="PATH",
                   help="write the results here ('-': print the JSON on stdout)")
    p.add_argument("--per-sample", action="store_true", help="also print one line per sample")
    p.add_argument("--debug", action="store_true", help="show tracebacks of refused bundles")
    return p


def _usage_error(msg: str) -> int:
    print(f"amm-eval: error: {msg}", file=sys.stderr)
    return 2


def _write_json(target: str | None, result: dict) -> None:
    if target == "-":
        print(json.dumps(result, indent=1, allow_nan=True))
    elif target:
        path = Path(target)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1, allow_nan=True))


def _check_generated_outputs(args, preview_dir: str | None) -> str | None:
    """--json / --preview: not an input, not inside an input folder, writable; -> refusal or None."""
    from amm_lightning.io.output_paths import OutputPathError, check_outputs_against

    outputs = [("--json", args.json, "file")] if args.json and args.json != "-" else []
    try:
        check_outputs_against(outputs + ([("--preview", preview_dir, "dir")] if preview_dir else []),
                              "--generated", args.generated)
    except OutputPathError as e:
        return str(e)
    return None


def main_generated(args) -> int:
    """amm-eval --generated: generation metrics of npz files (exit 2 on a bad file)."""
    if args.sir_frames is not None and args.sir_frames < 1:
        return _usage_error("--sir-frames must be >= 1")
    preview_dir = (args.preview or args.write_glb) if args.preview is not None else None
    if args.preview is not None and not preview_dir:
        return _usage_error("--preview needs a folder: --preview OUTDIR (or --write-glb OUTDIR)")
    refused = _check_generated_outputs(args, preview_dir)
    if refused:
        return _usage_error(refused)
    t0 = time.perf_counter()
    try:
        files = generated_files(args.generated)
        result = evaluate_generated(files, args.sir_frames, preview_dir, args.num_glb, args.fps,
                                    args.preview_size)
    except GeneratedInputError as e:
        if args.debug:
            raise
        return _usage_error(str(e))
    result = {"generated": list(args.generated), "seconds": round(time.perf_counter() - t0, 3),
              **result}
    out = sys.stderr if args.json == "-" else sys.stdout
    if args.per_sample:
        for row in result["samples"]:
            print(" ".join([row["file"]] + [f"{k}={row[k]:.5g}" for k in result["metrics"]]), file=out)
    print(format_generated_table(result), file=out)
    if result["previews"]:
        print(f"{len(result['previews'])} preview files in {preview_dir}", file=out)
    _write_json(args.json, result)
    return 0 if result["num_samples"] else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.batch_size < 1 or (args.frames is not None and args.frames < 1) or args.num_glb < 0:
        return _usage_error("--batch-size and --frames must be >= 1, --num-glb >= 0")
    if args.preview_size < 16:
        return _usage_error("--preview-size must be >= 16")
    if args.generated is not None:
        if args.bundle or args.shards:
            return _usage_error("--generated scores files on their own; leave out --bundle/--shards")
        return main_generated(args)
    if not args.bundle or not args.shards:
        return _usage_error("give --bundle and --shards (a reconstruction evaluation) or "
                            "--generated FILES (generation metrics)")
    preview_dir = (args.preview or args.write_glb) if args.preview is not None else None
    if args.preview is not None and not preview_dir:
        return _usage_error("--preview needs a folder: --preview OUTDIR (or --write-glb OUTDIR)")
    bundle = Path(args.bundle)
    from amm_lightning.bundles import cli_errors, load_bundle

    try:
        with cli_errors("amm-eval", args.debug):  # refused bundle: one line, exit 2
            loaded = load_bundle(bundle)
    except SystemExit as e:
        return int(e.code)
    net, meta = loaded.net, loaded.config
    spec, data_dir, subset_frames = shard_source(args.shards, args.data_dir)
    frames = args.frames or subset_frames or DEFAULT_FRAMES
    try:
        loader = build_test_loader(spec, data_dir, frames, args.batch_size, args.num_workers)
    except FileNotFoundError as e:
        return _usage_error(f"shards not found: {args.shards} ({e})")

    t0 = time.perf_counter()
    result = evaluate(net, loader, args.device, args.max_batches, args.write_glb, args.num_glb,
                      args.fps, preview_dir=preview_dir, preview_size=args.preview_size)
    result = {"bundle": str(bundle), "shards": args.shards, "frames": frames,
              "batch_size": args.batch_size, "device": str(args.device),
              "global_step": meta.get("global_step"), "seconds": round(time.perf_counter() - t0, 3),
              **result}
    out = sys.stderr if args.json == "-" else sys.stdout
    if args.per_sample:
        for row in result["samples"]:
            print(" ".join([row["key"]] + [f"{k}={row[k]:.5g}" for k in metric_names()]), file=out)
    print(format_table(result), file=out)
    if result["glb"]:
        print(f"{len(result['glb'])} GLB files in {args.write_glb}", file=out)
    if result["previews"]:
        print(f"{len(result['previews'])} preview files in {preview_dir}", file=out)
    _write_json(args.json, result)
    if result["num_samples"] == 0:
        print(f"amm-eval: no sample evaluated from {args.shards}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
