"""Previews of mesh animations without a 3D viewer: frames, GIF / MP4, PNG contact sheet,
and ground truth next to reconstruction / generation.

Frames are (T, H, W, 3) uint8 arrays, which TensorBoard (add_video wants (N, T, C, H, W))
and wandb (wandb.Video) take directly after a transpose. GIF goes through Pillow (a
dependency). MP4 needs an encoder: it is written only when the imageio-ffmpeg package
(a wheel that ships its own ffmpeg) is installed; otherwise PreviewError says so.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

from amm_lightning.render.rasterizer import BASE_COLOR, fit_camera, render_mesh

PREVIEW_SUFFIXES = (".gif", ".mp4")
COMPARE_COLORS = ((0.6, 0.6, 0.6), BASE_COLOR, (0.85, 0.6, 0.45), (0.55, 0.8, 0.55))


class PreviewError(ValueError):
    """A preview that cannot be written; str(e) is one line."""


def _as_frames(vertices) -> np.ndarray:
    v = np.asarray(vertices, np.float64)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (T, N, 3), got {np.shape(vertices)}")
    return v


def render_frames(vertices, faces, size: int | tuple[int, int] = 256, azimuth: float = 30.0,
                  elevation: float = 20.0, color=BASE_COLOR, camera=None) -> np.ndarray:
    """Render an animation (T, N, 3) with faces (M, 3) from one fixed camera that frames
    all of its frames -> (T, H, W, 3) uint8."""
    v = _as_frames(vertices)
    w, h = (size, size) if isinstance(size, int) else size
    cam = camera or fit_camera(v, w, h, azimuth, elevation)
    images: list[np.ndarray] = []
    for t, frame in enumerate(v):
        # a frame equal to the one before (a still input panel) is the same image: render it once
        still = t > 0 and np.array_equal(frame, v[t - 1])
        images.append(images[-1] if still else render_mesh(frame, faces, cam, color=color))
    return np.stack(images)


def label_image(img: np.ndarray, text: str, bottom: bool = False) -> np.ndarray:
    pil = Image.fromarray(img)
    ImageDraw.Draw(pil).text((4, img.shape[0] - 14 if bottom else 2), text, fill=(0, 0, 0))
    return np.asarray(pil)


def render_comparison(sequences: Sequence[tuple[str, np.ndarray]], faces,
                      size: int | tuple[int, int] = 256, azimuth: float = 30.0,
                      elevation: float = 20.0) -> np.ndarray:
    """Labelled sequences side by side, e.g. [("ground truth", gt), ("reconstruction",
    rec)], all (T, N, 3) with the same faces and one shared camera -> (T, H, k*W, 3)."""
    if not sequences:
        raise ValueError("nothing to compare")
    seqs = [(name, _as_frames(v)) for name, v in sequences]
    T = min(len(v) for _, v in seqs)
    w, h = (size, size) if isinstance(size, int) else size
    cam = fit_camera(np.concatenate([v[:T].reshape(-1, 3) for _, v in seqs]), w, h,
                     azimuth, elevation)
    panels = []
    for i, (name, v) in enumerate(seqs):
        frames = render_frames(v[:T], faces, camera=cam, color=COMPARE_COLORS[i % 4])
        labelled: list[np.ndarray] = []
        for t, f in enumerate(frames):  # a repeated frame keeps its labelled copy
            still = t > 0 and np.array_equal(f, frames[t - 1])
            labelled.append(labelled[-1] if still else label_image(f, name))
        panels.append(np.stack(labelled))
    return np.concatenate(panels, axis=2)


def contact_sheet(frames: np.ndarray, max_frames: int = 8, columns: int = 4,
                  frame_ids: Sequence[int] | None = None) -> np.ndarray:
    """Up to max_frames evenly spaced frames of (T, H, W, 3) in a grid, each labelled
    with its frame index (``frame_ids[t]`` when the frames were picked from a longer
    clip) -> (rows*H, columns*W, 3) uint8."""
    T, H, W, _ = frames.shape
    pick = np.unique(np.linspace(0, T - 1, min(T, max_frames)).round().astype(int))
    columns = min(columns, len(pick))
    rows = -(-len(pick) // columns)
    sheet = np.full((rows * H, columns * W, 3), 255, np.uint8)
    for k, t in enumerate(pick):
        r, c = divmod(k, columns)
        sheet[r * H:(r + 1) * H, c * W:(c + 1) * W] = label_image(frames[t], f"t={t if frame_ids is None else int(frame_ids[t])}", bottom=True)
    return sheet


def video_tensor(frames: np.ndarray):
    """(T, H, W, 3) uint8 -> torch uint8 (1, T, 3, H, W): the layout of TensorBoard's
    SummaryWriter.add_video and of wandb.Video."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)[None]


def _atomic_target(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(path.stem + ".tmp" + path.suffix)


def write_gif(path, frames: np.ndarray, fps: float = 15.0) -> Path:
    """Looping GIF through Pillow; frame time rounded to GIF's 10 ms units."""
    path = Path(path)
    images = [Image.fromarray(f) for f in frames]
    tmp = _atomic_target(path)
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(1000.0 / fps / 10.0)) * 10), loop=0,
                   optimize=False, disposal=1)
    os.replace(tmp, path)
    return path


def write_mp4(path, frames: np.ndarray, fps: float = 15.0) -> Path:
    """H.264 MP4 through imageio-ffmpeg's bundled encoder; PreviewError without it."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise PreviewError(f"{path}: mp4 previews need the imageio-ffmpeg package "
                           f"(pip install imageio-ffmpeg); use a .gif preview") from None
    path = Path(path)
    T, H, W, _ = frames.shape
    # yuv420p needs even sizes
    frames = np.pad(frames, ((0, 0), (0, H % 2), (0, W % 2), (0, 0)), mode="edge")
    tmp = _atomic_target(path)
    writer = imageio_ffmpeg.write_frames(str(tmp), (frames.shape[2], frames.shape[1]),
                                         fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=1)
    writer.send(None)
    for f in frames:
        writer.send(np.ascontiguousarray(f))
    writer.close()
    os.replace(tmp, path)
    return path


def write_png(path, image: np.ndarray) -> Path:
    path = Path(path)
    tmp = _atomic_target(path)
    Image.fromarray(image).save(tmp, format="PNG")
    os.replace(tmp, path)
    return path


def contact_sheet_path(path) -> Path:
    """out.gif -> out_sheet.png."""
    path = Path(path)
    return path.with_name(path.stem + "_sheet.png")


def write_preview(path, frames: np.ndarray, fps: float = 15.0, sheet: bool = True) -> list[Path]:
    """Write frames as .gif or .mp4 (by suffix) plus a PNG contact sheet beside it."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in PREVIEW_SUFFIXES:
        raise PreviewError(f"{path}: preview must end in .gif or .mp4, not {suffix or '(none)'!r}")
    out = [write_gif(path, frames, fps) if suffix == ".gif" else write_mp4(path, frames, fps)]
    if sheet:
        out.append(write_png(contact_sheet_path(path), contact_sheet(frames)))
    return out
