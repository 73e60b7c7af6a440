"""Mesh input for sampling and writers for results (animated GLB, npz, OBJ frames)."""

from amm_lightning.io.animated_glb import build_animated_scene_glb, write_animated_scene_glb
from amm_lightning.io.glb_writer import build_glb, write_animated_glb
from amm_lightning.io.mesh_input import (MESH_SUFFIXES, MeshInputError, StaticMesh,
                                         load_static_mesh, static_mesh_from_arrays)
from amm_lightning.io.sequence import write_npz, write_obj_frames

__all__ = ["build_glb", "write_animated_glb", "build_animated_scene_glb",
           "write_animated_scene_glb", "MESH_SUFFIXES", "MeshInputError", "StaticMesh",
           "load_static_mesh", "static_mesh_from_arrays", "write_npz", "write_obj_frames"]
