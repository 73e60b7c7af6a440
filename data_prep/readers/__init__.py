"""Readers: one module per input format, all returning list[AnimatedMesh] (one per clip).

`read_any(path)` picks the reader from the suffix (or, for a folder, its frame files).
"""

from __future__ import annotations

from pathlib import Path

from data_prep.types import AnimatedMesh, ReadError

from .anime import read_anime
from .dymesh_bin import read_dymesh_bin
from .frames import FRAME_SUFFIXES, frame_files, read_frames
from .gltf import read_gltf
from .npz import read_npz

READERS = {
    ".gltf": read_gltf,
    ".glb": read_gltf,
    ".anime": read_anime,
    ".npz": read_npz,
    ".bin": read_dymesh_bin,
    ".pkl": read_dymesh_bin,
}
# single-file suffixes the CLI collects when it walks a folder
INPUT_SUFFIXES = tuple(READERS)


def is_frame_folder(path: Path) -> bool:
    return path.is_dir() and bool(frame_files(path))


def read_any(path: str | Path, **options) -> list[AnimatedMesh]:
    """Read one input. Options: fps, max_frames (and reader-specific ones).
    Raises ReadError with the reason when the input cannot be read."""
    path = Path(path)
    if path.is_dir():
        return read_frames(path, **options)
    suffix = path.suffix.lower()
    if is_gltf_buffer(path):
        raise ReadError("this .bin is a glTF buffer, read it through its .gltf")
    reader = READERS.get(suffix)
    if reader is None:
        raise ReadError(f"unsupported file type {suffix!r}")
    try:
        return reader(path, **options)
    except ReadError:
        raise
    except MemoryError as e:
        raise ReadError("out of memory while reading") from e
    except Exception as e:  # a reader bug or odd file must not stop a corpus run
        raise ReadError(f"{type(e).__name__}: {e}") from e


def is_gltf_buffer(path: Path) -> bool:
    """A .bin next to a .gltf with the same stem is that file's external buffer."""
    return path.suffix.lower() == ".bin" and any(
        path.with_suffix(s).exists() for s in (".gltf", ".GLTF"))


__all__ = ["AnimatedMesh", "ReadError", "read_any", "read_gltf", "read_anime", "read_npz",
           "read_frames", "read_dymesh_bin", "INPUT_SUFFIXES", "FRAME_SUFFIXES",
           "is_frame_folder", "is_gltf_buffer"]
