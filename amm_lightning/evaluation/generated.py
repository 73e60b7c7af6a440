"""Generation metrics of generated animations (the .npz files amm-sample writes, or folders
of them): AMD, rho_abn^2 against the rest pose, LRE and SIR (modules/generation_metrics.py),
averaged over files, next to the paper's values. ``amm-eval --generated``
(amm_lightning/evaluate_generated.py) calls ``evaluate_generated``."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from amm_lightning.evaluation.common import safe_name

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
    return [str(p) for p in write_preview(Path(out_dir) / f"{safe_name(path.stem)}_preview.gif",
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
