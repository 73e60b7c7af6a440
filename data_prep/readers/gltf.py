"""glTF 2.0 reader (.gltf with embedded or external buffers, .glb).

Every animation clip is evaluated over time at a fixed frame rate and baked into
per-frame world-space vertex positions of all meshes of the scene merged into one.
The container is parsed here (JSON + buffers, with bounds checks so a truncated or
lying file gives a clear error); the animation evaluation follows the glTF 2.0
specification: node TRS / matrix hierarchy, LINEAR (slerp for rotations), STEP and
CUBICSPLINE samplers, morph targets and linear blend skinning.
"""

from __future__ import annotations

import base64
import json
import math
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from data_prep.types import AnimatedMesh, ReadError

GLB_MAGIC = 0x46546C67  # b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
NUM_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}

MODE_TRIANGLES, MODE_TRIANGLE_STRIP, MODE_TRIANGLE_FAN = 4, 5, 6
UNSUPPORTED_EXTENSIONS = ("KHR_draco_mesh_compression", "EXT_meshopt_compression",
                          "KHR_meshopt_compression")

# Above this many glTF vertices (before welding) the file is refused before any
# per-frame arrays are allocated.
DEFAULT_MAX_RAW_VERTICES = 400_000


# --------------------------------------------------------------------------- container

