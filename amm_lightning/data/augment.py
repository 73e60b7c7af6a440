"""Training-time motion augmentation for the VAE: a random rigid motion composed onto a clip.

Why: a VAE that only saw the procedural motions of a few shapes reconstructs a plain
translation or a turn of a shape it never saw at about half the static error (issue 17).
Global rigid motion (drift, hops, turns about any axis) is the commonest motion in real
animated meshes and costs nothing to synthesise: compose one onto each sampled clip,

    v'(t) = R(t) (v(t) - c) + c + d(t),   c = centroid of frame 0,

with R(0) = I and d(0) = 0, so frame 0 (the rest pose the network encodes) is unchanged up
to the re-normalisation. The clip is then re-normalised with data_prep's window rule
(centre on the frame-0 centroid, every frame inside [-0.5, 0.5]^3) and (center, scale) are
composed so that original = v * scale + center still holds.
"""

from __future__ import annotations

import numpy as np


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations by ``angle`` (T,) about the unit ``axis`` (3,) (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3)[None] + s * k[None] + (1.0 - c) * (k @ k)[None]


def _profile(rng: np.random.Generator, u: np.ndarray) -> np.ndarray:
    """A motion profile over normalised time u in [0, 1] that is 0 at u = 0: a ramp,
    a swing, or repeated hops."""
    kind = int(rng.integers(3))
    cycles = float(rng.uniform(0.5, 2.0))
    if kind == 0:
        return u
    if kind == 1:
        return np.sin(2 * np.pi * cycles * u)
    return np.abs(np.sin(np.pi * cycles * u))


def random_rigid_motion(vertices: np.ndarray, center: np.ndarray, scale: float, rng: np.random.Generator,
                        max_angle: float = np.pi, max_shift: float = 0.6
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """(T, N, 3) clip (original = v * scale + center) -> the clip with a random rigid
    motion composed on, re-normalised, with its composed (center, scale).

    max_angle: the largest turn (radians); max_shift: the largest translation as a fraction
    of the rest pose's largest extent. Clips of one frame, or of zero extent, come back as
    they are."""
    v = np.asarray(vertices, np.float64)
    T = v.shape[0]
    extent = float(np.ptp(v[0], axis=0).max()) if v.shape[1] else 0.0
    if T < 2 or not extent > 0:
        return vertices, center, scale
    u = np.arange(T) / (T - 1)
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    angle = float(rng.uniform(-max_angle, max_angle)) * _profile(rng, u)  # (T,)
    direction = rng.normal(size=3)
    direction /= max(np.linalg.norm(direction), 1e-12)
    shift = (float(rng.uniform(0.0, max_shift)) * extent * _profile(rng, u))[:, None] * direction  # (T, 3)
    c = v[0].mean(axis=0)
    moved = np.einsum("tij,tnj->tni", _axis_angle(axis, angle), v - c) + c + shift[:, None, :]
    return _renormalise(moved, center, scale)


def random_heading(vertices: np.ndarray, center: np.ndarray, scale: float, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """(T, N, 3) clip -> the whole clip turned by one random angle about +y (the same turn in
    every frame), re-normalised, with its composed (center, scale).

    Why: procedural clips can be written in their shape's own frame (data_prep
    ``--synthetic-orientation fixed``: a generator then learns which way a sway goes); the
    VAE, which must encode any mesh in any heading, gets the headings back here."""
    v = np.asarray(vertices, np.float64)
    if v.ndim != 3 or not v.shape[1]:
        return vertices, center, scale
    c = v[0].mean(axis=0)
    r = _axis_angle(np.array([0.0, 1.0, 0.0]), np.array([rng.uniform(-np.pi, np.pi)]))[0]  # (3, 3)
    return _renormalise((v - c) @ r.T + c, center, scale)


def _renormalise(moved: np.ndarray, center: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray, float]:
    """data_prep's window rule (data_prep.process.normalise) on a moved clip, composed with
    the clip's own frame: original = out * scale' + center'."""
    c0 = moved[0].mean(axis=0)
    s = 2.0 * float(np.abs(moved - c0).max())
    if not s > 0:
        return moved.astype(np.float32), np.asarray(center, np.float64), float(scale)
    out = ((moved - c0) / s).astype(np.float32)
    return out, np.asarray(center, np.float64) + scale * c0, float(scale) * s


def augment_clip(vertices: np.ndarray, center: np.ndarray, scale: float, rng: np.random.Generator,
                 heading: float = 0.0, motion: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
    """A training clip with, at probability ``heading``, a random heading (``random_heading``)
    and then, at probability ``motion``, a random rigid motion (``random_rigid_motion``).
    A probability of 0 draws nothing from ``rng`` (streams stay as they were without it)."""
    if heading > 0 and rng.random() < heading:
        vertices, center, scale = random_heading(vertices, center, scale, rng)
    if motion > 0 and rng.random() < motion:
        vertices, center, scale = random_rigid_motion(vertices, center, scale, rng)
    return vertices, center, scale
