"""Processing of one AnimatedMesh clip into training windows (paper, "DyMesh-XL Dataset"):
weld duplicate vertices, clean faces, cap the length, cut overlapping windows,
normalise each window into the unit cube and filter.

Everything here is a pure function of the arrays and a PrepConfig, so results do
not depend on worker count or order.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Iterator

import numpy as np

from data_prep.schema import SUBSET_MAX_VERTICES, WINDOW_FRAMES
from data_prep.synthetic import ORIENTATIONS
from data_prep.types import AnimatedMesh


DISPLACEMENT_MODES = ("from_first", "consecutive")


class Rejected(ValueError):
    """A clip that yields no training data; str(e) is the reason."""


@dataclass
class PrepConfig:
    fps: float = 30.0  # glTF sampling rate
    # procedural clips' random rotation: "upright" (about +y only) or "any" (data_prep.synthetic.clip_rotation)
    synthetic_orientation: str = "upright"
    # procedural clips' rest pose scaled per axis by up to exp(+-this) (data_prep.synthetic.stretch_rest); 0: not
    synthetic_stretch: float = 0.0
    min_frames: int = 16  # clips shorter than the smallest window give nothing
    max_frames: int = 200  # longer clips are cut to their first max_frames frames
    windows: tuple[int, ...] = WINDOW_FRAMES
    # window stride per window size; None -> half the window (8 for 16f, 16 for 32f, ...)
    strides: dict[int, int] | None = None
    tail_window: bool = True  # also take the window that ends on the last frame
    reverse: bool = False  # add reverse-order copies (train split only)
    # bounds on the window's displacement, normalised units; what is measured is set by
    # displacement_mode: "from_first" = max_t,i |v_t,i - v_0,i| (frame-rate independent:
    # < 0.01 is effectively static, > 1.0 = more than the unit cube, an exploding or
    # teleporting sequence), "consecutive" = largest step between consecutive frames
    # (depends on the frame rate; rejects slow real clips at 30 fps)
    displacement_mode: str = "from_first"
    min_displacement: float = 0.01
    max_displacement: float = 1.0
    static_eps: float = 1e-5  # a window whose frames all lie within this of frame 0 is static
    max_face_vertex_ratio: float = 2.5
    subset_max_vertices: tuple[int, ...] = SUBSET_MAX_VERTICES
    cumulative_subsets: bool = True  # DM_8192v also holds meshes <= 4096 vertices
    drop_unreferenced: bool = True  # vertices no face uses are removed
    vertex_dtype: str = "float32"
    val_fraction: float = 0.05
    test_fraction: float = 0.05
    min_val_sources: int = 1
    min_test_sources: int = 1
    val_sources: tuple[str, ...] = ()
    test_sources: tuple[str, ...] = ()
    identity_regex: str = ""  # a regex with one group that extracts the identity from a source id
    shard_max_samples: int = 1000
    shard_max_bytes: int = 1 << 30
    # samples of a subset are written in a seeded pseudo-random order across all of its
    # shards (a loader's shuffle buffer cannot mix shards written source by source);
    # None keeps source order
    shuffle_seed: int | None = 0

    def __post_init__(self):
        if self.synthetic_orientation not in ORIENTATIONS:
            raise ValueError(f"synthetic_orientation must be one of {ORIENTATIONS}, got {self.synthetic_orientation!r}")
        if not 0.0 <= float(self.synthetic_stretch) <= 2.0:
            raise ValueError(f"synthetic_stretch must be in [0, 2] (a factor of up to e^2 per axis), "
                             f"got {self.synthetic_stretch!r}")
        if self.displacement_mode not in DISPLACEMENT_MODES:
            raise ValueError(f"displacement_mode must be one of {DISPLACEMENT_MODES}, "
                             f"got {self.displacement_mode!r}")

    def stride(self, window: int) -> int:
        if self.strides and window in self.strides:
            return max(1, int(self.strides[window]))
        return max(1, window // 2)

    def to_json(self) -> dict:
        d = asdict(self)
        d["windows"] = list(self.windows)
        d["subset_max_vertices"] = list(self.subset_max_vertices)
        d["strides"] = {str(w): self.stride(w) for w in self.windows}
        d["val_sources"] = list(self.val_sources)
        d["test_sources"] = list(self.test_sources)
        return d

    def processing_json(self) -> dict:
        """The options that change what a source turns into (the resume cache key);
        split and shard options are applied later, at assembly."""
        d = self.to_json()
        for k in ("val_fraction", "test_fraction", "min_val_sources", "min_test_sources",
                  "val_sources", "test_sources", "identity_regex", "shard_max_samples",
                  "shard_max_bytes", "shuffle_seed"):
            d.pop(k)
        return d


@dataclass
class Window:
    start: int
    frames: int
    reversed: bool
    vertices: np.ndarray  # (T, N, 3) float32, normalised
    center: np.ndarray  # (3,)
    scale: float
    max_step: float  # max inter-frame vertex displacement, normalised units
    max_from_first: float  # max vertex distance from the window's first frame


@dataclass
class CleanClip:
    vertices: np.ndarray  # (T, N, 3) float32, original coordinates, welded
    faces: np.ndarray  # (M, 3) int64
    frames_in: int  # frames before capping
    vertices_in: int  # vertices before welding
    faces_in: int
    filtered: dict[str, int] = field(default_factory=dict)  # window rejects by reason


# --------------------------------------------------------------------------- checks

def check_arrays(mesh: AnimatedMesh) -> None:
    """NaN/Inf, out-of-range or malformed indices, empty meshes -> Rejected."""
    v, f = mesh.vertices, mesh.faces
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[0] < 1:
        raise Rejected(f"vertices must be (T, N, 3), got {v.shape}")
    if v.shape[1] < 3:
        raise Rejected(f"too few vertices ({v.shape[1]})")
    if f.ndim != 2 or f.shape[-1] != 3 or len(f) == 0:
        raise Rejected(f"no triangles (faces shape {f.shape})")
    bad = ~np.isfinite(v)
    if bad.any():
        frames = np.unique(np.nonzero(bad)[0])
        raise Rejected(f"NaN/Inf vertex coordinates ({int(bad.sum())} values, first in frame "
                       f"{int(frames[0])})")
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= v.shape[1]:
        raise Rejected(f"face index out of range: [{lo}, {hi}] for {v.shape[1]} vertices")


# --------------------------------------------------------------------------- geometry

def weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices whose positions are equal in every frame; faces are remapped.
    The first occurrence of each position track keeps its place in the order."""
    t, n, _ = vertices.shape
    tracks = np.ascontiguousarray(vertices.transpose(1, 0, 2).reshape(n, t * 3)) + 0.0  # -0 == 0
    rows = tracks.view(np.dtype((np.void, tracks.dtype.itemsize * t * 3)))[:, 0]
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique groups in first-occurrence order
    new_index = np.empty(len(first), np.int64)
    new_index[order] = np.arange(len(first))
    remap = new_index[inverse.reshape(-1)]
    return vertices[:, np.sort(first)], remap[faces]


