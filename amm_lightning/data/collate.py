"""Collate cropped samples of one bucket into the batch dict of docs/CONTRACTS.md."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from amm_lightning.models.chunking import CHUNK_STRIDE
from data_prep.schema import CHUNK_FRAMES

# The chunk contract, checked here once (the seam: models/ does not import data_prep): a
# shard's chunk (its num_chunks, the loader's T = CHUNK_FRAMES x num_chunks, the curriculum's
# chunk counts) is the model's chunk stride.
if CHUNK_FRAMES != CHUNK_STRIDE:
    raise ImportError(f"chunk contract broken: data_prep.schema.CHUNK_FRAMES={CHUNK_FRAMES} but "
                      f"amm_lightning.models.chunking.CHUNK_STRIDE={CHUNK_STRIDE}; they must be equal")


@dataclass
class LoaderSample:
    """One sample after decode and crop, with its per-sample graph and normals."""

    key: str
    vertices: np.ndarray  # (T, N, 3) float32, T = real frames after crop (<= 16 * num_chunks)
    faces: np.ndarray  # (M, 3) int64
    edges: np.ndarray  # (2, E) int64 1-ring, sorted by source
    normals: np.ndarray | None  # (N, 3) float32 frame-0 normals, or None
    caption: str
    center: np.ndarray  # (3,) float32
    scale: float
    num_chunks: int
    start: int = 0  # first frame of the window in its source clip (data_prep's meta start + crop)
    captions: tuple[str, ...] = ()  # every phrasing of the clip (meta "captions"), when it has several

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[1]

    @property
    def num_frames(self) -> int:
        return self.vertices.shape[0]

    @property
    def nbytes(self) -> int:
        return self.vertices.nbytes + self.faces.nbytes


def collate_samples(samples: list[LoaderSample], skipped: int = 0) -> dict:
    """Pad to the batch's largest N and M; T = 16 * num_chunks (shared by the batch)."""
    if not samples:
        raise ValueError("empty batch")
    chunks = samples[0].num_chunks
    if any(s.num_chunks != chunks for s in samples):
        raise ValueError("a batch must have one chunk count")
    B = len(samples)
    T = CHUNK_FRAMES * chunks
    N = max(s.num_vertices for s in samples)
    M = max(s.faces.shape[0] for s in samples)

    vertices = np.zeros((B, T, N, 3), dtype=np.float32)
    vertex_mask = np.zeros((B, N), dtype=bool)
    frame_mask = np.zeros((B, T), dtype=bool)
    faces = np.full((B, M, 3), -1, dtype=np.int64)
    normals = np.zeros((B, N, 3), dtype=np.float32)
    edge_parts = []
    for b, s in enumerate(samples):
        t, n = s.num_frames, s.num_vertices
        vertices[b, :t, :n] = s.vertices
        vertex_mask[b, :n] = True
        frame_mask[b, :t] = True
        faces[b, :s.faces.shape[0]] = s.faces
        if s.normals is not None:
            normals[b, :n] = s.normals
        # per-sample lists are sorted by source and offsets grow with b: the concatenation
        # stays sorted by source
        edge_parts.append(s.edges + b * N)
    batch = {
        "vertices": torch.from_numpy(vertices),
        "vertex_mask": torch.from_numpy(vertex_mask),
        "frame_mask": torch.from_numpy(frame_mask),
        "faces": torch.from_numpy(faces),
        "edge_index": torch.from_numpy(np.concatenate(edge_parts, axis=1)),
        "num_vertices": torch.tensor([s.num_vertices for s in samples], dtype=torch.int64),
        "num_chunks": torch.full((B,), chunks, dtype=torch.int64),
        "center": torch.from_numpy(np.stack([s.center for s in samples]).astype(np.float32)),
        "scale": torch.tensor([s.scale for s in samples], dtype=torch.float32),
        "captions": [s.caption for s in samples],
        "caption_lists": [list(s.captions) or [s.caption] for s in samples],
        "keys": [s.key for s in samples],
        "starts": torch.tensor([s.start for s in samples], dtype=torch.int64),
        "skipped": torch.tensor(int(skipped), dtype=torch.int64),
    }
    if all(s.normals is not None for s in samples):
        batch["normals"] = torch.from_numpy(normals)
    return batch
