"""Animated GLB of a sampled animation that keeps the input file's look.

The input's parts (world space, as load_static_mesh put them together) are written by
trimesh's glTF exporter, which carries materials, UVs, textures and vertex colours.
The motion is then added to every primitive the way glTF does vertex animation:

- one morph target per frame t = 0..T-1 holding POSITION deltas (frame t - input) and,
  with morph_normals, NORMAL deltas (normals of frame t - normals of the input, both
  area-weighted on the part's own triangles, so split normals at seams stay split and
  shading follows the motion);
- the base POSITION is the input mesh itself, so a viewer that ignores animations shows
  the untouched input;
- one animation drives the `weights` of every mesh node with a sampler whose key k
  (time k / fps) is the one-hot weight of frame k, plus a last key at T / fps holding
  frame T-1, so the clip lasts exactly frames / fps. STEP shows each frame for 1/fps;
  LINEAR blends neighbouring frames (linear vertex interpolation).

Original vertices that welding merged get the motion of their welded vertex
(StaticMesh.raw_frames). A part without a material (an OBJ/PLY/STL without one) gets a
plain grey PBR material. three.js (GLTFLoader) and Blender's importer play morph-weight
animations; extras.targetNames names the frames for both.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh
from trimesh.exchange.gltf import export_glb

from amm_lightning.geometry import vertex_normals_np
from amm_lightning.io.glb_writer import ARRAY_BUFFER, pack_glb, unpack_glb
from amm_lightning.io.mesh_input import StaticMesh

INTERPOLATIONS = ("STEP", "LINEAR")
PLAIN_MATERIAL = {"name": "plain", "doubleSided": True,
                  "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.8, 0.8, 1.0],
                                           "metallicFactor": 0.0, "roughnessFactor": 0.8}}


def _part_name(i: int) -> str:
    return f"part_{i:04d}"


def _export_parts(mesh: StaticMesh) -> bytes:
    """Static GLB of the parts (identity node transforms: they are in world space)."""
    scene = trimesh.Scene()
    for i, part in enumerate(mesh.parts):
        g = part.copy()
        g.vertex_normals  # noqa: B018 -- computed now so the exporter writes NORMAL
        scene.add_geometry(g, geom_name=_part_name(i), node_name=_part_name(i))
    return export_glb(scene, include_normals=True)


def build_animated_scene_glb(mesh: StaticMesh, frames, fps: float = 30.0,
                             interpolation: str = "LINEAR", morph_normals: bool = True,
                             name: str = "animation") -> bytes:
    """The .glb bytes; frames (T, N, 3) welded vertices in the input's own coordinates."""
    v = np.asarray(frames, np.float64)
    if v.ndim != 3 or v.shape[1:] != mesh.vertices.shape:
        raise ValueError(f"frames must be (T, {len(mesh.vertices)}, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("frames contain NaN/Inf")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    interpolation = interpolation.upper()
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    T = v.shape[0]
    raw = mesh.raw_frames(v)  # (T, R, 3)
    rest = mesh.raw_vertices  # (R, 3)
    offsets = mesh.part_offsets

    doc, b = unpack_glb(_export_parts(mesh))
    by_name = {m.get("name"): k for k, m in enumerate(doc.get("meshes", []))}
    materials = doc.setdefault("materials", [])
    plain = None
    for i, part in enumerate(mesh.parts):
        if _part_name(i) not in by_name:
            raise ValueError(f"exporter dropped part {i}")
        gl_mesh = doc["meshes"][by_name[_part_name(i)]]
        (prim,) = gl_mesh["primitives"]
        lo, hi = offsets[i], offsets[i + 1]
        count = b.accessors[prim["attributes"]["POSITION"]]["count"]
        if count != hi - lo:  # the exporter must keep the vertex order and count
            raise ValueError(f"part {i}: exporter wrote {count} vertices, expected {hi - lo}")
        if "material" not in prim:
            if plain is None:
                materials.append(dict(PLAIN_MATERIAL))
                plain = len(materials) - 1
            prim["material"] = plain
        faces = np.asarray(part.faces, np.int64)
        n0 = vertex_normals_np(rest[lo:hi], faces) if morph_normals else None
        targets = []
        for t in range(T):
            target = {"POSITION": b.add((raw[t, lo:hi] - rest[lo:hi]).astype(np.float32),
                                        "VEC3", ARRAY_BUFFER, min_max=True)}
            if morph_normals:
                dn = vertex_normals_np(raw[t, lo:hi], faces) - n0
                target["NORMAL"] = b.add(dn.astype(np.float32), "VEC3", ARRAY_BUFFER)
            targets.append(target)
        prim["targets"] = targets
        gl_mesh["weights"] = [0.0] * T
        extras = gl_mesh.get("extras") if isinstance(gl_mesh.get("extras"), dict) else {}
        extras["targetNames"] = [f"frame_{t:04d}" for t in range(T)]
        gl_mesh["extras"] = extras
    if not materials:
        doc.pop("materials")

    # key k = one-hot frame k at k / fps; the closing key T / fps holds the last frame
    times = (np.arange(T + 1) / float(fps)).astype(np.float32)  # (T+1,)
    weights = np.zeros((T + 1, T), np.float32)
    weights[np.arange(T), np.arange(T)] = 1.0
    weights[T, T - 1] = 1.0
    time_acc = b.add(times, "SCALAR", min_max=True)
    weight_acc = b.add(weights.reshape(-1), "SCALAR")
    channels = [{"sampler": 0, "target": {"node": k, "path": "weights"}}
                for k, node in enumerate(doc.get("nodes", [])) if "mesh" in node]
    doc["animations"] = [{
        "name": name,
        "samplers": [{"input": time_acc, "output": weight_acc, "interpolation": interpolation}],
        "channels": channels,
        "extras": {"fps": float(fps), "frames": int(T)},
    }]
    doc.setdefault("asset", {})["generator"] = "amm_lightning.io.animated_glb (trimesh materials)"
    return pack_glb(doc, b)


def write_animated_scene_glb(path, mesh: StaticMesh, frames, fps: float = 30.0,
                             interpolation: str = "LINEAR", morph_normals: bool = True,
                             name: str = "animation") -> Path:
    """Write build_animated_scene_glb to path (atomically); returns the path."""
    data = build_animated_scene_glb(mesh, frames, fps=fps, interpolation=interpolation,
                                    morph_normals=morph_normals, name=name)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path