def clean_faces(faces: np.ndarray) -> np.ndarray:
    """Drop degenerate faces (a repeated index) and duplicates (the same three
    vertices in any order); the first of duplicates is kept, order preserved."""
    f = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
              & (faces[:, 0] != faces[:, 2])]
    if len(f) == 0:
        return f.reshape(0, 3)
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return f[np.sort(first)]


def drop_unreferenced(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.zeros(vertices.shape[1], bool)
    used[faces.reshape(-1)] = True
    if used.all():
        return vertices, faces
    new_index = np.cumsum(used) - 1
    return vertices[:, used], new_index[faces]


def normalise(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre on the frame-0 centroid and scale so every frame fits [-0.5, 0.5]^3.
    Returns (normalised, center, scale) with original = normalised * scale + center."""
    v = vertices.astype(np.float64)
    center = v[0].mean(axis=0)
    scale = 2.0 * float(np.abs(v - center).max())
    if not scale > 0:
        raise Rejected("zero spatial extent")
    return ((v - center) / scale).astype(np.float32), center, scale


def max_step_displacement(vertices: np.ndarray) -> float:
    """Largest distance any vertex moves between two consecutive frames."""
    if len(vertices) < 2:
        return 0.0
    step = np.diff(vertices, axis=0)
    return float(np.sqrt((step * step).sum(-1)).max())


def max_displacement_from_first(vertices: np.ndarray) -> float:
    """Largest distance any vertex gets from its position in the first frame."""
    d = vertices - vertices[:1]
    return float(np.sqrt((d * d).sum(-1)).max())


def window_displacement(vertices: np.ndarray, mode: str) -> float:
    if mode == "consecutive":
        return max_step_displacement(vertices)
    if mode == "from_first":
        return max_displacement_from_first(vertices)
    raise ValueError(f"unknown displacement_mode {mode!r}")


def window_starts(num_frames: int, window: int, stride: int, tail: bool = True) -> list[int]:
    if num_frames < window:
        return []
    starts = list(range(0, num_frames - window + 1, stride))
    if tail and starts[-1] != num_frames - window:
        starts.append(num_frames - window)
    return starts


# --------------------------------------------------------------------------- pipeline

def clean_clip(mesh: AnimatedMesh, cfg: PrepConfig) -> CleanClip:
    """Checks, cap, weld and face cleanup of one clip; raises Rejected."""
    check_arrays(mesh)
    frames_in = mesh.num_frames
    if frames_in == 1:
        raise Rejected("static (single frame, no animation)")
    if frames_in < cfg.min_frames:
        raise Rejected(f"too short ({frames_in} frames < {cfg.min_frames})")
    vertices = np.asarray(mesh.vertices[: cfg.max_frames], np.float32)
    faces = np.asarray(mesh.faces, np.int64)
    vertices, faces = weld(vertices, faces)
    faces = clean_faces(faces)
    if len(faces) == 0:
        raise Rejected("no non-degenerate faces")
    if cfg.drop_unreferenced:
        vertices, faces = drop_unreferenced(vertices, faces)
    n, m = vertices.shape[1], len(faces)
    if m / n > cfg.max_face_vertex_ratio:
        raise Rejected(f"face/vertex ratio {m / n:.2f} > {cfg.max_face_vertex_ratio} "
                       f"({m} faces, {n} vertices)")
    largest = max(cfg.subset_max_vertices)
    if n > largest:
        raise Rejected(f"too many vertices ({n} > {largest} after welding)")
    if np.abs(vertices - vertices[:1]).max() <= 0:
        raise Rejected("static (no vertex moves)")
    return CleanClip(vertices, faces, frames_in, mesh.num_vertices, mesh.num_faces)


def iter_windows(clip: CleanClip, cfg: PrepConfig) -> Iterator[Window]:
    """Normalised, filtered windows of a cleaned clip (forward, then reversed copy).
    Rejected windows are counted in clip.filtered by reason."""
    total = clip.vertices.shape[0]
    for size in sorted(cfg.windows):
        for start in window_starts(total, size, cfg.stride(size), cfg.tail_window):
            raw = clip.vertices[start:start + size]
            for rev in ((False, True) if cfg.reverse else (False,)):
                seq = raw[::-1] if rev else raw
                v, center, scale = normalise(seq)
                reason = window_filter(v, cfg)
                if reason:
                    key = f"{reason} ({size}f)"
                    clip.filtered[key] = clip.filtered.get(key, 0) + 1
                    continue
                yield Window(start, size, rev, v, center, scale, max_step_displacement(v),
                             max_displacement_from_first(v))


def window_filter(v: np.ndarray, cfg: PrepConfig) -> str:
    """'' when the normalised window passes, else a short reason."""
    if np.abs(v - v[:1]).max() <= cfg.static_eps:
        return "static window"
    what = ("max inter-frame displacement" if cfg.displacement_mode == "consecutive"
            else "max displacement from first frame")
    d = window_displacement(v, cfg.displacement_mode)
    if d < cfg.min_displacement:
        return f"{what} < {cfg.min_displacement}"
    if d > cfg.max_displacement:
        return f"{what} > {cfg.max_displacement}"
    return ""


def subsets_for(num_vertices: int, cfg: PrepConfig) -> list[int]:
    """Max-vertex subsets a mesh of num_vertices belongs to."""
    fits = [m for m in sorted(cfg.subset_max_vertices) if num_vertices <= m]
    if not fits:
        return []
    return fits if cfg.cumulative_subsets else fits[:1]
