"""Procedural animated meshes with captions (demo data and text-conditioning tests).

Shapes (sphere, box, cylinder, torus, flag, segmented limb, box-built figure) times
motions (jump, spin, sway, bend, twist, wave, pulse, walk, flap), each motion with
several paraphrased captions. Clip `index` of seed `seed` is always the same mesh:
`make_clip(seed, index)` draws everything from np.random.default_rng([seed, index]).

    python -m data_prep.synthetic --out DIR --clips K --seed S [-j N]

(data_prep/synthetic/__main__.py) writes shards through the same pipeline as real
data; metadata says synthetic: true.
"""

from __future__ import annotations

import functools
import zlib
from pathlib import Path

import numpy as np

from data_prep.sources import SourceSpec
from data_prep.types import AnimatedMesh

SHAPES = ("sphere", "box", "cylinder", "torus", "flag", "limb", "figure")
MOTIONS = ("jump", "spin", "sway", "bend", "twist", "wave", "pulse", "walk", "flap")

OBJECT_NAMES = {
    "sphere": ("ball", "sphere", "round ball"),
    "box": ("box", "cube", "crate"),
    "cylinder": ("cylinder", "pillar", "tube"),
    "torus": ("ring", "torus", "donut"),
    "flag": ("flag", "sheet", "cloth"),
    "limb": ("segmented arm", "tentacle", "jointed limb"),
    "figure": ("blocky figure", "box robot", "little block man"),
}

CAPTIONS = {
    "jump": ("a {obj} jumps up and down", "the {obj} hops in place",
             "a {obj} bouncing repeatedly", "a {obj} leaps into the air and lands"),
    "spin": ("a {obj} spins around", "the {obj} rotates about its vertical axis",
             "a {obj} turning in circles", "a spinning {obj}"),
    "sway": ("a {obj} sways from side to side", "the {obj} rocks left and right",
             "a {obj} swinging gently side to side"),
    "bend": ("a {obj} bends over", "the {obj} curls and straightens",
             "a {obj} bending back and forth"),
    "twist": ("a {obj} twists", "the {obj} wrings itself around its axis",
              "a {obj} twisting back and forth"),
    "wave": ("a {obj} ripples in waves", "a wave runs across the {obj}",
             "the {obj} undulates like water"),
    "pulse": ("a {obj} pulses, growing and shrinking", "the {obj} inflates and deflates",
              "a {obj} throbbing in size"),
    "walk": ("a {obj} walks in place", "the {obj} swings its limbs like walking",
             "a {obj} marching on the spot"),
    "flap": ("a {obj} flaps like wings", "the {obj} beats up and down like a bird's wing",
             "a {obj} flapping"),
}


# --------------------------------------------------------------------------- shapes

def _grid(nu: int, nv: int, wrap_u: bool, wrap_v: bool) -> np.ndarray:
    """Triangles of a (nu x nv) vertex grid, optionally wrapped."""
    us = nu if wrap_u else nu - 1
    vs = nv if wrap_v else nv - 1
    i, j = np.meshgrid(np.arange(us), np.arange(vs), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([a, c, d], -1).reshape(-1, 3)])


def sphere(res: int):
    nu, nv = 2 * res, res
    theta = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    phi = np.linspace(0.15, np.pi - 0.15, nv)  # open at the poles, no degenerate rows
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(p) * np.cos(t), np.cos(p), np.sin(p) * np.sin(t)], -1).reshape(-1, 3)
    return v * 0.5, _grid(nu, nv, True, False)


def box(res: int):
    """Subdivided cube surface (each face a res x res grid, seams welded later)."""
    verts, faces = [], []
    s = np.linspace(-0.5, 0.5, res)
    a, b = np.meshgrid(s, s, indexing="ij")
    grid = _grid(res, res, False, False)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = np.zeros((res * res, 3))
            p[:, axis] = 0.5 * sign
            p[:, (axis + 1) % 3] = a.reshape(-1)
            p[:, (axis + 2) % 3] = b.reshape(-1)
            f = grid if sign > 0 else grid[:, ::-1]
            faces.append(f + sum(len(x) for x in verts))
            verts.append(p)
    return np.concatenate(verts), np.concatenate(faces)


