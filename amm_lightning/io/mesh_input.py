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

import base64
import binascii
import json
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote, unquote_to_bytes

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from data_prep.process import clean_faces, drop_unreferenced, weld

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl")
MAX_COORDINATE = 1e18  # its square (1e36) still fits float32 (max 3.4e38)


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


def _gltf_document(path: Path) -> tuple[dict, int | None]:
    """(glTF JSON, length of the GLB's BIN chunk or None) without trusting the file."""
    data = path.read_bytes()
    if path.suffix.lower() == ".gltf":
        return json.loads(data.decode("utf-8")), None
    if len(data) < 20 or data[:4] != b"glTF":
        raise ValueError("not a binary glTF (no 'glTF' magic)")
    n = int.from_bytes(data[12:16], "little")
    if data[16:20] != b"JSON" or 20 + n > len(data):
        raise ValueError("JSON chunk runs past the end of the file")
    doc = json.loads(data[20:20 + n].decode("utf-8"))
    rest = data[20 + n:]  # chunk lengths are padded to 4 bytes by the format
    bin_len = int.from_bytes(rest[:4], "little") if len(rest) >= 8 and rest[4:8] == b"BIN\0" else None
    if bin_len is not None and bin_len > len(rest) - 8:
        raise ValueError(f"BIN chunk claims {bin_len} bytes, the file holds {len(rest) - 8}")
    return doc, bin_len


def _buffer_bytes(path: Path, buf: dict, bin_len: int | None) -> int:
    """How many bytes a glTF buffer really holds (data URI decoded, file size, GLB chunk)."""
    uri = buf.get("uri")
    if uri is None:
        return bin_len or 0
    if not isinstance(uri, str):
        raise ValueError("buffer uri is not a string")
    if uri.startswith("data:"):
        head, _, payload = uri.partition(",")
        if not head.endswith(";base64"):
            return len(unquote_to_bytes(payload))
        return len(base64.b64decode(payload, validate=False))
    target = path.parent / unquote(uri)
    return target.stat().st_size if target.is_file() else 0


def gltf_resources(path: str | Path) -> list[Path]:
    """The external files (buffers, images) a .gltf / .glb names: inputs too."""
    path = Path(path)
    if path.suffix.lower() not in (".gltf", ".glb") or not path.is_file():
        return []
    try:
        doc, _ = _gltf_document(path)
        uris = [e.get("uri") for key in ("buffers", "images") for e in doc.get(key, []) if isinstance(e, dict)]
    except (ValueError, OSError, AttributeError, TypeError):
        return []  # a broken file is refused, one line, when it is read
    return [path.parent / unquote(u) for u in uris if isinstance(u, str) and not u.startswith("data:")]


def check_gltf_buffers(path: Path) -> None:
    """Refuse a glTF whose buffers hold fewer bytes than they claim, or whose buffer views
    and accessors reach past them (trimesh would read short or pad silently)."""
    try:
        doc, bin_len = _gltf_document(path)
        buffers = doc.get("buffers", [])
        held = [_buffer_bytes(path, b, bin_len if i == 0 else None) for i, b in enumerate(buffers)]
        for i, (b, n) in enumerate(zip(buffers, held)):
            if int(b.get("byteLength", 0)) > n:
                raise ValueError(f"buffer {i} claims {b['byteLength']} bytes but holds {n}")
        views = doc.get("bufferViews", [])
        for i, v in enumerate(views):
            end = int(v.get("byteOffset", 0)) + int(v["byteLength"])
            if int(v["buffer"]) >= len(buffers) or end > int(buffers[int(v["buffer"])].get("byteLength", 0)):
                raise ValueError(f"bufferView {i} reaches past its buffer")
        sizes = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
        comps = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
        for i, a in enumerate(doc.get("accessors", [])):
            if "bufferView" not in a:
                continue
            v = views[int(a["bufferView"])]
            elem = sizes.get(int(a["componentType"]), 4) * comps.get(a.get("type"), 1)
            stride = int(v.get("byteStride", 0)) or elem
            count = int(a["count"])
            need = int(a.get("byteOffset", 0)) + (count - 1) * stride + elem if count else 0
            if need > int(v["byteLength"]):
                raise ValueError(f"accessor {i} needs {need} bytes, its bufferView holds {v['byteLength']}")
    except (ValueError, KeyError, TypeError, IndexError, OSError, binascii.Error) as e:
        raise MeshInputError(f"{path}: not a readable mesh file (broken glTF: {' '.join(str(e).split())})") from None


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
    if suffix in (".glb", ".gltf"):
        check_gltf_buffers(path)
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
    big = float(np.abs(raw).max())
    if big > MAX_COORDINATE:
        raise MeshInputError(f"{name}: coordinates reach {big:.3g}; beyond {MAX_COORDINATE:.0e} squared "
                             f"distances overflow float32 (previews, metrics): rescale the mesh")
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
