"""Reconstruction evaluation of a VAE bundle on a shard split (paper Sec. "Evaluation
Metrics"): the datamodule's deterministic test stream, the posterior-mean reconstruction of
each batch, the metrics of modules/metrics.py averaged over samples (every clip weighs the
same, as in validation), GLBs and previews of the first samples. ``amm-eval --bundle
--shards`` (amm_lightning/evaluate.py) calls ``evaluate``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Iterator

import torch

from amm_lightning.evaluation.common import safe_name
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
    name = safe_name(batch["keys"][b])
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
    name = safe_name(batch["keys"][b])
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
