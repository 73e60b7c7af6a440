"""Static mesh input for sampling: any file trimesh reads -> one welded triangle mesh.

The model sees one mesh per input (paper: a static mesh (F, V_0)), so every mesh /
primitive of the file is put in world space (node transforms applied), concatenated and
welded exactly as data_prep does for training data (data_prep.process: weld equal
positions, drop degenerate and duplicate faces, drop vertices no face uses). The file's
own parts, in world space with their materials and UVs, are kept for output: the GLB
writer moves each original vertex with the welded vertex it was merged into.

Shapes: vertices (N, 3) welded, faces (M, 3) into them; raw_vertices (R, 3) the parts'
vertices concatenated in part order; raw_to_welded (R,) the welded vertex of each.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from data_prep.process import clean_faces, drop_unreferenced, weld

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl")


class MeshInputError(ValueError):
    """An input mesh that cannot be animated; str(e) is one line naming file and problem."""


@dataclass
class StaticMesh:
    vertices: np.ndarray  # (N, 3) float64 welded, in the file's world coordinates
    faces: np.ndarray  # (M, 3) int64 into vertices, cleaned
    parts: list[trimesh.Trimesh]  # the file's meshes in world space, visuals kept
    raw_to_welded: np.ndarray  # (R,) int64, R = sum of the parts' vertex counts
    source: str = ""
    is_gltf: bool = False
    info: dict = field(default_factory=dict)

    @property
    def raw_vertices(self) -> np.ndarray:
        """(R, 3) the parts' vertices concatenated in part order."""
        return np.concatenate([np.asarray(p.vertices, np.float64) for p in self.parts])

    @property
    def part_offsets(self) -> np.ndarray:
        """(P + 1,) start of each part in the raw vertex order."""
        return np.cumsum([0] + [len(p.vertices) for p in self.parts])

    def raw_frames(self, frames: np.ndarray) -> np.ndarray:
        """Welded frames (T, N, 3) -> raw frames (T, R, 3): each raw vertex moves by its
        welded vertex's displacement from the rest pose."""
        f = np.asarray(frames, np.float64)
        return self.raw_vertices[None] + (f - self.vertices[None])[:, self.raw_to_welded]


def _read_scene(path: Path) -> trimesh.Scene:
    try:
        # process=False: keep the file's vertex order and count (no merging by trimesh)
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as e:  # trimesh raises many kinds for a bad file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise MeshInputError(f"{path}: not a readable mesh file ({msg})") from None
    if not isinstance(scene, trimesh.Scene):
        raise MeshInputError(f"{path}: not a readable mesh file")
    return scene


def load_static_mesh(path: str | Path) -> StaticMesh:
    """Read .glb/.gltf/.obj/.ply/.off/.stl, merge its meshes in world space and weld.

    Raises MeshInputError (one line, names the file) for a missing/unreadable file, a
    file without triangles, NaN/Inf coordinates or a mesh whose faces all degenerate.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshInputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshInputError(f"{path}: unsupported mesh type {suffix!r} "
                             f"(use one of {', '.join(MESH_SUFFIXES)})")
    scene = _read_scene(path)
    # world-space copies of every instance; visuals (materials, UVs) travel with them
    parts = [g for g in scene.dump(concatenate=False)
             if isinstance(g, trimesh.Trimesh) and len(g.faces) and len(g.vertices)]
    if not parts:
        raise MeshInputError(f"{path}: no triangle faces in the file (points/lines only or empty)")
    mesh = weld_parts(parts, str(path))
    mesh.is_gltf = suffix in (".glb", ".gltf")
    return mesh


def weld_parts(parts: list[trimesh.Trimesh], name: str) -> StaticMesh:
    """Concatenate world-space parts and weld them as data_prep does; checks values."""
    raw = np.concatenate([np.asarray(p.vertices, np.float64) for p in parts])  # (R, 3)
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    raw_faces = np.concatenate([np.asarray(p.faces, np.int64) + o
                                for p, o in zip(parts, offsets[:-1])])
    bad = ~np.isfinite(raw)
    if bad.any():
        raise MeshInputError(f"{name}: {int(bad.any(axis=1).sum())} vertices have NaN/Inf "
                             f"coordinates")
    if raw_faces.min() < 0 or raw_faces.max() >= len(raw):
        raise MeshInputError(f"{name}: face index out of range for {len(raw)} vertices")

    # data_prep's weld on one frame; passing arange as "faces" returns its vertex remap
    welded, raw_to_weld = weld(raw[None], np.arange(len(raw)))
    faces = clean_faces(raw_to_weld[raw_faces])
    if len(faces) == 0:
        raise MeshInputError(f"{name}: every face is degenerate (repeated vertex)")
    # drop_unreferenced on positions plus an index channel tells which vertices it kept
    tagged = np.concatenate([welded, np.zeros_like(welded)], axis=0)  # (2, n, 3)
    tagged[1, :, 0] = np.arange(welded.shape[1])
    kept_tagged, faces = drop_unreferenced(tagged, faces)
    kept = kept_tagged[1, :, 0].astype(np.int64)  # welded index of each kept vertex
    vertices = kept_tagged[0]
    new_index = np.full(welded.shape[1], -1, np.int64)
    new_index[kept] = np.arange(len(kept))
    raw_to_welded = new_index[raw_to_weld]
    lonely = raw_to_welded < 0
    if lonely.any():
        # vertices no face uses are not animated by the model; they follow the nearest one
        _, near = cKDTree(vertices).query(raw[lonely])
        raw_to_welded[lonely] = near
    if not np.ptp(vertices, axis=0).max() > 0:
        raise MeshInputError(f"{name}: zero spatial extent (all vertices coincide)")
    return StaticMesh(vertices=vertices, faces=np.asarray(faces, np.int64), parts=list(parts),
                      raw_to_welded=raw_to_welded, source=name,
                      info={"raw_vertices": int(len(raw)), "raw_faces": int(len(raw_faces)),
                            "parts": len(parts), "unreferenced": int(lonely.sum())})


def static_mesh_from_arrays(vertices, faces, name: str = "mesh") -> StaticMesh:
    """A StaticMesh from arrays (one part, no materials), welded like a file would be."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
        raise MeshInputError(f"{name}: need vertices (N, 3) and faces (M, 3), got "
                             f"{v.shape} and {f.shape}")
    return weld_parts([trimesh.Trimesh(v, f, process=False)], name)
