"""An independent, deliberately simple evaluation of a glTF pose at a keyframe instant
(first or last key of every channel), for checking data_prep.readers.gltf.

It uses pygltflib for the container and scipy for rotations, and no code of the
reader: at the first/last key every sampler just returns its first/last output.
"""

from __future__ import annotations

import functools

import numpy as np
import pygltflib
from scipy.spatial.transform import Rotation

DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


@functools.lru_cache(maxsize=16)
def load(path):
    g = pygltflib.GLTF2().load(str(path))
    blobs = []
    for i, b in enumerate(g.buffers):
        if b.uri is None:
            blobs.append(g.binary_blob())
        elif b.uri.startswith("data:"):
            import base64
            blobs.append(base64.b64decode(b.uri.split(",", 1)[1]))
        else:
            from pathlib import Path
            blobs.append((Path(path).parent / b.uri).read_bytes())
    return g, blobs


def accessor(g, blobs, index, normalized=True):
    a = g.accessors[index]
    bv = g.bufferViews[a.bufferView]
    dt = np.dtype(DTYPES[a.componentType])
    n = SIZES[a.type]
    stride = bv.byteStride or dt.itemsize * n
    start = (bv.byteOffset or 0) + (a.byteOffset or 0)
    raw = blobs[bv.buffer]
    if stride == dt.itemsize * n:
        rows = np.frombuffer(raw, dt, n * a.count, start)
    else:
        rows = [np.frombuffer(raw, dt, n, start + k * stride) for k in range(a.count)]
    out = np.array(rows, dtype=np.float64 if dt.kind == "f" else np.int64).reshape(a.count, n)
    if a.normalized and normalized and dt.kind != "f":
        out = out / np.iinfo(dt).max
    return out


def local_matrix(node, trs_override):
    if node.matrix is not None and not trs_override:
        return np.array(node.matrix, float).reshape(4, 4, order="F")
    t = trs_override.get("translation", node.translation or [0, 0, 0])
    r = trs_override.get("rotation", node.rotation or [0, 0, 0, 1])
    s = trs_override.get("scale", node.scale or [1, 1, 1])
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(r).as_matrix() @ np.diag(s)
    m[:3, 3] = t
    return m


def pose(path, clip_index: int, which: str):
    """World-space vertices (N,3) of all scene meshes at the first ('first') or last
    ('last') keyframe of animation clip_index, in scene depth-first node order."""
    g, blobs = load(path)
    anim = g.animations[clip_index]
    override: dict[int, dict] = {}
    weights: dict[int, np.ndarray] = {}
    for ch in anim.channels:
        s = anim.samplers[ch.sampler]
        out = accessor(g, blobs, s.output)
        n_keys = g.accessors[s.input].count
        if ch.target.path == "weights":
            out = out.reshape(n_keys, -1)
        value = out[0] if which == "first" else out[-1]
        if ch.target.path == "weights":
            weights[ch.target.node] = value
        else:
            override.setdefault(ch.target.node, {})[ch.target.path] = list(value)
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}
    world = {}

    def world_of(i):
        if i not in world:
            m = local_matrix(g.nodes[i], override.get(i, {}))
            world[i] = world_of(parent[i]) @ m if i in parent else m
        return world[i]

    order = []

    def visit(i):
        order.append(i)
        for c in g.nodes[i].children or []:
            visit(c)

    for r in g.scenes[g.scene or 0].nodes:
        visit(r)
    parts = []
    for i in order:
        node = g.nodes[i]
        if node.mesh is None:
            continue
        for prim in g.meshes[node.mesh].primitives:
            p = accessor(g, blobs, prim.attributes.POSITION)
            if prim.targets:
                w = weights.get(i, np.asarray(getattr(node, "weights", None) or g.meshes[node.mesh].weights
                                              or [0] * len(prim.targets), float))
                for k, target in enumerate(prim.targets):
                    p = p + w[k] * accessor(g, blobs, target["POSITION"])
            if node.skin is not None:
                skin = g.skins[node.skin]
                ibm = accessor(g, blobs, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
                joint_mats = np.stack([world_of(j) for j in skin.joints]) @ ibm
                joints = accessor(g, blobs, prim.attributes.JOINTS_0, normalized=False).astype(int)
                wts = accessor(g, blobs, prim.attributes.WEIGHTS_0)
                wts = wts / wts.sum(1, keepdims=True)
                ph = np.concatenate([p, np.ones((len(p), 1))], 1)
                skinned = np.zeros_like(p)
                for v in range(len(p)):
                    m = sum(wts[v, k] * joint_mats[joints[v, k]] for k in range(4))
                    skinned[v] = (m @ ph[v])[:3]
                p = skinned
            else:
                m = world_of(i)
                p = p @ m[:3, :3].T + m[:3, 3]
            parts.append(p)
    return np.concatenate(parts)


def clip_time_range(path, clip_index: int) -> tuple[float, float]:
    g, _ = load(path)
    anim = g.animations[clip_index]
    lo = min(g.accessors[anim.samplers[c.sampler].input].min[0] for c in anim.channels)
    hi = max(g.accessors[anim.samplers[c.sampler].input].max[0] for c in anim.channels)
    return float(lo), float(hi)