def cylinder(res: int, height: float = 1.0, radius: float = 0.3):
    nu, nv = 2 * res, res
    theta = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    y = np.linspace(0, height, nv)
    t, yy = np.meshgrid(theta, y, indexing="ij")
    v = np.stack([radius * np.cos(t), yy, radius * np.sin(t)], -1).reshape(-1, 3)
    return v, _grid(nu, nv, True, False)


def torus(res: int):
    nu, nv = 2 * res, res
    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    w = np.linspace(0, 2 * np.pi, nv, endpoint=False)
    uu, ww = np.meshgrid(u, w, indexing="ij")
    big, small = 0.4, 0.15
    v = np.stack([(big + small * np.cos(ww)) * np.cos(uu), small * np.sin(ww),
                  (big + small * np.cos(ww)) * np.sin(uu)], -1).reshape(-1, 3)
    return v, _grid(nu, nv, True, True)


def flag(res: int):
    nu, nv = 2 * res, res
    x, y = np.meshgrid(np.linspace(0, 1.0, nu), np.linspace(0, 0.6, nv), indexing="ij")
    v = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)
    return v, _grid(nu, nv, False, False)


def _parts(pieces):
    verts, faces, labels = [], [], []
    for label, (v, f) in pieces:
        faces.append(f + sum(len(x) for x in verts))
        verts.append(v)
        labels.append(np.full(len(v), label))
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


def _cuboid(res, center, size):
    v, f = box(res)
    return v * np.asarray(size) + np.asarray(center), f


def limb(res: int):
    """Three stacked segments along +y; labels 0, 1, 2 from the root."""
    pieces = []
    for k in range(3):
        v, f = cylinder(res, height=0.32, radius=0.1 - 0.02 * k)
        pieces.append((k, (v + [0, 0.34 * k, 0], f)))
    return _parts(pieces)


