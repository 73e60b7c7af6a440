"""glTF 2.0 animation evaluation (the specification's rules): samplers (LINEAR with slerp for
rotations, STEP, CUBICSPLINE), the node TRS / matrix hierarchy over time, and each mesh
primitive's morph targets and linear blend skinning, baked to world-space positions."""

from __future__ import annotations

import math

import numpy as np

from data_prep.readers.gltf_container import MODE_TRIANGLE_FAN, MODE_TRIANGLE_STRIP, MODE_TRIANGLES, GltfFile
from data_prep.types import ReadError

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

class Scene:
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


class Primitive:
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
