"""`.npz` reader: arrays `vertices` (T, N, 3) and `faces` (M, 3); optional `fps`,
`caption`, `clip`, `licence`. Loaded with allow_pickle=False."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_prep.types import AnimatedMesh, ReadError


def _scalar_str(data, name: str) -> str:
    if name not in data.files:
        return ""
    v = data[name]
    return str(v.item() if v.ndim == 0 else v.tolist())


def read_npz(path: str | Path, fps: float = 30.0, max_frames: int | None = None,
             **_ignored) -> list[AnimatedMesh]:
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as e:  # object arrays need pickle: refused
        raise ReadError(f"npz holds pickled objects, refused ({e})") from e
    except Exception as e:
        raise ReadError(f"not a readable .npz ({type(e).__name__}: {e})") from e
    with data:
        for name in ("vertices", "faces"):
            if name not in data.files:
                raise ReadError(f"npz lacks array {name!r} (has {sorted(data.files)})")
        vertices = np.asarray(data["vertices"])
        faces = np.asarray(data["faces"])
        if vertices.ndim == 2:
            vertices = vertices[None]
        if vertices.ndim != 3 or vertices.shape[-1] != 3:
            raise ReadError(f"npz vertices must be (T, N, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[-1] != 3 or faces.dtype.kind not in "iu":
            raise ReadError(f"npz faces must be integer (M, 3), got {faces.dtype} {faces.shape}")
        if max_frames:
            vertices = vertices[:max_frames]
        file_fps = float(data["fps"]) if "fps" in data.files else float(fps)
        return [AnimatedMesh(vertices.astype(np.float32), faces.astype(np.int64), file_fps,
                             _scalar_str(data, "clip"), str(path), _scalar_str(data, "licence"),
                             _scalar_str(data, "caption"))]