class GltfFile:
    """Parsed JSON document plus its binary buffers, with accessor decoding."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except OSError as e:
            raise ReadError(f"cannot read file: {e}") from e
        if data[:4] == b"glTF":
            self.doc, bin_chunk = _parse_glb(data)
        else:
            try:
                self.doc = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ReadError(f"not a glTF file: JSON does not parse ({e})") from e
            bin_chunk = None
        if not isinstance(self.doc, dict) or "asset" not in self.doc:
            raise ReadError("not a glTF file: no 'asset' object")
        version = str(self.doc["asset"].get("version", ""))
        if not version.startswith("2"):
            raise ReadError(f"unsupported glTF version {version!r} (need 2.x)")
        required = set(self.doc.get("extensionsRequired", []))
        bad = sorted(required.intersection(UNSUPPORTED_EXTENSIONS))
        if bad:
            raise ReadError(f"unsupported required extension(s): {', '.join(bad)}")
        self.buffers = [self._load_buffer(i, b, bin_chunk)
                        for i, b in enumerate(self.doc.get("buffers", []))]
        self._accessor_cache: dict[tuple[int, bool], np.ndarray] = {}

    def _load_buffer(self, index: int, buf: dict, bin_chunk: bytes | None) -> bytes:
        length = int(buf.get("byteLength", 0))
        uri = buf.get("uri")
        if uri is None:
            if bin_chunk is None:
                raise ReadError(f"buffer {index} has no uri and the file has no BIN chunk")
            data = bin_chunk
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=False)
            except (IndexError, ValueError) as e:
                raise ReadError(f"buffer {index}: bad data URI ({e})") from e
        else:
            file = self.path.parent / unquote(uri)
            try:
                data = file.read_bytes()
            except OSError as e:
                raise ReadError(f"buffer {index}: cannot read external file {uri!r} ({e})") from e
        if len(data) < length:
            raise ReadError(f"buffer {index} is truncated: byteLength {length}, "
                            f"only {len(data)} bytes present")
        return data

    def accessor(self, index: int, normalize: bool = True) -> np.ndarray:
        """Accessor `index` as an array (count, components); float64 for float or
        normalised data, int64 for integer data."""
        key = (int(index), normalize)
        if key not in self._accessor_cache:
            self._accessor_cache[key] = self._read_accessor(int(index), normalize)
        return self._accessor_cache[key]

    def _read_accessor(self, index: int, normalize: bool) -> np.ndarray:
        accessors = self.doc.get("accessors", [])
        if not 0 <= index < len(accessors):
            raise ReadError(f"accessor {index} does not exist")
        acc = accessors[index]
        dtype = COMPONENT_DTYPES.get(acc.get("componentType"))
        ncomp = NUM_COMPONENTS.get(acc.get("type"))
        if dtype is None or ncomp is None:
            raise ReadError(f"accessor {index}: bad componentType/type "
                            f"{acc.get('componentType')}/{acc.get('type')}")
        count = int(acc.get("count", 0))
        if count < 0:
            raise ReadError(f"accessor {index}: negative count")
        if "bufferView" in acc:
            raw = self._strided(self._buffer_view(acc["bufferView"]), int(acc.get("byteOffset", 0)),
                                count, ncomp, dtype, f"accessor {index}")
            out = raw.copy()
        else:  # no buffer view: all zeros (usually with a sparse substitution)
            out = np.zeros((count, ncomp), dtype)
        sparse = acc.get("sparse")
        if sparse:
            n = int(sparse.get("count", 0))
            idx_info, val_info = sparse["indices"], sparse["values"]
            idx_dtype = COMPONENT_DTYPES.get(idx_info.get("componentType"))
            if idx_dtype is None:
                raise ReadError(f"accessor {index}: bad sparse index type")
            idx = self._strided(self._buffer_view(idx_info["bufferView"]),
                                int(idx_info.get("byteOffset", 0)), n, 1, idx_dtype,
                                f"accessor {index} sparse indices")[:, 0].astype(np.int64)
            vals = self._strided(self._buffer_view(val_info["bufferView"]),
                                 int(val_info.get("byteOffset", 0)), n, ncomp, dtype,
                                 f"accessor {index} sparse values")
            if n and (idx.min() < 0 or idx.max() >= count):
                raise ReadError(f"accessor {index}: sparse index out of range")
            out[idx] = vals
        if dtype.kind == "f":
            return out.astype(np.float64)
        if normalize and acc.get("normalized", False):
            # glTF normalised integers: unsigned c / max, signed max(c / max, -1)
            info = np.iinfo(dtype)
            scaled = out.astype(np.float64) / info.max
            return np.maximum(scaled, -1.0) if info.min < 0 else scaled
        return out.astype(np.int64)

    def _buffer_view(self, index: int) -> tuple[bytes, int, int, int | None]:
        views = self.doc.get("bufferViews", [])
        if not 0 <= int(index) < len(views):
            raise ReadError(f"bufferView {index} does not exist")
        view = views[int(index)]
        b = int(view.get("buffer", -1))
        if not 0 <= b < len(self.buffers):
            raise ReadError(f"bufferView {index}: buffer {b} does not exist")
        offset, length = int(view.get("byteOffset", 0)), int(view.get("byteLength", 0))
        if offset < 0 or length < 0 or offset + length > len(self.buffers[b]):
            raise ReadError(f"bufferView {index} runs past the end of buffer {b} "
                            f"({offset}+{length} > {len(self.buffers[b])} bytes; truncated file?)")
        return self.buffers[b], offset, length, view.get("byteStride")

    @staticmethod
    def _strided(view, offset, count, ncomp, dtype, what) -> np.ndarray:
        buffer, view_offset, view_length, stride = view
        elem = ncomp * dtype.itemsize
        stride = int(stride) if stride else elem
        if count == 0:
            return np.zeros((0, ncomp), dtype)
        if offset < 0 or offset + stride * (count - 1) + elem > view_length:
            raise ReadError(f"{what} runs past the end of its bufferView (truncated file?)")
        return np.ndarray((count, ncomp), dtype, buffer=buffer, offset=view_offset + offset,
                          strides=(stride, dtype.itemsize))


def _parse_glb(data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 20:
        raise ReadError(f"truncated GLB: {len(data)} bytes, shorter than a GLB header")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise ReadError("not a GLB file (bad magic)")
    if version != 2:
        raise ReadError(f"unsupported GLB container version {version}")
    if length > len(data):
        raise ReadError(f"truncated GLB: header says {length} bytes, file has {len(data)}")
    doc, bin_chunk, pos = None, None, 12
    while pos + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, pos)
        pos += 8
        if pos + chunk_len > length:
            raise ReadError(f"truncated GLB: chunk of {chunk_len} bytes at offset {pos - 8} "
                            f"runs past the end ({length} bytes)")
        chunk = data[pos:pos + chunk_len]
        pos += chunk_len
        if chunk_type == CHUNK_JSON and doc is None:
            try:
                doc = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ReadError(f"GLB JSON chunk does not parse ({e})") from e
        elif chunk_type == CHUNK_BIN and bin_chunk is None:
            bin_chunk = chunk
    if doc is None:
        raise ReadError("GLB has no JSON chunk")
    return doc, bin_chunk


# --------------------------------------------------------------------------- math

def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices."""
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def trs_to_matrix(t: np.ndarray, r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(F,3), (F,4), (F,3) -> (F,4,4) = T * R * S."""
    m = np.zeros(t.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(r) * s[..., None, :]
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc; (F,4), (F,4), (F,)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6  # nearly identical: linear interpolation is exact enough
    safe = np.where(near, 1.0, sin_theta)
    a = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    b = np.where(near, s, np.sin(s * theta) / safe)
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)


def sample_sampler(times: np.ndarray, values: np.ndarray, interpolation: str,
                   t: np.ndarray, is_rotation: bool) -> np.ndarray:
    """Evaluate one animation sampler at times t (F,) -> (F, C).

    times: (K,) keyframe times; values: (K, C) or, for CUBICSPLINE, (3K, C) laid out
    as [in-tangent, value, out-tangent] per key. Outside the key range the first /
    last value holds.
    """
    k = len(times)
    if interpolation == "CUBICSPLINE":
        if len(values) != 3 * k:
            raise ReadError(f"CUBICSPLINE sampler needs 3*{k} outputs, has {len(values)}")
        triples = values.reshape(k, 3, -1)
        in_tan, vals, out_tan = triples[:, 0], triples[:, 1], triples[:, 2]
    else:
        if len(values) != k:
            raise ReadError(f"sampler has {k} input times but {len(values)} outputs")
        vals = values
    if k == 1:
        out = np.repeat(vals[:1], len(t), axis=0)
        return _normalise_rows(out) if is_rotation else out

    tc = np.clip(t, times[0], times[-1])
    if interpolation == "STEP":
        i = np.clip(np.searchsorted(times, tc, side="right") - 1, 0, k - 1)
        return vals[i].copy()

    i = np.clip(np.searchsorted(times, tc, side="right") - 1, 0, k - 2)
    td = times[i + 1] - times[i]
    s = np.where(td > 0, (tc - times[i]) / np.where(td > 0, td, 1.0), 0.0)
    if interpolation == "CUBICSPLINE":
        s2, s3 = s * s, s * s * s
        h00 = 2 * s3 - 3 * s2 + 1
        h10 = s3 - 2 * s2 + s
        h01 = -2 * s3 + 3 * s2
        h11 = s3 - s2
        out = (h00[:, None] * vals[i] + (td * h10)[:, None] * out_tan[i]
               + h01[:, None] * vals[i + 1] + (td * h11)[:, None] * in_tan[i + 1])
        return _normalise_rows(out) if is_rotation else out
    if interpolation not in ("LINEAR", None):
        raise ReadError(f"unknown sampler interpolation {interpolation!r}")
    if is_rotation:
        return slerp(vals[i], vals[i + 1], s)
    return vals[i] + s[:, None] * (vals[i + 1] - vals[i])


def _normalise_rows(q: np.ndarray) -> np.ndarray:
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)


# --------------------------------------------------------------------------- scene

class _Scene:
    """Node hierarchy of the default scene, static local transforms and mesh instances."""

    def __init__(self, gltf: GltfFile):
        doc = gltf.doc
        self.gltf = gltf
        self.nodes = doc.get("nodes", [])
        n = len(self.nodes)
        self.parent = [-1] * n
        for i, node in enumerate(self.nodes):
            for c in node.get("children", []):
                if not 0 <= c < n:
                    raise ReadError(f"node {i} has a child {c} that does not exist")
                if self.parent[c] != -1:
                    raise ReadError(f"node {c} has two parents")
                self.parent[c] = i
        scenes = doc.get("scenes", [])
        if scenes:
            s = int(doc.get("scene", 0))
            if not 0 <= s < len(scenes):
                raise ReadError(f"default scene {s} does not exist")
            roots = scenes[s].get("nodes", [])
        else:
            roots = [i for i in range(n) if self.parent[i] == -1]
        seen: set[int] = set()
        self.order = self._depth_first(roots, seen)
        # world matrices are computed for every node (a joint might sit outside the scene)
        self.all_order = self.order + self._depth_first(
            [i for i in range(n) if self.parent[i] == -1 and i not in seen], seen)
        self.rest_trs = [self._rest_trs(node) for node in self.nodes]

    def _depth_first(self, roots: list[int], seen: set[int]) -> list[int]:
        """Nodes below roots, a parent always before its children; adds them to seen.
        A node met twice (a cycle, or one already walked) or missing is an error."""
        order: list[int] = []
        stack = list(reversed(roots))
        while stack:
            i = stack.pop()
            if not 0 <= i < len(self.nodes):
                raise ReadError(f"scene refers to node {i} that does not exist")
            if i in seen:
                raise ReadError(f"node hierarchy has a cycle at node {i}")
            seen.add(i)
            order.append(i)
            stack.extend(reversed(self.nodes[i].get("children", [])))
        return order

    @staticmethod
    def _rest_trs(node: dict):
        if "matrix" in node:
            m = np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # column-major
            return m
        t = np.asarray(node.get("translation", [0, 0, 0]), np.float64)
        r = np.asarray(node.get("rotation", [0, 0, 0, 1]), np.float64)
        s = np.asarray(node.get("scale", [1, 1, 1]), np.float64)
        return (t, r, s)

    def global_matrices(self, num_frames: int, overrides: dict) -> dict[int, np.ndarray]:
        """World matrices (F,4,4) of every scene node; overrides[node][path] = (F,C)."""
        out: dict[int, np.ndarray] = {}
        for i in self.all_order:
            rest = self.rest_trs[i]
            ov = overrides.get(i, {})
            if isinstance(rest, np.ndarray) and not ov:
                local = np.broadcast_to(rest, (num_frames, 4, 4))
            else:
                if isinstance(rest, np.ndarray):  # animated node with a matrix: decompose
                    rest = _decompose(rest)
                t, r, s = (np.broadcast_to(ov.get(p, v), (num_frames, len(v)))
                           for p, v in zip(("translation", "rotation", "scale"), rest))
                local = trs_to_matrix(t, r, s)
            p = self.parent[i]
            out[i] = local if p == -1 else np.matmul(out[p], local)
        return out


def _decompose(m: np.ndarray):
    t = m[:3, 3].copy()
    s = np.linalg.norm(m[:3, :3], axis=0)
    rot = m[:3, :3] / np.where(s > 0, s, 1.0)
    if np.linalg.det(rot) < 0:
        s[0], rot[:, 0] = -s[0], -rot[:, 0]
    # rotation matrix -> quaternion (x, y, z, w)
    w = math.sqrt(max(0.0, 1 + rot[0, 0] + rot[1, 1] + rot[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + rot[0, 0] - rot[1, 1] - rot[2, 2])) / 2, rot[2, 1] - rot[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - rot[0, 0] + rot[1, 1] - rot[2, 2])) / 2, rot[0, 2] - rot[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - rot[0, 0] - rot[1, 1] + rot[2, 2])) / 2, rot[1, 0] - rot[0, 1])
    return t, np.array([x, y, z, w]), s


def _triangles(mode: int, idx: np.ndarray) -> np.ndarray:
    if mode == MODE_TRIANGLES:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == MODE_TRIANGLE_STRIP:
        n = len(idx) - 2
        if n <= 0:
            return np.zeros((0, 3), np.int64)
        i = np.arange(n)
        even = (i % 2) == 0
        a, b, c = idx[i], idx[i + 1], idx[i + 2]
        return np.stack([a, np.where(even, b, c), np.where(even, c, b)], axis=1)
    if mode == MODE_TRIANGLE_FAN:
        n = len(idx) - 2
        if n <= 0:
            return np.zeros((0, 3), np.int64)
        i = np.arange(n)
        return np.stack([np.full(n, idx[0]), idx[i + 1], idx[i + 2]], axis=1)
    raise ValueError(mode)


class _Primitive:
    """Static data of one triangle primitive of one mesh instance."""

    def __init__(self, gltf: GltfFile, node_index: int, node: dict, mesh: dict, prim: dict,
                 where: str):
        attrs = prim.get("attributes", {})
        self.node = node_index
        self.positions = gltf.accessor(attrs["POSITION"]).astype(np.float64)
        if self.positions.shape[1] != 3:
            raise ReadError(f"{where}: POSITION is not VEC3")
        n = len(self.positions)
        if "indices" in prim:
            idx = gltf.accessor(prim["indices"])[:, 0].astype(np.int64)
        else:  # non-indexed geometry: consecutive vertices
            idx = np.arange(n, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ReadError(f"{where}: index out of range [0, {n})")
        self.faces = _triangles(int(prim.get("mode", MODE_TRIANGLES)), idx)
        targets = prim.get("targets", [])
        self.targets = (np.stack([gltf.accessor(t["POSITION"]) if "POSITION" in t
                                  else np.zeros((n, 3)) for t in targets])
                        if targets else None)
        if self.targets is not None and self.targets.shape[1] != n:
            raise ReadError(f"{where}: morph target size differs from POSITION")
        k = len(targets)
        default = node.get("weights", mesh.get("weights", [0.0] * k))
        self.default_weights = np.zeros(k)
        self.default_weights[: min(k, len(default))] = np.asarray(default, np.float64)[:k]
        self.skin = node.get("skin")
        if self.skin is not None:
            self._load_skin(gltf, attrs, n, where)

    def _load_skin(self, gltf: GltfFile, attrs: dict, n: int, where: str):
        skins = gltf.doc.get("skins", [])
        if not 0 <= self.skin < len(skins):
            raise ReadError(f"{where}: skin {self.skin} does not exist")
        skin = skins[self.skin]
        self.joint_nodes = np.asarray(skin.get("joints", []), np.int64)
        nj = len(self.joint_nodes)
        if "inverseBindMatrices" in skin:
            ibm = gltf.accessor(skin["inverseBindMatrices"])
            if ibm.shape != (nj, 16):
                raise ReadError(f"{where}: inverseBindMatrices must be {nj} MAT4")
            self.inverse_bind = ibm.reshape(nj, 4, 4).transpose(0, 2, 1)  # column-major
        else:
            self.inverse_bind = np.broadcast_to(np.eye(4), (nj, 4, 4))
        joints, weights = [], []
        for set_i in range(8):
            j, w = attrs.get(f"JOINTS_{set_i}"), attrs.get(f"WEIGHTS_{set_i}")
            if j is None or w is None:
                break
            joints.append(gltf.accessor(j, normalize=False).astype(np.int64))
            weights.append(gltf.accessor(w).astype(np.float64))
        if not joints:
            raise ReadError(f"{where}: skinned primitive has no JOINTS_0/WEIGHTS_0")
        self.joints = np.concatenate(joints, axis=1)
        self.weights = np.concatenate(weights, axis=1)
        if self.joints.shape != self.weights.shape or len(self.joints) != n:
            raise ReadError(f"{where}: JOINTS/WEIGHTS sizes do not match")
        if self.joints.min() < 0 or self.joints.max() >= nj:
            raise ReadError(f"{where}: joint index out of range [0, {nj})")
        if not np.isin(self.joint_nodes, np.arange(len(gltf.doc.get("nodes", [])))).all():
            raise ReadError(f"{where}: skin joint node does not exist")
        self.weights = np.where(self.weights > 0, self.weights, 0.0)
        total = self.weights.sum(axis=1, keepdims=True)
        # weights are renormalised; vertices without weight follow the mesh node
        self.unweighted = total[:, 0] <= 0
        self.weights = self.weights / np.where(total > 0, total, 1.0)

    def evaluate(self, globals_: dict[int, np.ndarray], weights: np.ndarray | None,
                 frame_block: int) -> np.ndarray:
        """World positions (F, n, 3) for every frame."""
        f = next(iter(globals_.values())).shape[0]
        n = len(self.positions)
        if self.targets is not None:
            w = self.default_weights[None].repeat(f, 0) if weights is None else weights
            local = self.positions[None] + np.einsum("fk,knc->fnc", w, self.targets)
        else:
            local = np.broadcast_to(self.positions, (f, n, 3))
        out = np.empty((f, n, 3), np.float32)
        if self.skin is None:
            g = globals_[self.node]
            out[:] = np.einsum("fij,fnj->fni", g[:, :3, :3], local) + g[:, None, :3, 3]
            return out
        # joint matrices: world(joint) @ inverseBind; the mesh node's own transform is
        # ignored for skinned meshes (glTF 2.0 spec, "Skins")
        jm = np.stack([globals_[j] for j in self.joint_nodes], axis=1) @ self.inverse_bind
        for a in range(0, f, frame_block):
            b = min(f, a + frame_block)
            blend = np.zeros((b - a, n, 3, 4))
            for k in range(self.joints.shape[1]):
                wk = self.weights[:, k]
                if not wk.any():
                    continue
                blend += wk[None, :, None, None] * jm[a:b][:, self.joints[:, k], :3, :]
            pos = np.einsum("fnij,fnj->fni", blend[..., :3], local[a:b]) + blend[..., 3]
            if self.unweighted.any():
                g = globals_[self.node][a:b]
                rigid = np.einsum("fij,fnj->fni", g[:, :3, :3], local[a:b][:, self.unweighted]) \
                    + g[:, None, :3, 3]
                pos[:, self.unweighted] = rigid
            out[a:b] = pos
        return out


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
    scene = _Scene(gltf)
    meshes = doc.get("meshes", [])
    prims: list[_Primitive] = []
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
            prims.append(_Primitive(gltf, i, node, meshes[m], prim, f"mesh {m} primitive {p}"))
            if sum(len(q.positions) for q in prims) > max_raw_vertices:
                raise ReadError(f"too many vertices before welding (> {max_raw_vertices})")
    if not prims:
        raise ReadError("no triangle mesh in the scene")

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
        if not channels:
            continue
        t0 = min(ch[2][0] for ch in channels)
        t1 = max(ch[2][-1] for ch in channels)
        frame_t = clip_frame_times(t0, t1, fps, max_frames) if times is None else np.asarray(times, np.float64)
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
        verts = _evaluate(scene, prims, len(frame_t), overrides, weight_overrides, frame_block)
        results.append(AnimatedMesh(verts, faces_all, float(fps), name, str(path), licence,
                                    extra={"raw_vertices": raw_vertices,
                                           "duration": float(t1 - t0), "t0": float(t0)}))
    if not results:
        raise ReadError("animations present but none targets a node transform or weights")
    return results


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
