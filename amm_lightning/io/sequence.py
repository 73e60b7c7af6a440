"""Plain array outputs of an animation: one .npz, or one .obj per frame.

Both hold the welded mesh the model animated (vertices (T, N, 3), faces (M, 3)) in the
input's own coordinates; the GLB output (animated_glb.py) is the one that keeps the
file's parts, materials and UVs.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def _check(vertices, faces):
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int64)
    if v.ndim != 3 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (T, N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (len(f) and (f.min() < 0 or f.max() >= v.shape[1])):
        raise ValueError(f"faces must be (M, 3) indices into {v.shape[1]} vertices")
    return v, f


def write_npz(path, vertices, faces, fps: float = 30.0, **extra) -> Path:
    """np.savez with vertices (T, N, 3) float32, faces (M, 3) int64, fps and any extra
    arrays (e.g. prompt). Loads with np.load(path) (no pickle: plain arrays only)."""
    v, f = _check(vertices, faces)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, vertices=v, faces=f, fps=np.float32(fps),
             **{k: np.asarray(x) for k, x in extra.items()})
    os.replace(tmp, path)
    return path


def obj_frame_paths(path, num_frames: int) -> list[Path]:
    """out.obj -> out_0000.obj, out_0001.obj, ...; a folder -> folder/frame_0000.obj."""
    path = Path(path)
    if path.suffix.lower() == ".obj":
        return [path.with_name(f"{path.stem}_{t:04d}.obj") for t in range(num_frames)]
    return [path / f"frame_{t:04d}.obj" for t in range(num_frames)]


def write_obj_frames(path, vertices, faces) -> list[Path]:
    """One Wavefront OBJ per frame (positions + triangles, 1-based indices)."""
    v, f = _check(vertices, faces)
    paths = obj_frame_paths(path, len(v))
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    face_text = "\n".join(f"f {a} {b} {c}" for a, b, c in (f + 1).tolist())
    for frame, p in zip(v, paths):
        vert_text = "\n".join(f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in frame.tolist())
        p.write_text(f"# frame {p.stem}\n{vert_text}\n{face_text}\n")
    return paths
