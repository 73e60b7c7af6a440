"""Test helper: procedural animated meshes written as schema-conformant shards."""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np
import webdataset as wds

from data_prep import schema


def grid_mesh(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat grid of nx*ny vertices in [-0.4, 0.4]^2 (z = 0), 2 triangles per cell."""
    u, v = np.meshgrid(np.linspace(-0.4, 0.4, nx), np.linspace(-0.4, 0.4, ny), indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), np.zeros(nx * ny)], axis=1).astype(np.float32)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int64)
    return verts, faces


def animated_sample(num_vertices: int, frames: int, rng: np.random.Generator,
                    key: str, subset: str = "DM_4096v_16f_train"):
    """(key, vertices (T, N, 3), faces, meta) for a waving grid with ~num_vertices vertices."""
    nx = max(2, int(math.sqrt(num_vertices)))
    ny = max(2, -(-num_vertices // nx))
    v0, faces = grid_mesh(nx, ny)
    n = v0.shape[0]
    phase = rng.uniform(0, 2 * np.pi)
    t = np.arange(frames, dtype=np.float32)[:, None]
    wave = 0.05 * np.sin(0.3 * t + 6.0 * v0[None, :, 0] + phase)
    verts = np.repeat(v0[None], frames, axis=0)
    verts[..., 2] = wave
    _, _, split = schema.parse_subset_name(subset)
    meta = {
        "source": f"synthetic/{key}", "source_id": key, "clip": "", "start": 0,
        "reversed": False, "fps": 24, "T": frames, "N": n, "M": int(faces.shape[0]),
        "num_chunks": schema.num_chunks(frames), "caption": f"a waving grid {key}",
        "center": [0.1, 0.2, 0.3], "scale": 2.0, "licence": "", "synthetic": True,
        "split": split, "subset": subset,
    }
    return key, verts.astype(np.float32), faces, meta


def write_subset(root: Path, subset: str, sizes: list[tuple[int, int]], per_shard: int = 4,
                 seed: int = 0, vertex_dtype: str = "float32", keys: list[str] | None = None) -> list[str]:
    """Write samples of the given (num_vertices, frames) into root/subset/*.tar with a
    manifest (``keys``: sample keys in write order, default ``{subset}-s{i}``). Returns
    the keys in write order."""
    rng = np.random.default_rng(seed)
    folder = Path(root) / subset
    folder.mkdir(parents=True, exist_ok=True)
    names, keys, counts, shard_counts = keys, [], {}, []
    pattern = str(folder / schema.shard_pattern(subset))
    with wds.ShardWriter(pattern, maxcount=per_shard, verbose=0) as sink:
        for i, (n, t) in enumerate(sizes):
            name = names[i] if names is not None else f"{subset}-s{i:05d}"
            key, verts, faces, meta = animated_sample(n, t, rng, name, subset)
            sink.write(schema.encode_sample(key, verts, faces, meta, vertex_dtype=vertex_dtype))
            keys.append(key)
            c = str(meta["num_chunks"])
            counts[c] = counts.get(c, 0) + 1
    shards = sorted(p.name for p in folder.glob("*.tar"))
    for j, _ in enumerate(shards):
        shard_counts.append(min(per_shard, len(sizes) - j * per_shard))
    manifest = {
        "schema_version": schema.SCHEMA_VERSION, "subset": subset, "num_samples": len(sizes),
        "shards": shards, "shard_samples": shard_counts,
        "vertex_histogram": {"edges": [], "counts": []}, "chunk_histogram": counts,
        "prep_config": {"generator": "tests/data/mesh_shards.py"}, "rejected": [],
    }
    (folder / schema.MANIFEST_NAME).write_text(json.dumps(manifest, indent=1))
    return keys


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def write_raw_shard(path: Path, samples: list[dict]) -> None:
    """Write member dicts as-is (bypassing encode_sample's validation) for bad-data tests."""
    with wds.TarWriter(str(path)) as sink:
        for s in samples:
            sink.write(s)


def truncate_file(path: Path, keep_fraction: float) -> None:
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(int(size * keep_fraction))
