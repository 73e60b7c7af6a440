"""`.npz` reader: arrays `vertices` (T, N, 3) and `faces` (M, 3); optional `fps`,
`caption`, `clip`, `licence`. Loaded with allow_pickle=False."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_prep.types import AnimatedMesh, ReadError, mesh_arrays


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
        vertices, faces = mesh_arrays(data["vertices"], data["faces"], max_frames, "npz ")
        file_fps = float(data["fps"]) if "fps" in data.files else float(fps)
        return [AnimatedMesh(vertices, faces, file_fps,
                             _scalar_str(data, "clip"), str(path), _scalar_str(data, "licence"),
                             _scalar_str(data, "caption"))]
