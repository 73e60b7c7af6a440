"""Evaluate an exported VAE bundle on a shard split (paper Sec. "Evaluation Metrics").

    python -m amm_lightning.evaluate --bundle exports/vae_tiny --shards data/demo/DM_4096v_16f_test \
        [--frames 16] [--batch-size 4] [--max-batches N] [--write-glb OUT --num-glb 4] [--json out.json]

Reads the split through the datamodule's deterministic test stream, reconstructs each
batch with the posterior mean (sample_posterior=False) and reports AVE, rho_abn (2/5/10),
AMD (reconstruction and ground truth) and static_ave (the AVE of predicting frame 0 for
every frame: a model that learned motion beats it) from amm_lightning.modules.metrics, averaged
over samples (every clip weighs the same, as in validation). Metrics are in shard
(unit-cube) units; GLBs are written in original coordinates (v * scale + center).

Exit status: 0 ok, 1 no sample evaluated, 2 usage errors / missing or refused bundle
(amm_lightning.bundle: one-line reason, --debug for the traceback) / missing shards.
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


def write_sample_glbs(out_dir: Path, batch: dict, pred: torch.Tensor, b: int, fps: float) -> list[str]:
    """Ground truth and reconstruction of sample b, valid frames and vertices only,
    in original coordinates."""
    from amm_lightning.io import write_animated_glb

    n = int(batch["num_vertices"][b])
    t = int(batch["frame_mask"][b].sum())
    faces = batch["faces"][b].cpu().numpy()
    faces = faces[(faces >= 0).all(axis=1)]
    center = batch["center"][b].cpu().numpy()
    scale = float(batch["scale"][b])
    name = _safe_name(batch["keys"][b])
    paths = []
    for kind, verts in (("gt", batch["vertices"][b]), ("rec", pred[b])):
        v = verts[:t, :n].detach().float().cpu().numpy()
        p = write_animated_glb(out_dir / f"{name}_{kind}.glb", v, faces, fps=fps,
                               name=f"{name}_{kind}", center=center, scale=scale)
        paths.append(str(p))
    return paths


def evaluate(net: torch.nn.Module, loader, device: torch.device | str = "cpu",
             max_batches: int | None = None, glb_dir: str | Path | None = None,
             num_glb: int = 4, fps: float = 30.0,
             taus: Iterable[float] = RHO_TAUS) -> dict:
    """Run net over the loader; returns {"metrics", "num_samples", "num_batches",
    "samples" (per-sample values), "glb" (written paths), "skipped"}."""
    device = torch.device(device)
    taus = tuple(taus)
    names = metric_names(taus)
    net = net.to(device).eval()
    per_sample: list[dict] = []
    sums = {k: 0.0 for k in names}
    glbs: list[str] = []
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
                per_sample.append(row)
                if glb_dir is not None and len(glbs) < 2 * num_glb:
                    glbs += write_sample_glbs(Path(glb_dir), batch, out.vertices_rec, b, fps)
            skipped += int(batch.get("skipped", 0) or 0)
            batches += 1
    count = len(per_sample)
    result = {
        "metrics": {k: (sums[k] / count if count else math.nan) for k in names},
        "num_samples": count,
        "num_batches": batches,
        "skipped": skipped,
        "glb": glbs,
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amm-eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True, help="exported VAE bundle folder (amm-export)")
    p.add_argument("--shards", required=True,
                   help="subset folder (data/demo/DM_4096v_16f_test), subset name with "
                        "--data-dir, glob / brace pattern of .tar shards, or URL")
    p.add_argument("--data-dir", default=None, help="shard root for a subset name in --shards")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per sequence (default: the subset's T, else 64); longer "
                        "sequences are cut to their first FRAMES frames")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--max-batches", type=int, default=None, help="stop after N batches")
    p.add_argument("--num-workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--write-glb", default=None, metavar="OUTDIR",
                   help="write <key>_gt.glb and <key>_rec.glb of the first samples here")
    p.add_argument("--num-glb", type=int, default=4, help="how many samples get GLBs")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the written GLBs")
    p.add_argument("--json", default=None, metavar="PATH", help="write the results here")
    p.add_argument("--per-sample", action="store_true", help="also print one line per sample")
    p.add_argument("--debug", action="store_true", help="show tracebacks of refused bundles")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.batch_size < 1 or (args.frames is not None and args.frames < 1) or args.num_glb < 0:
        print("amm-eval: error: --batch-size and --frames must be >= 1, --num-glb >= 0",
              file=sys.stderr)
        return 2
    bundle = Path(args.bundle)
    from amm_lightning.bundle import cli_errors, load_bundle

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
        print(f"amm-eval: error: shards not found: {args.shards} ({e})", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    result = evaluate(net, loader, args.device, args.max_batches, args.write_glb, args.num_glb,
                      args.fps)
    result = {"bundle": str(bundle), "shards": args.shards, "frames": frames,
              "batch_size": args.batch_size, "device": str(args.device),
              "global_step": meta.get("global_step"), "seconds": round(time.perf_counter() - t0, 3),
              **result}
    if args.per_sample:
        for row in result["samples"]:
            print(" ".join([row["key"]] + [f"{k}={row[k]:.5g}" for k in metric_names()]))
    print(format_table(result))
    if result["glb"]:
        print(f"{len(result['glb'])} GLB files in {args.write_glb}")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1, allow_nan=True))
    if result["num_samples"] == 0:
        print(f"amm-eval: no sample evaluated from {args.shards}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
