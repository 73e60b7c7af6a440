"""Vertex animation -> animated glTF 2.0 binary (.glb).

Only the GLB framing (pack_glb; unpack_glb reads with data_prep's parse_glb) and the accessor layout
(BinChunk) are our own; trimesh writes the input's parts for animated_glb.py and the tests read files back
with pygltflib. Why not pygltflib for the framing too (bench/handwritten_bench.py, 2-core VM
under load, 50,176 vertices x 64 frames, 38 MB): it packs the same document and BIN chunk in
0.22 s vs 0.14 s here at the same peak memory, and round-trips trimesh's document through its
dataclasses (adding spec defaults); the accessor/bufferView layout from numpy arrays would
still be ours, since pygltflib takes a finished binary blob. Nothing to gain, so the plain
dict + bytes path stays.

glTF has no per-frame vertex buffers, so a (T, N, 3) animation is stored the way the
spec does vertex animation: frame 0 is the mesh's POSITION, frame t >= 1 is morph
target t-1 holding POSITION deltas v_t - v_0, and one animation drives the mesh
`weights` with a LINEAR sampler whose key t (time t / fps) is the one-hot vector of
frame t. Between keys the viewer blends two neighbouring frames, i.e. linear
interpolation of the vertices. All arrays are float32 / uint32.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from data_prep.readers.gltf_container import CHUNK_BIN, CHUNK_JSON, GLB_MAGIC, parse_glb  # the reader's framing
FLOAT, UNSIGNED_INT = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


class BinChunk:
    """The BIN chunk under construction: every bufferView starts 4-byte aligned."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, target: int | None = None,
            min_max: bool = False) -> int:
        """Append array as its own bufferView + accessor; returns the accessor index."""
        a = np.ascontiguousarray(array)
        pad = (-len(self.data)) % 4
        self.data.extend(b"\0" * pad)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": a.nbytes}
        if target is not None:
            view["target"] = target
        self.data.extend(a.tobytes())
        self.views.append(view)
        count = a.shape[0]  # SCALAR arrays are 1-D, VEC3 arrays (count, 3)
        acc = {"bufferView": len(self.views) - 1, "byteOffset": 0,
               "componentType": FLOAT if a.dtype == np.float32 else UNSIGNED_INT,
               "count": int(count), "type": kind}
        if min_max:
            flat = a.reshape(int(count), -1)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _safe_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    from amm_lightning.geometry import vertex_normals_np

    n = vertex_normals_np(vertices, faces)
    # the spec wants unit normals; a vertex no face uses has none, give it +z
    lonely = np.linalg.norm(n, axis=1) < 0.5
    n[lonely] = (0.0, 0.0, 1.0)
    return n.astype(np.float32)


