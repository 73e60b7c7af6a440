"""As-rigid-as-possible projection of a decoded animation (Sorkine & Alexa 2007, with a data term).

The SGTT's tokens each predict a trajectory of their own; where they disagree slightly (a spin whose
tokens pick slightly different angles) the decoder shows it as torn edges and crumpled faces although
the motion as a whole is right (docs/BENCHMARKS.md, "the torn spin"). This moves every frame to the
nearest locally rigid deformation of the rest mesh:

    E(p) = sum_i deg_i |p_i - q_i|^2 + rigidity * sum_(i,j) |(p_i - p_j) - R_i (r_i - r_j)|^2

q: the decoded positions, r: the rest pose, R_i: one rotation per vertex, (i, j) over the directed
edges of the mesh plus links between separate parts that touch at rest (``rigidity_graph``). It
alternates the best rotations for the current positions (the local step) with one sparse linear
solve for the positions (the global step; the matrix is the same for every frame and iteration, so
it is factorised once). The data term keeps what the motion does at the scale of many edges (a turn,
a hop, a bend); the edge term removes what changes the mesh edge by edge. ``rigidity`` 0 returns the
input (the paper has no such step). A rigid motion of the rest pose is a fixed point for any
rigidity. It also resists a uniform swelling, so a pulse comes out smaller.

The rotations come from Horn's quaternion form: the best R_i is the top eigenvector of a 4 x 4
symmetric matrix built from S_i = sum_j (r_i - r_j)(p_i - p_j)^T, found by repeated squaring (a
batched LAPACK SVD of 3 x 3 matrices is ~10x slower on a CPU at 500K of them).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import cKDTree

DEFAULT_ITERS = 6
# parts closer than this many median edge lengths at rest are linked; not a whole 2: a regular grid has pairs at
# exactly 2 edge lengths, which rounding would link or not depending on the mesh's units and position
LINK_RADIUS = 2.05
LINK_NEIGHBOURS = 32  # at most this many links per vertex: bounded even where many parts overlap
_LINK_CANDIDATES = 64  # nearest vertices searched for them (of any part)
_SQUARINGS = 10  # (N + shift)^(2^10): the top eigenvector's lead over the next raised to the 1024th power
_WARM_SQUARINGS = 4  # after the first iteration the last rotations are a close start
BLOCK_ENTRIES = 1_000_000  # vertices x frames per block: bounds the 4 x 4 matrices' memory (~130 MB each)


def arap_bytes(num_vertices: int, num_frames: int) -> float:
    """Peak working memory of one projection: ~770 B per (vertex, frame) of a block measured
    (dragon.glb, 8,160 x 64), rounded up, plus the sparse system per vertex."""
    return 1000.0 * min(float(num_vertices) * num_frames, BLOCK_ENTRIES) + 2000.0 * num_vertices


def check_rigidity(rigidity) -> float:
    """A finite number >= 0 (bools and strings refused) -> float; ValueError naming the value."""
    try:
        value = float(rigidity)
    except (TypeError, ValueError):
        value = float("nan")
    if isinstance(rigidity, bool) or not (np.isfinite(value) and value >= 0):
        raise ValueError(f"rigidity must be a finite number >= 0 (0: no ARAP projection), got {rigidity!r}")
    return value


def _check_mesh(rest, faces) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(rest, dtype=np.float64)
    f = np.asarray(faces)
    if r.ndim != 2 or r.shape[1] != 3 or len(r) == 0:
        raise ValueError(f"arap: rest must be (N, 3) with N >= 1, got shape {r.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"arap: faces must be (M, 3) integers, got shape {f.shape}, dtype {f.dtype}")
    if len(f) and (f.min() < 0 or f.max() >= len(r)):
        raise ValueError(f"arap: face indices must be in [0, {len(r)}), got [{f.min()}, {f.max()}]")
    if not np.isfinite(r).all():
        raise ValueError("arap: the rest pose must be finite (NaN/Inf found)")
    return r, f.astype(np.int64)


def rigidity_graph(rest: np.ndarray, faces: np.ndarray, link: float = LINK_RADIUS) -> np.ndarray:
    """Undirected edges (E, 2), i < j: the mesh's edges plus, where the mesh has separate parts (an
    arm modelled apart from the body), each vertex's nearest vertices of other parts within ``link``
    median edge lengths at rest (at most LINK_NEIGHBOURS of them), so that touching parts keep together."""
    N = len(rest)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]) if len(faces) else np.zeros((0, 2), int)
    e = np.unique(np.sort(e, axis=1), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    adj = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(N, N))
    parts, label = csgraph.connected_components(adj, directed=False)
    if parts == 1 or link <= 0:
        return e
    lengths = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    h = float(np.median(lengths[lengths > 0])) if (lengths > 0).any() else 0.0
    if h == 0.0:
        return e
    k = min(_LINK_CANDIDATES + 1, N)  # + itself
    _, near = cKDTree(rest).query(rest, k=k, distance_upper_bound=link * h)
    near = near.reshape(N, k)
    other = (near < N) & (label[np.minimum(near, N - 1)] != label[:, None])  # N: none within the radius
    other &= np.cumsum(other, axis=1) <= LINK_NEIGHBOURS  # the nearest few of other parts, per vertex
    cross = np.stack([np.broadcast_to(np.arange(N)[:, None], near.shape)[other], near[other]], 1)
    return np.unique(np.sort(np.concatenate([e, cross]), axis=1), axis=0)


def _horn_rotations(S: np.ndarray, q0: np.ndarray, squarings: int = _SQUARINGS) -> tuple[np.ndarray, np.ndarray]:
    """S (K, 3, 3) = sum e d^T -> the rotations R (K, 3, 3) maximising tr(R S) (R e ~ d) and their
    unit quaternions (K, 4); q0 (K, 4): the last ones, the start of the power step (fewer squarings
    once it is close). Batched 4 x 4 products run in torch: ~2x numpy's speed."""
    S = torch.from_numpy(np.ascontiguousarray(S, dtype=np.float32))  # float32: the top eigenvector to ~1e-6
    Sxx, Sxy, Sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    Syx, Syy, Syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    Szx, Szy, Szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    shift = 3.0 ** 0.5 * torch.linalg.vector_norm(S.reshape(len(S), 9), dim=1) + 1e-30  # >= |every eigenvalue|
    M = torch.stack([  # Horn's matrix + shift: positive semi-definite, the same top eigenvector
        Sxx + Syy + Szz + shift, Syz - Szy, Szx - Sxz, Sxy - Syx,
        Syz - Szy, Sxx - Syy - Szz + shift, Sxy + Syx, Szx + Sxz,
        Szx - Sxz, Sxy + Syx, Syy - Sxx - Szz + shift, Syz + Szy,
        Sxy - Syx, Szx + Sxz, Syz + Szy, Szz - Sxx - Syy + shift], -1).reshape(-1, 4, 4)  # (K, 4, 4)
    M /= shift[:, None, None]  # entries in [-2, 2] whatever the mesh's units: float32 cannot overflow
    for _ in range(squarings):
        M = torch.bmm(M, M)
        M /= M.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-30)[:, None, None]
    q = torch.bmm(M, torch.from_numpy(q0).to(M.dtype)[..., None])[..., 0]
    norm = torch.linalg.vector_norm(q, dim=1)
    weak = norm < 1e-8  # q0 (almost) orthogonal to the top eigenvector: take M's largest column
    if weak.any():
        Mw = M[weak]
        q[weak] = Mw[torch.arange(len(Mw)), :, Mw.diagonal(dim1=1, dim2=2).argmax(1)]
        norm = torch.linalg.vector_norm(q, dim=1)
    w, x, y, z = (q / norm.clamp_min(1e-30)[:, None]).unbind(1)
    R = torch.stack([
        w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1).reshape(-1, 3, 3)
    return R.numpy(), torch.stack([w, x, y, z], 1).numpy()


class _System:
    """What every frame shares: the directed edges, their rest vectors as 3 sparse matrices, and the
    factorised (D + 2 rigidity L) of the global step."""

    def __init__(self, rest: np.ndarray, faces: np.ndarray, rigidity: float, link: float):
        N = len(rest)
        e = rigidity_graph(rest, faces, link)
        i, j = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])
        er = rest[i] - rest[j]  # (E, 3) rest edge vectors, directed
        self.E = [sp.csr_matrix((er[:, a], (i, j)), shape=(N, N)) for a in range(3)]  # E_a[i, j] = e_ij[a]
        self.c = np.stack([np.bincount(i, er[:, a], minlength=N) for a in range(3)], 1)  # (N, 3) sum_j e_ij
        deg = np.bincount(i, minlength=N).astype(np.float64)
        self.data_w = np.maximum(deg, 1.0)  # an isolated vertex keeps its decoded position
        lap = sp.diags(deg) - sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(N, N))
        self.rigidity = float(rigidity)
        self.solve = spla.factorized((sp.diags(self.data_w) + 2.0 * self.rigidity * lap).tocsc())

    def rotations_input(self, p: np.ndarray) -> np.ndarray:
        """p (N, T, 3) -> S (N, T, 3, 3) = sum_j e_ij (p_i - p_j)^T."""
        N, T, _ = p.shape
        flat = p.reshape(N, T * 3)
        rows = [self.c[:, a, None, None] * p - (self.E[a] @ flat).reshape(N, T, 3) for a in range(3)]
        return np.stack(rows, axis=2)

    def positions(self, R: np.ndarray, q: np.ndarray) -> np.ndarray:
        """R (N, T, 3, 3), q (N, T, 3) decoded -> the global step's positions (N, T, 3)."""
        N, T = R.shape[:2]
        rhs = np.einsum("ntab,nb->nta", R, self.c)  # R_i sum_j e_ij
        for b in range(3):  # + sum_j R_j e_ij
            rhs += (self.E[b] @ np.ascontiguousarray(R[..., b]).reshape(N, T * 3)).reshape(N, T, 3)
        rhs = self.rigidity * rhs + self.data_w[:, None, None] * q
        return self.solve(rhs.reshape(N, T * 3)).reshape(N, T, 3)


