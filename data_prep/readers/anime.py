"""DeformingThings4D `.anime` reader.

Layout (little-endian, no magic): int32 nf, nv, nt; float32[nv*3] frame-0 vertices;
int32[nt*3] triangles; float32[(nf-1)*nv*3] offsets of frames 1..nf-1 from frame 0.
The header is checked against the file size before anything is allocated, so a
lying header cannot make the reader allocate gigabytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_prep.types import AnimatedMesh, ReadError

HEADER_BYTES = 12
DT4D_FPS = 30.0  # DeformingThings4D sequences are rendered at 30 fps
MAX_FRAMES_IN_FILE = 1_000_000
MAX_VERTICES_IN_FILE = 10_000_000


def expected_size(nf: int, nv: int, nt: int) -> int:
    return HEADER_BYTES + 12 * nv + 12 * nt + 12 * (nf - 1) * nv


def read_anime(path: str | Path, fps: float = DT4D_FPS, max_frames: int | None = None,
               **_ignored) -> list[AnimatedMesh]:
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            header = fh.read(HEADER_BYTES)
            if len(header) < HEADER_BYTES:
                raise ReadError(f"truncated .anime: {size} bytes, shorter than the 12-byte header")
            nf, nv, nt = (int(x) for x in np.frombuffer(header, "<i4"))
            if nf < 1 or nv < 1 or nt < 0 or nf > MAX_FRAMES_IN_FILE or nv > MAX_VERTICES_IN_FILE:
                raise ReadError(f".anime header is implausible: frames={nf} vertices={nv} "
                                f"triangles={nt}")
            want = expected_size(nf, nv, nt)
            if want != size:
                raise ReadError(f".anime header (frames={nf} vertices={nv} triangles={nt}) "
                                f"implies {want} bytes, file has {size}")
            verts0 = np.fromfile(fh, "<f4", nv * 3).reshape(nv, 3)
            faces = np.fromfile(fh, "<i4", nt * 3).reshape(nt, 3).astype(np.int64)
            keep = nf if not max_frames else min(nf, int(max_frames))
            offsets = np.fromfile(fh, "<f4", (keep - 1) * nv * 3).reshape(keep - 1, nv, 3)
    except OSError as e:
        raise ReadError(f"cannot read file: {e}") from e
    vertices = np.empty((keep, nv, 3), np.float32)
    vertices[0] = verts0
    vertices[1:] = verts0[None] + offsets  # offsets are from frame 0, not the previous frame
    return [AnimatedMesh(vertices, faces, float(fps), "", str(path),
                         extra={"frames_in_file": nf})]


def write_anime(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write the layout above (tests and format conversion)."""
    vertices = np.asarray(vertices, np.float32)
    nf, nv, _ = vertices.shape
    with open(path, "wb") as fh:
        fh.write(np.array([nf, nv, len(faces)], "<i4").tobytes())
        fh.write(vertices[0].astype("<f4").tobytes())
        fh.write(np.asarray(faces, "<i4").tobytes())
        fh.write((vertices[1:] - vertices[:1]).astype("<f4").tobytes())