def build_glb(vertices, faces, fps: float = 30.0, name: str = "animation",
              normals: bool = True, morph_normals: bool = False,
              center=None, scale=None) -> bytes:
    """The .glb bytes of a vertex animation; see write_animated_glb."""
    v = np.asarray(vertices, np.float64)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[0] < 1 or v.shape[1] < 1:
        raise ValueError(f"vertices must be (T, N, 3), got {np.shape(vertices)}")
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(axis=1)]  # padding rows of a batch
    if len(f) and f.max() >= v.shape[1]:
        raise ValueError(f"face index {int(f.max())} out of range for {v.shape[1]} vertices")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN/Inf")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if scale is not None:
        v = v * float(np.asarray(scale).reshape(()))
    if center is not None:
        v = v + np.asarray(center, np.float64).reshape(1, 1, 3)
    num_frames = v.shape[0]

    b = BinChunk()
    base = v[0].astype(np.float32)
    attributes = {"POSITION": b.add(base, "VEC3", ARRAY_BUFFER, min_max=True)}
    base_normals = None
    if (normals or morph_normals) and len(f):
        base_normals = _safe_normals(base, f)
        if normals:
            attributes["NORMAL"] = b.add(base_normals, "VEC3", ARRAY_BUFFER)
    primitive = {"attributes": attributes, "mode": 4}
    if len(f):
        primitive["indices"] = b.add(f.astype(np.uint32).reshape(-1), "SCALAR",
                                     ELEMENT_ARRAY_BUFFER, min_max=True)
        # indices accessors need integer min/max
        acc = b.accessors[primitive["indices"]]
        acc["min"], acc["max"] = [int(acc["min"][0])], [int(acc["max"][0])]
    else:
        primitive["mode"] = 0  # no faces: a point cloud still shows the motion

    targets = []
    for t in range(1, num_frames):
        # delta in float64, then float32: base + delta reproduces frame t to float32 precision
        target = {"POSITION": b.add((v[t] - v[0]).astype(np.float32), "VEC3", ARRAY_BUFFER,
                                    min_max=True)}
        if morph_normals and base_normals is not None:
            target["NORMAL"] = b.add(_safe_normals(v[t], f) - base_normals, "VEC3", ARRAY_BUFFER)
        targets.append(target)

    mesh = {"name": name, "primitives": [primitive]}
    doc: dict = {
        "asset": {"version": "2.0", "generator": "amm_lightning.io.glb_writer"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [mesh],
    }
    if targets:
        primitive["targets"] = targets
        mesh["weights"] = [0.0] * len(targets)
        mesh["extras"] = {"targetNames": [f"frame_{t:04d}" for t in range(1, num_frames)]}
        times = (np.arange(num_frames) / float(fps)).astype(np.float32)
        weights = np.zeros((num_frames, len(targets)), np.float32)
        weights[np.arange(1, num_frames), np.arange(len(targets))] = 1.0  # key 0: all zero
        time_acc = b.add(times, "SCALAR", min_max=True)  # sampler input needs min/max
        weight_acc = b.add(weights.reshape(-1), "SCALAR")
        doc["animations"] = [{
            "name": name,
            "samplers": [{"input": time_acc, "output": weight_acc, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
            "extras": {"fps": float(fps), "frames": int(num_frames)},
        }]
    return pack_glb(doc, b)


def pack_glb(doc: dict, b: BinChunk) -> bytes:
    """GLB container bytes of a document whose single buffer is b (views/accessors set)."""
    pad = (-len(b.data)) % 4
    b.data.extend(b"\0" * pad)
    doc["buffers"] = [{"byteLength": len(b.data)}]
    doc["bufferViews"] = b.views
    doc["accessors"] = b.accessors

    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)  # the JSON chunk is padded with spaces
    total = 12 + 8 + len(js) + 8 + len(b.data)
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, total),
                     struct.pack("<II", len(js), CHUNK_JSON), js,
                     struct.pack("<II", len(b.data), CHUNK_BIN), bytes(b.data)])


def unpack_glb(data: bytes) -> tuple[dict, BinChunk]:
    """(document, BIN chunk as a BinChunk holding the file's views and accessors) of GLB bytes
    with one buffer (as written here or by trimesh). The framing is the reader's (parse_glb,
    a ValueError for anything malformed)."""
    doc, bin_chunk = parse_glb(data)
    b = BinChunk()
    b.data = bytearray(bin_chunk or b"")
    if len(doc.get("buffers", [])) > 1 or any("uri" in buf for buf in doc.get("buffers", [])):
        raise ValueError("GLB with external or several buffers is not supported here")
    b.views = doc.get("bufferViews", [])
    b.accessors = doc.get("accessors", [])
    return doc, b


def write_animated_glb(path, vertices, faces, fps: float = 30.0, name: str = "animation",
                       normals: bool = True, morph_normals: bool = False,
                       center=None, scale=None) -> Path:
    """Write a (T, N, 3) vertex animation with faces (M, 3) as an animated .glb.

    normals: frame-0 vertex normals as the mesh NORMAL; morph_normals: also per-frame
    NORMAL deltas (off by default: they double the file size). center / scale: write
    v * scale + center, i.e. map shard (unit-cube) coordinates back to the original.
    Rows of faces containing -1 (batch padding) are dropped. Returns the path.
    """
    data = build_glb(vertices, faces, fps=fps, name=name, normals=normals,
                     morph_normals=morph_normals, center=center, scale=scale)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)  # a reader never sees half a file
    return path
