"""glTF 2.0 reader (.gltf with embedded or external buffers, .glb).

Every animation clip is evaluated over time at a fixed frame rate and baked into
per-frame world-space vertex positions of all meshes of the scene merged into one.
The container (JSON + buffers, accessors) is parsed in gltf_container.py; the animation
evaluation (samplers, node hierarchy, morph targets, skinning) is gltf_scene.py.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from data_prep.readers.gltf_container import MODE_TRIANGLE_FAN, MODE_TRIANGLE_STRIP, MODE_TRIANGLES, GltfFile
from data_prep.readers.gltf_scene import Primitive, Scene, sample_sampler
from data_prep.types import AnimatedMesh, ReadError

# Above this many glTF vertices (before welding) the file is refused before any
# per-frame arrays are allocated.
DEFAULT_MAX_RAW_VERTICES = 400_000


# --------------------------------------------------------------------------- reader

def _licence(doc: dict) -> str:
    asset = doc.get("asset", {})
    parts = []
    if asset.get("copyright"):
        parts.append(str(asset["copyright"]))
    extras = asset.get("extras")
    if isinstance(extras, dict):
        for key in ("license", "licence", "author", "title", "source"):
            if extras.get(key):
                parts.append(f"{key}: {extras[key]}")
    return "; ".join(parts)


def _clip_names(animations: list[dict]) -> list[str]:
    if len(animations) == 1 and not animations[0].get("name"):
        return [""]
    names, used = [], set()
    for i, a in enumerate(animations):
        name = str(a.get("name") or f"animation_{i}")
        base, k = name, 1
        while name in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name)
        names.append(name)
    return names


def clip_frame_times(t0: float, t1: float, fps: float, max_frames: int | None = None) -> np.ndarray:
    """t0, t0 + 1/fps, ... up to and including t1 (the last sample is clamped to t1)."""
    # a thousandth of a frame of slack: float32 key times (1.8333334 s) must not add a frame
    n = int(math.ceil((t1 - t0) * fps - 1e-3)) + 1 if t1 > t0 else 1
    if max_frames:
        n = min(n, int(max_frames))
    return np.minimum(t0 + np.arange(n) / fps, t1)


def read_gltf(path: str | Path, fps: float = 30.0, max_frames: int | None = None,
              clips: list[str] | None = None,
              max_raw_vertices: int = DEFAULT_MAX_RAW_VERTICES,
              times: np.ndarray | None = None) -> list[AnimatedMesh]:
    """All animation clips of a glTF file as AnimatedMesh (one per clip).

    A file without animations gives one single-frame mesh (T == 1) in its rest pose.
    `max_frames` stops evaluating a clip after that many frames; `clips` keeps only
    the named clips; `times` (seconds) overrides the frame times (for tests).
    """
    gltf = GltfFile(path)
    doc = gltf.doc
    scene = Scene(gltf)
    prims = _scene_primitives(gltf, scene, max_raw_vertices)
    faces, offset = [], 0
    for prim in prims:
        faces.append(prim.faces + offset)
        offset += len(prim.positions)
    faces_all = np.concatenate(faces).astype(np.int64)
    licence = _licence(doc)
    raw_vertices = offset
    # bound the memory of one skinning block to ~256 MB
    frame_block = max(1, int(256e6 // max(1, raw_vertices * 12 * 8)))

    animations = doc.get("animations", [])
    results = []
    if not animations:
        verts = _evaluate(scene, prims, 1, {}, {}, frame_block)
        return [AnimatedMesh(verts, faces_all, float(fps), "", str(path), licence,
                             extra={"raw_vertices": raw_vertices, "duration": 0.0})]
    names = _clip_names(animations)
    for anim, name in zip(animations, names):
        if clips is not None and name not in clips:
            continue
        channels = _clip_channels(gltf, anim, name)
        if not channels:
            continue
        t0 = min(ch[2][0] for ch in channels)
        t1 = max(ch[2][-1] for ch in channels)
        frame_t = clip_frame_times(t0, t1, fps, max_frames) if times is None else np.asarray(times, np.float64)
        overrides, weight_overrides = _sample_channels(channels, frame_t)
        verts = _evaluate(scene, prims, len(frame_t), overrides, weight_overrides, frame_block)
        results.append(AnimatedMesh(verts, faces_all, float(fps), name, str(path), licence,
                                    extra={"raw_vertices": raw_vertices,
                                           "duration": float(t1 - t0), "t0": float(t0)}))
    if not results:
        raise ReadError("animations present but none targets a node transform or weights")
    return results


def _scene_primitives(gltf: GltfFile, scene: Scene, max_raw_vertices: int) -> list[Primitive]:
    """The triangle primitives of the scene's mesh nodes, in scene order."""
    meshes = gltf.doc.get("meshes", [])
    prims: list[Primitive] = []
    for i in scene.order:
        node = scene.nodes[i]
        if "mesh" not in node:
            continue
        m = int(node["mesh"])
        if not 0 <= m < len(meshes):
            raise ReadError(f"node {i} refers to mesh {m} that does not exist")
        for p, prim in enumerate(meshes[m].get("primitives", [])):
            mode = int(prim.get("mode", MODE_TRIANGLES))
            if mode not in (MODE_TRIANGLES, MODE_TRIANGLE_STRIP, MODE_TRIANGLE_FAN):
                continue  # points and lines carry no surface
            if "POSITION" not in prim.get("attributes", {}):
                continue
            prims.append(Primitive(gltf, i, node, meshes[m], prim, f"mesh {m} primitive {p}"))
            if sum(len(q.positions) for q in prims) > max_raw_vertices:
                raise ReadError(f"too many vertices before welding (> {max_raw_vertices})")
    if not prims:
        raise ReadError("no triangle mesh in the scene")
    return prims


