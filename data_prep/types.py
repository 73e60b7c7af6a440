"""In-memory types shared by the stages: AnimatedMesh (what every reader returns and
the processing stage consumes) and Progress (what a run reports as it goes)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class ReadError(ValueError):
    """A file that cannot be turned into animated meshes; the message says why."""


def mesh_arrays(vertices, faces, max_frames: int | None = None,
                what: str = "") -> tuple[np.ndarray, np.ndarray]:
    """A reader's raw arrays checked and converted: vertices (N, 3) or (T, N, 3) ->
    (T, N, 3) float32, cut to max_frames first; faces integer (M, 3) -> int64.
    Raises ReadError (messages start with `what`, e.g. "npz ")."""
    try:
        vertices, faces = np.asarray(vertices), np.asarray(faces)
    except (TypeError, ValueError) as e:  # ragged lists, odd objects
        raise ReadError(f"{what}vertices/faces are not numeric arrays ({e})") from e
    if vertices.ndim == 2:
        vertices = vertices[None]  # a static mesh: one frame
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise ReadError(f"{what}vertices must be (T, N, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.dtype.kind not in "iu":
        raise ReadError(f"{what}faces must be integer (M, 3), got {faces.dtype} {faces.shape}")
    if max_frames:
        vertices = vertices[:max_frames]
    try:
        vertices = vertices.astype(np.float32)
    except (TypeError, ValueError) as e:
        raise ReadError(f"{what}vertices are not numeric ({vertices.dtype}: {e})") from e
    return vertices, faces.astype(np.int64)


@dataclass
class AnimatedMesh:
    """One animation clip of one source file, in the source's own coordinates.

    vertices: (T, N, 3) float32, one position per vertex per frame (T == 1 for a
    static mesh). faces: (M, 3) integer triangle indices into the N vertices.
    """

    vertices: np.ndarray
    faces: np.ndarray
    fps: float
    clip: str = ""  # clip name; "" when the file has a single unnamed clip
    source: str = ""  # path of the file it came from
    licence: str = ""  # licence / attribution text when the file carries it
    caption: str = ""  # caption stored in the file itself (DyMesh .bin, npz), if any
    captions: tuple[str, ...] = ()  # more phrasings of the same motion (procedural clips), after caption
    synthetic: bool = False
    extra: dict = field(default_factory=dict)  # reader-specific facts (e.g. raw vertex count)

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def __repr__(self) -> str:  # arrays are too long for the default repr
        return (f"AnimatedMesh(clip={self.clip!r}, source={self.source!r}, T={self.num_frames}, "
                f"N={self.num_vertices}, M={self.num_faces}, fps={self.fps})")


@dataclass
class Progress:
    """What prepare() reports to its on_progress callback: once when a phase starts
    and after every source staged ("stage") or subset written ("assemble")."""

    phase: str  # "stage" | "assemble"
    done: int  # stage: sources finished (cached ones included); assemble: samples written
    total: int
    accepted: int = 0  # stage: sources with samples so far
    rejected: int = 0
    windows: int = 0
    item: str = ""  # the source or subset just finished ("" at the start of the phase)
    item_done: int = 0  # assemble: samples in the subset just written (done counts all subsets)
