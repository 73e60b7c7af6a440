"""Writers for results (animated GLB)."""

from amm_lightning.io.glb_writer import build_glb, write_animated_glb

__all__ = ["build_glb", "write_animated_glb"]
