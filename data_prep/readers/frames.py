"""Folders of per-frame OBJ / PLY files with one topology (frame order = natural sort
of the file names: frame2 before frame10)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from data_prep.types import AnimatedMesh, ReadError

FRAME_SUFFIXES = (".obj", ".ply")


def natural_key(name: str):
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def frame_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def _load_frame(path: Path):
    import trimesh  # imported here: slow to import, only this reader needs it

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:
        raise ReadError(f"frame {path.name} does not load ({type(e).__name__}: {e})") from e
    if not hasattr(mesh, "vertices") or len(mesh.vertices) == 0:
        raise ReadError(f"frame {path.name} has no vertices")
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int64)


def read_frames(folder: str | Path, fps: float = 30.0, max_frames: int | None = None,
                **_ignored) -> list[AnimatedMesh]:
    folder = Path(folder)
    files = frame_files(folder)
    if not files:
        raise ReadError("folder has no .obj/.ply frames")
    if max_frames:
        files = files[:max_frames]
    verts0, faces = _load_frame(files[0])
    vertices = np.empty((len(files), len(verts0), 3), np.float32)
    vertices[0] = verts0
    for t, f in enumerate(files[1:], start=1):
        v, fc = _load_frame(f)
        if v.shape != verts0.shape or not np.array_equal(fc, faces):
            raise ReadError(f"frame {f.name} has a different topology than {files[0].name} "
                            f"({len(v)} vs {len(verts0)} vertices)")
        vertices[t] = v
    return [AnimatedMesh(vertices, faces, float(fps), "", str(folder))]