def _clip_channels(gltf: GltfFile, anim: dict, name: str) -> list[tuple]:
    """(node, path, key times, values, interpolation) of each channel of a clip that moves
    geometry (node TRS or morph weights)."""
    channels = []
    for c, ch in enumerate(anim.get("channels", [])):
        target = ch.get("target", {})
        node, path_ = target.get("node"), target.get("path")
        if node is None or path_ not in ("translation", "rotation", "scale", "weights"):
            continue  # e.g. KHR_animation_pointer targets: not geometry we bake
        samplers = anim.get("samplers", [])
        s = ch.get("sampler", -1)
        if not 0 <= s < len(samplers):
            raise ReadError(f"clip {name!r} channel {c}: sampler {s} does not exist")
        sampler = samplers[s]
        t_in = gltf.accessor(sampler["input"])[:, 0].astype(np.float64)
        values = gltf.accessor(sampler["output"])
        if len(t_in) == 0:
            continue
        if np.any(np.diff(t_in) < 0):
            raise ReadError(f"clip {name!r} channel {c}: keyframe times decrease")
        channels.append((int(node), path_, t_in, values, sampler.get("interpolation", "LINEAR")))
    return channels


def _sample_channels(channels: list[tuple], frame_t: np.ndarray):
    """Each channel at the frame times -> ({node: {path: (T, k)}}, {node: (T, targets)})."""
    overrides: dict[int, dict[str, np.ndarray]] = {}
    weight_overrides: dict[int, np.ndarray] = {}
    for node, path_, t_in, values, interp in channels:
        if path_ == "weights":
            k = len(values) // (len(t_in) * (3 if interp == "CUBICSPLINE" else 1))
            values = values.reshape(-1, max(k, 1))
            weight_overrides[node] = sample_sampler(t_in, values, interp, frame_t, False)
        else:
            overrides.setdefault(node, {})[path_] = sample_sampler(
                t_in, values, interp, frame_t, path_ == "rotation")
    return overrides, weight_overrides


def _evaluate(scene, prims, num_frames, overrides, weight_overrides, frame_block) -> np.ndarray:
    globals_ = scene.global_matrices(num_frames, overrides)
    parts = []
    for prim in prims:
        w = weight_overrides.get(prim.node)
        if w is not None and prim.targets is not None and w.shape[1] != prim.targets.shape[0]:
            raise ReadError(f"node {prim.node}: animated weights count {w.shape[1]} != "
                            f"{prim.targets.shape[0]} morph targets")
        parts.append(prim.evaluate(globals_, w, frame_block))
    return np.concatenate(parts, axis=1)