class ArapProjection:
    """The projection for one rest mesh (its system factorised once): ``proj(frames)`` -> float32
    (T, N, 3). See ``arap_project``."""

    def __init__(self, rest, faces, rigidity: float = 10.0, iters: int = DEFAULT_ITERS, link: float = LINK_RADIUS):
        self.rest, faces = _check_mesh(rest, faces)
        self.rigidity = check_rigidity(rigidity)
        if int(iters) < 1:
            raise ValueError(f"arap: iters must be >= 1, got {iters}")
        self.iters = int(iters)
        self.system = _System(self.rest, faces, self.rigidity, link) if self.rigidity > 0 else None

    def __call__(self, frames) -> np.ndarray:
        q = np.asarray(frames, dtype=np.float64)
        if q.ndim != 3 or q.shape[1:] != self.rest.shape:
            raise ValueError(f"arap: frames must be (T, {len(self.rest)}, 3) like the rest pose, got shape {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("arap: frames must be finite (NaN/Inf found)")
        if self.system is None:
            return q.astype(np.float32)
        T, N, _ = q.shape
        out = np.empty((T, N, 3), dtype=np.float32)
        block = max(1, BLOCK_ENTRIES // N)
        for t0 in range(0, T, block):  # frames are independent: blocks bound the memory on large meshes
            qb = np.ascontiguousarray(q[t0:t0 + block].transpose(1, 0, 2))  # (N, Tb, 3)
            p, quat = qb.copy(), np.tile([1.0, 0.0, 0.0, 0.0], (N * qb.shape[1], 1))
            for k in range(self.iters):
                R, quat = _horn_rotations(self.system.rotations_input(p).reshape(-1, 3, 3), quat,
                                          _SQUARINGS if k == 0 else _WARM_SQUARINGS)
                p = self.system.positions(R.reshape(N, -1, 3, 3), qb)
            out[t0:t0 + block] = p.transpose(1, 0, 2)
        return out


def arap_project(frames, rest, faces, rigidity: float = 10.0, iters: int = DEFAULT_ITERS,
                 link: float = LINK_RADIUS) -> np.ndarray:
    """frames (T, N, 3) decoded positions, rest (N, 3), faces (M, 3) -> float32 (T, N, 3): each frame
    moved to the nearest locally rigid deformation of the rest pose (module docstring). ``rigidity``:
    the edge term's weight against the data term (0: the input unchanged)."""
    return ArapProjection(rest, faces, rigidity, iters, link)(frames)
