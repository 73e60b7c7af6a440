"""A small numpy z-buffer rasteriser for previews of mesh animations.

Why this and not OpenGL / pyrender / Blender: training and sampling machines are
headless CPU boxes without GL, EGL or OSMesa, and the previews must be made there (for
`amm-sample --preview`, `amm-eval --preview` and images logged at validation). numpy +
Pillow are already dependencies and need no system library; matplotlib's 3D axes would
pull in another package and draw triangles in painter's order (wrong occlusion). Here
every triangle is rasterised with barycentric coverage at pixel centres and a per-pixel
depth test, vectorised over (triangle, pixel) candidates in bounded chunks, so a
16K-face mesh renders at 256 x 256 in well under a second per frame on one core.

Camera: fixed for a whole animation (and shared by sequences drawn side by side):
orthographic, looking at the centre of the bounding box of every frame, turned by
azimuth about +y (glTF's up axis) and tilted by elevation; the box fills the image with
a margin. Shading: flat Lambert per face with a fixed directional light plus ambient,
two-sided (|n . l|) because input meshes do not always have consistent winding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BACKGROUND = (255, 255, 255)
BASE_COLOR = (0.55, 0.65, 0.85)  # light steel blue, shaded per face
# candidate (triangle, pixel) pairs handled at once: bounds memory to ~ a few hundred MB
MAX_CANDIDATES = 2_000_000


@dataclass(frozen=True)
class Camera:
    """Orthographic camera: world -> pixel. rotation (3, 3), center (3,), scale px/unit."""
    rotation: np.ndarray
    center: np.ndarray
    scale: float
    width: int
    height: int

    def project(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world -> (..., 3) pixel x (right), pixel y (down), depth (larger = nearer)."""
        p = (np.asarray(points, np.float64) - self.center) @ self.rotation.T
        x = self.width / 2.0 + p[..., 0] * self.scale
        y = self.height / 2.0 - p[..., 1] * self.scale
        return np.stack([x, y, p[..., 2]], axis=-1)


def view_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Rotation taking world coordinates to camera coordinates (x right, y up, z to the
    viewer): turn the object by -azimuth about +y, then tilt by elevation about x."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    ry = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return rx @ ry