def figure(res: int):
    """Box-built figure; labels: 0 torso, 1 head, 2 left arm, 3 right arm, 4 left leg, 5 right leg."""
    r = max(2, res // 3)
    return _parts([
        (0, _cuboid(r, [0, 0.55, 0], [0.36, 0.45, 0.2])),
        (1, _cuboid(r, [0, 0.92, 0], [0.2, 0.2, 0.2])),
        (2, _cuboid(r, [-0.26, 0.55, 0], [0.1, 0.42, 0.1])),
        (3, _cuboid(r, [0.26, 0.55, 0], [0.1, 0.42, 0.1])),
        (4, _cuboid(r, [-0.1, 0.15, 0], [0.12, 0.32, 0.12])),
        (5, _cuboid(r, [0.1, 0.15, 0], [0.12, 0.32, 0.12])),
    ])


def make_shape(name: str, res: int):
    """-> (vertices (N,3), faces (M,3), part labels (N,))."""
    if name in ("limb", "figure"):
        return {"limb": limb, "figure": figure}[name](res)
    v, f = {"sphere": sphere, "box": box, "cylinder": cylinder, "torus": torus,
            "flag": flag}[name](res)
    return v, f, np.zeros(len(v), int)


# --------------------------------------------------------------------------- motions

def axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about a coordinate axis."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(np.shape(angle) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1
    m[..., i, i], m[..., i, j], m[..., j, i], m[..., j, j] = c, -s, s, c
    return m


def _rotate_about(v, pivot, axis, angle):
    """v (N,3), angle (T,) or (T,N) -> (T,N,3)."""
    r = axis_rotation(axis, angle)
    rel = v - pivot
    if r.ndim == 3:
        return np.einsum("tij,nj->tni", r, rel) + pivot
    return np.einsum("tnij,nj->tni", r, rel) + pivot


def animate(motion: str, v: np.ndarray, labels: np.ndarray, t: np.ndarray, amp: float,
            freq: float, shape: str) -> np.ndarray:
    """Per-frame vertices (T, N, 3) of `motion` applied to rest vertices v."""
    phase = 2 * np.pi * freq * t  # (T,)
    lo, hi = v.min(0), v.max(0)
    height = max(hi[1] - lo[1], 1e-6)
    base = np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])
    h = (v[:, 1] - lo[1]) / height  # 0 at the bottom, 1 at the top
    if motion == "jump":
        lift = amp * np.abs(np.sin(phase / 2))
        squash = 1 - 0.15 * amp * np.cos(phase)
        out = np.repeat(v[None], len(t), 0)
        out[..., 1] = lo[1] + (v[None, :, 1] - lo[1]) * squash[:, None] + lift[:, None] * height
        return out
    if motion == "spin":
        return _rotate_about(v, base, 1, phase * amp)
    if motion == "sway":
        return _rotate_about(v, base, 2, 0.5 * amp * np.sin(phase))
    if motion == "bend":
        angle = 0.9 * amp * np.sin(phase)[:, None] * h[None]
        return _rotate_about(v, base, 2, angle)
    if motion == "twist":
        angle = 1.2 * amp * np.sin(phase)[:, None] * h[None]
        return _rotate_about(v, base, 1, angle)
    if motion == "wave":
        out = np.repeat(v[None], len(t), 0)
        span = max(hi[0] - lo[0], 1e-6)
        x = (v[:, 0] - lo[0]) / span
        axis = 2 if shape == "flag" else 1
        size = float((hi - lo).max())
        out[..., axis] += 0.15 * amp * size * x[None] * np.sin(2 * np.pi * x[None] - phase[:, None])
        return out
    if motion == "pulse":
        c = v.mean(0)
        s = 1 + 0.3 * amp * np.sin(phase)
        return c + (v - c)[None] * s[:, None, None]
    if motion == "walk":
        if shape == "figure":
            out = np.repeat(v[None], len(t), 0)
            swing = 0.6 * amp * np.sin(phase)
            for label, pivot_y, sign in ((2, 0.74, 1), (3, 0.74, -1), (4, 0.3, -1), (5, 0.3, 1)):
                sel = labels == label
                pivot = np.array([v[sel, 0].mean(), pivot_y, 0.0])
                out[:, sel] = _rotate_about(v[sel], pivot, 0, sign * swing)
            out[..., 1] += 0.03 * np.abs(np.sin(phase))[:, None]
            return out
        if shape == "limb":
            # forward kinematics: rotate the chain from the tip joint down to the root,
            # each joint about its rest-pose pivot, so segments stay attached
            out = np.repeat(v[None], len(t), 0)
            for k in (2, 1, 0):
                sel = labels >= k
                pivot = np.array([0.0, 0.34 * k, 0.0])
                out[:, sel] = _swing_chain(out[:, sel], pivot, 0.35 * amp * np.sin(phase - 0.6 * k))
            return out
        top = np.array([base[0], hi[1], base[2]])  # pendulum from the top
        return _rotate_about(v, top, 0, 0.5 * amp * np.sin(phase))
    if motion == "flap":
        if shape == "figure":
            out = np.repeat(v[None], len(t), 0)
            for label, sign in ((2, 1), (3, -1)):
                sel = labels == label
                pivot = np.array([v[sel, 0].mean(), 0.74, 0.0])
                out[:, sel] = _rotate_about(v[sel], pivot, 2, sign * (0.3 + 1.2 * amp * (0.5 + 0.5 * np.sin(phase))))
            return out
        c = v.mean(0)
        side = np.sign(v[:, 0] - c[0])
        dist = np.abs(v[:, 0] - c[0])
        angle = 0.7 * amp * np.sin(phase)[:, None] * side[None]
        out = np.repeat(v[None], len(t), 0)
        out[..., 1] = v[None, :, 1] + np.sin(angle) * dist[None]
        out[..., 0] = c[0] + side[None] * np.cos(angle) * dist[None]
        return out
    raise ValueError(f"unknown motion {motion!r}")


