"""Validation previews: ground truth next to reconstruction (VAE) or the VAE decoding next to
a generation (SGTT), rendered by amm_lightning/render and logged as a video plus a PNG
contact sheet to the TensorBoard and wandb loggers of the run (issue 12).

TensorBoard: the video is an animated GIF in an image summary, which is what
``SummaryWriter.add_video`` writes too; add_video needs moviepy (< 2.0) for the GIF encoding
and silently logs nothing without it, so the GIF is encoded here with Pillow (a dependency)
and handed to the same file writer. The contact sheet goes through ``add_image``.
wandb: the GIF is written under ``<run folder>/previews/`` and logged with
``WandbLogger.log_video`` (a file path needs no moviepy either), the sheet with ``log_image``.

Previews never stop training: rendering and logging errors become a warning. Only the
global-zero rank renders; other loggers (CSV) get nothing.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

DEFAULT_PREVIEW_SIZE = 128  # pixels per panel
DEFAULT_PREVIEW_FRAMES = 16  # at most this many evenly spaced frames
SOURCE_FPS = 30.0  # the frame rate of the data (data_prep keeps the source's 30 fps)


class PreviewWarning(UserWarning):
    """A validation preview that could not be rendered or logged."""


def preview_loggers(trainer) -> list:
    """The loggers of trainer that take videos: TensorBoardLogger and WandbLogger."""
    from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

    return [lg for lg in (getattr(trainer, "loggers", None) or [])
            if isinstance(lg, (TensorBoardLogger, WandbLogger))]


def preview_due(every_n_val: int | None, val_count: int) -> bool:
    """Whether the val_count-th validation (0-based, sanity check not counted) gets a
    preview: every every_n_val-th one starting with the first; None or 0 never."""
    return bool(every_n_val) and every_n_val > 0 and val_count % every_n_val == 0


def frame_indices(num_frames: int, max_frames: int = DEFAULT_PREVIEW_FRAMES) -> np.ndarray:
    """Up to max_frames evenly spaced frame indices of num_frames, first and last included."""
    return np.unique(np.linspace(0, num_frames - 1, min(num_frames, max_frames)).round().astype(int))


def render_preview(sequences: Sequence[tuple[str, np.ndarray]], faces: np.ndarray,
                   size: int = DEFAULT_PREVIEW_SIZE,
                   max_frames: int = DEFAULT_PREVIEW_FRAMES) -> tuple[np.ndarray, float]:
    """Labelled sequences (T, N, 3) side by side on a shared camera, at most max_frames
    frames -> (frames (T', H, k*W, 3) uint8, fps that keeps the clip's real duration)."""
    from amm_lightning.render import render_comparison

    T = min(len(v) for _, v in sequences)
    idx = frame_indices(T, max_frames)
    frames = render_comparison([(name, np.asarray(v)[idx]) for name, v in sequences], faces, size=size)
    fps = min(SOURCE_FPS, max(2.0, SOURCE_FPS * len(idx) / max(T, 1)))
    return frames, fps


def gif_bytes(frames: np.ndarray, fps: float) -> bytes:
    """(T, H, W, 3) uint8 -> an endlessly looping GIF (Pillow)."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=max(20, int(round(100.0 / fps)) * 10), optimize=False, disposal=1)
    return buf.getvalue()


def _log_tensorboard(logger, tag: str, frames: np.ndarray, sheet: np.ndarray, step: int,
                     fps: float) -> None:
    from torch.utils.tensorboard.summary import Summary

    writer = logger.experiment  # torch.utils.tensorboard.SummaryWriter
    T, H, W, C = frames.shape
    image = Summary.Image(height=H, width=W, colorspace=C, encoded_image_string=gif_bytes(frames, fps))
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
    writer.add_image(f"{tag}_sheet", sheet, step, dataformats="HWC")
    writer.flush()


def _log_wandb(logger, tag: str, frames: np.ndarray, sheet: np.ndarray, step: int, fps: float,
               out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{tag.replace('/', '_')}_step{step:07d}.gif"
    path.write_bytes(gif_bytes(frames, fps))
    logger.log_video(key=tag, videos=[str(path)], step=step)
    logger.log_image(key=f"{tag}_sheet", images=[sheet], step=step)


def log_preview(loggers: Sequence, tag: str, frames: np.ndarray, step: int, fps: float,
                out_dir: str | Path = ".") -> list[str]:
    """Log frames (T, H, W, 3) uint8 and their contact sheet to each TensorBoard / wandb
    logger; returns the names of the loggers written to (errors propagate)."""
    from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

    from amm_lightning.render import contact_sheet

    sheet = contact_sheet(frames)
    done = []
    for lg in loggers:
        if isinstance(lg, TensorBoardLogger):
            _log_tensorboard(lg, tag, frames, sheet, step, fps)
        elif isinstance(lg, WandbLogger):
            _log_wandb(lg, tag, frames, sheet, step, fps, Path(out_dir) / "previews")
        else:
            continue
        done.append(type(lg).__name__)
    return done


def log_validation_preview(module, tag: str, sequences: Sequence[tuple[str, object]], faces,
                           size: int = DEFAULT_PREVIEW_SIZE,
                           max_frames: int = DEFAULT_PREVIEW_FRAMES) -> bool:
    """Render and log one preview from inside a LightningModule's validation. sequences:
    [(label, (T, N, 3) tensor or array)], faces (M, 3) valid faces. Returns True when
    something was logged; never raises (a failure is a PreviewWarning)."""
    try:
        trainer = module.trainer
        loggers = preview_loggers(trainer)
        if not loggers or not trainer.is_global_zero:
            return False
        seqs = [(name, _numpy(v)) for name, v in sequences]
        frames, fps = render_preview(seqs, _numpy(faces).astype(np.int64), size, max_frames)
        return bool(log_preview(loggers, tag, frames, int(module.global_step), fps,
                                trainer.default_root_dir or "."))
    except Exception as e:  # a preview is never worth a training run
        warnings.warn(f"validation preview {tag!r} not logged: {type(e).__name__}: "
                      f"{' '.join(str(e).split())[:200]}", PreviewWarning, stacklevel=2)
        return False


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy() if x.is_floating_point() else x.detach().cpu().numpy()
    return np.asarray(x)