def fit_camera(points: np.ndarray, width: int = 256, height: int = 256,
               azimuth: float = 30.0, elevation: float = 20.0, margin: float = 0.08) -> Camera:
    """Camera that frames every point (any shape (..., 3)) from the given direction."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise ValueError("no finite vertex to frame")
    rot = view_rotation(azimuth, elevation)
    center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    p = (pts - center) @ rot.T
    half = np.maximum(np.abs(p[:, :2]).max(axis=0), 1e-9)  # (2,) half extent in view
    scale = (1.0 - 2 * margin) * min(width / (2 * half[0]), height / (2 * half[1]))
    return Camera(rot, center, float(scale), int(width), int(height))


def face_shading(world_tri: np.ndarray, light=(0.3, 0.5, 1.0), ambient: float = 0.25,
                 rotation: np.ndarray | None = None) -> np.ndarray:
    """Flat Lambert intensity per triangle (M,) in [ambient, 1]; the light direction is
    given in camera coordinates (fixed relative to the viewer)."""
    n = np.cross(world_tri[:, 1] - world_tri[:, 0], world_tri[:, 2] - world_tri[:, 0])
    if rotation is not None:
        n = n @ rotation.T
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    l = np.asarray(light, np.float64)
    l = l / np.linalg.norm(l)
    return ambient + (1.0 - ambient) * np.abs(n @ l)


def rasterize(screen_tri: np.ndarray, width: int, height: int):
    """Z-buffer coverage of triangles in pixel space.

    screen_tri (M, 3, 3): pixel x, pixel y, depth (larger = nearer) per corner.
    Returns face_id (H, W) int64 (-1 = background) of the nearest triangle covering each
    pixel centre, and depth (H, W).
    """
    M = len(screen_tri)
    face_id = np.full(height * width, -1, np.int64)
    zbuf = np.full(height * width, -np.inf)
    if M == 0:
        return face_id.reshape(height, width), zbuf.reshape(height, width)
    xy = screen_tri[:, :, :2]
    # pixel centres (i + 0.5) inside each triangle's box
    x0 = np.clip(np.ceil(xy[:, :, 0].min(1) - 0.5), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(xy[:, :, 0].max(1) - 0.5), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(xy[:, :, 1].min(1) - 0.5), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(xy[:, :, 1].max(1) - 0.5), -1, height - 1).astype(np.int64)
    a, b, c = screen_tri[:, 0], screen_tri[:, 1], screen_tri[:, 2]
    # per-triangle terms of the barycentric formulas, gathered per candidate pixel below (the
    # same float operations as computing them per candidate, a third of the gathers)
    ax, ay = a[:, 0], a[:, 1]
    ebx, eby, ecx, ecy = b[:, 0] - ax, b[:, 1] - ay, c[:, 0] - ax, c[:, 1] - ay
    d = ebx * ecy - ecx * eby  # signed doubled area; either winding is accepted
    ok = np.abs(d) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0)
    bw, bh = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    area = np.where(ok, bw * bh, 0)  # (M,) candidate pixels per triangle; degenerate ones cover none
    ends = np.cumsum(area)
    start = 0
    while start < M:
        # a chunk of triangles with at most MAX_CANDIDATES candidate pixels (>= 1 triangle)
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + MAX_CANDIDATES, side="right")))
        idx = np.arange(start, stop)
        counts = area[idx]
        start = stop
        total = int(counts.sum())
        if total == 0:
            continue
        tri = np.repeat(idx, counts)  # (K,)
        k = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        px = x0[tri] + k % bw[tri]
        py = y0[tri] + k // bw[tri]
        dx, dy = (px + 0.5) - ax[tri], (py + 0.5) - ay[tri]
        inv_t = inv[tri]
        w1 = (dx * ecy[tri] - ecx[tri] * dy) * inv_t
        w2 = (ebx[tri] * dy - dx * eby[tri]) * inv_t
        w0 = 1.0 - w1 - w2
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        if not inside.any():
            continue
        tri, w0, w1, w2 = tri[inside], w0[inside], w1[inside], w2[inside]
        z = w0 * a[tri, 2] + w1 * b[tri, 2] + w2 * c[tri, 2]
        pix = (py * width + px)[inside]
        # nearest candidate per pixel: sort by (pixel, -depth), keep each pixel's first
        order = np.lexsort((-z, pix))
        pix, z, tri = pix[order], z[order], tri[order]
        first = np.r_[True, pix[1:] != pix[:-1]]
        pix, z, tri = pix[first], z[first], tri[first]
        nearer = z > zbuf[pix]
        zbuf[pix[nearer]] = z[nearer]
        face_id[pix[nearer]] = tri[nearer]
    return face_id.reshape(height, width), zbuf.reshape(height, width)


def render_mesh(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                color=BASE_COLOR, background=BACKGROUND) -> np.ndarray:
    """One frame (N, 3) -> (H, W, 3) uint8 image, flat-shaded."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    f = f[(f >= 0).all(axis=1)]
    tri_world = v[f]  # (M, 3, 3)
    finite = np.isfinite(tri_world).all(axis=(1, 2))
    f, tri_world = f[finite], tri_world[finite]
    face_id, _ = rasterize(camera.project(tri_world), camera.width, camera.height)
    shade = face_shading(tri_world, rotation=camera.rotation)  # (M,)
    img = np.empty((camera.height, camera.width, 3), np.float64)
    img[:] = np.asarray(background, np.float64) / 255.0
    hit = face_id >= 0
    img[hit] = shade[face_id[hit], None] * np.asarray(color, np.float64)[None]
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