def _swing_chain(frames: np.ndarray, pivot: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate already-animated points (T,n,3) about a fixed pivot by angle (T,)."""
    r = axis_rotation(0, angle)
    return np.einsum("tij,tnj->tni", r, frames - pivot) + pivot


# --------------------------------------------------------------------------- clips

def _clip_draws(rng: np.random.Generator) -> dict:
    """The draws every clip makes after its shape and motion, in this order."""
    return {
        "frames": int(rng.integers(24, 121)),
        "amp": float(rng.uniform(0.6, 1.0)),
        "freq": float(rng.uniform(0.6, 1.4)),
        "caption": int(rng.integers(1 << 30)),
        "object": int(rng.integers(1 << 30)),
        "rotation": rng.normal(size=4).tolist(),
        "scale": float(np.exp(rng.uniform(-1.0, 1.0))),
        # drawn last, so the draws above stay what they were before it existed
        "stretch": rng.uniform(-1.0, 1.0, size=3).tolist(),
    }


def clip_spec(seed: int, index: int) -> dict:
    """Everything random about clip `index`, cheap to compute (names sources)."""
    rng = np.random.default_rng([int(seed), int(index)])
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    motion = MOTIONS[int(rng.integers(len(MOTIONS)))]
    # resolution spans meshes from tens to a few thousand vertices
    res = int(rng.choice([3, 4, 6, 8, 12, 16, 24, 32]))
    return {"shape": shape, "motion": motion, "res": res, **_clip_draws(rng)}


def source_name(seed: int, index: int) -> str:
    s = clip_spec(seed, index)
    return f"synthetic/s{int(seed)}/{int(index):05d}_{s['shape']}_{s['motion']}"


MESH_OBJECT_NAMES = ("model", "object", "figure", "character", "shape")


def mesh_clip_spec(seed: int, index: int, mesh: str) -> dict:
    """Everything random about procedural clip ``index`` on the rest pose of file ``mesh``
    (the mesh's name is part of the seed: every mesh gets its own sequence of motions)."""
    rng = np.random.default_rng([int(seed), int(index), zlib.crc32(Path(mesh).name.encode())])
    return {"shape": "mesh", "mesh": str(mesh), "motion": MOTIONS[int(rng.integers(len(MOTIONS)))],
            **_clip_draws(rng)}


def mesh_source_name(seed: int, index: int, mesh: str) -> str:
    s = mesh_clip_spec(seed, index, mesh)
    return f"synthetic/s{int(seed)}/mesh-{Path(mesh).stem}/{int(index):05d}_{s['motion']}"


@functools.lru_cache(maxsize=16)
def read_rest_mesh(mesh: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3), faces (M, 3)) of a file's first frame, through data_prep's readers
    (so any training input works: glTF, .anime, .npz, frame folders; the pipeline welds)."""
    from data_prep.readers import read_any

    clip = read_any(mesh, max_frames=1)[0]
    return np.asarray(clip.vertices[0], np.float64), np.asarray(clip.faces, np.int64)


ORIENTATIONS = ("upright", "any", "fixed")


def clip_rotation(draws: list[float], orientation: str = "upright") -> np.ndarray:
    """The clip's random rotation (3, 3) from its four normal draws. "upright": a turn about
    +y only, so "up" stays up (a jump rises, a spin turns about the vertical, as in real
    captioned data; a generator learns a direction from the words); "any": a uniform 3-D
    rotation (a jump may go sideways: the words then say nothing about the direction); "fixed":
    no turn, every motion in the shape's own frame (a sway goes along x, a wave along the
    flag's length: a sideways direction the words cannot name is not left to chance)."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"synthetic orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    q = np.asarray(draws, np.float64)
    if orientation == "fixed":
        return np.eye(3)
    if orientation == "upright":
        return axis_rotation(1, np.arctan2(q[1], q[0]))
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# shapes whose motions pivot at fixed heights of the rest pose (joints): stretched across only
_JOINTED = ("limb", "figure")


def stretch_rest(v: np.ndarray, draws: list[float], stretch: float, shape: str) -> np.ndarray:
    """The rest pose scaled per axis by exp(stretch * draw) (draws in [-1, 1]), about its
    bounding-box centre: a tall sphere, a flat box, a thin alien are new shapes for the same
    motion, so a model meets more than the seven families' proportions. Applied before the
    motion, so a rigid motion stays rigid. Jointed shapes keep their height (their joints sit
    at fixed heights)."""
    if stretch <= 0:
        return v
    f = np.exp(float(stretch) * np.asarray(draws, np.float64))
    if shape in _JOINTED:
        f[1] = 1.0
    c = (v.min(0) + v.max(0)) / 2
    return (v - c) * f + c


def make_clip(seed: int, index: int, fps: float = 30.0, mesh: str | None = None,
              orientation: str = "upright", stretch: float = 0.0) -> AnimatedMesh:
    """Procedural clip ``index``: one of SHAPES, or with ``mesh`` (a file path) the rest
    pose of that file, stretched per axis (``stretch_rest``; 0: not), moved by one of
    MOTIONS, then turned (``clip_rotation``), scaled and shifted at random."""
    if mesh is not None:
        s = mesh_clip_spec(seed, index, mesh)
        v, f = read_rest_mesh(str(mesh))
        labels = np.zeros(len(v), int)
        name = mesh_source_name(seed, index, mesh)
        obj = MESH_OBJECT_NAMES[s["object"] % len(MESH_OBJECT_NAMES)]
    else:
        s = clip_spec(seed, index)
        v, f, labels = make_shape(s["shape"], s["res"])
        name = source_name(seed, index)
        names = OBJECT_NAMES[s["shape"]]
        obj = names[s["object"] % len(names)]
    v = stretch_rest(v, s["stretch"], stretch, s["shape"])
    t = np.arange(s["frames"]) / fps
    frames = animate(s["motion"], v, labels, t, s["amp"], s["freq"], s["shape"])
    # a random similarity transform, so normalisation has something to undo
    rot = clip_rotation(s["rotation"], orientation)
    frames = frames @ rot.T * s["scale"] + np.array([0.3, -0.2, 0.1]) * s["scale"]
    templates = CAPTIONS[s["motion"]]
    caption = templates[s["caption"] % len(templates)].format(obj=obj)
    # every other phrasing of the motion too: a generator's stream draws one per visit
    others = tuple(t.format(obj=obj) for t in templates if t.format(obj=obj) != caption)
    return AnimatedMesh(frames.astype(np.float32), f.astype(np.int64), float(fps),
                        f"{s['shape']}_{s['motion']}", name,
                        "CC0-1.0 (procedural, amm_lightning data_prep.synthetic)", caption,
                        captions=others, synthetic=True, extra={"spec": s})


def mesh_synthetic_sources(meshes, clips_per_mesh: int, seed: int = 0) -> list[SourceSpec]:
    """SourceSpecs of ``clips_per_mesh`` procedural motions on the rest pose of each file in
    ``meshes`` (paths), with random rotations and scales like every synthetic clip: shapes
    beyond the seven procedural ones, for a VAE that must reconstruct meshes it never saw."""
    return [SourceSpec(mesh_source_name(seed, i, str(m)), synthetic=(int(seed), i, str(m)))
            for m in meshes for i in range(int(clips_per_mesh))]


def synthetic_sources(clips: int, seed: int = 0, start: int = 0) -> list[SourceSpec]:
    """SourceSpecs of clips start .. start + clips - 1 of `seed` (for prepare(sources=...))."""
    return [SourceSpec(source_name(seed, i), synthetic=(int(seed), i))
            for i in range(start, start + clips)]
