"""Headless previews of mesh animations (numpy z-buffer rasteriser + Pillow)."""

from amm_lightning.render.preview import (PREVIEW_SUFFIXES, PreviewError, contact_sheet,
                                          contact_sheet_path, render_comparison, render_frames,
                                          video_tensor,
                                          write_gif, write_mp4, write_png, write_preview)
from amm_lightning.render.rasterizer import Camera, fit_camera, rasterize, render_mesh

__all__ = ["PREVIEW_SUFFIXES", "PreviewError", "contact_sheet", "contact_sheet_path",
           "render_comparison", "render_frames", "video_tensor", "write_gif", "write_mp4", "write_png",
           "write_preview", "Camera", "fit_camera", "rasterize", "render_mesh"]
