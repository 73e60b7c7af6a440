"""Helpers shared by the model tests (imported as a plain module: pytest puts this folder on sys.path)."""

import numpy as np
import torch

from amm_lightning.data.collate import LoaderSample, collate_samples
from data_prep.schema import CHUNK_FRAMES


def make_batch(meshes, T=16, seed=0):
    """Rest meshes with smooth random trajectories, batched by the loader's own collate
    (amm_lightning/data/collate.py, the batch contract). T: a multiple of 16 frames."""
    if T % CHUNK_FRAMES:
        raise ValueError(f"T={T} is not a whole number of {CHUNK_FRAMES}-frame chunks")
    g = torch.Generator().manual_seed(seed)
    samples = []
    for b, m in enumerate(meshes):
        n = len(m["v"])
        v0 = torch.from_numpy(m["v"])
        t = torch.linspace(0, 1, T)[:, None, None]
        w = torch.randn(1, n, 3, generator=g) * 0.05
        phase = v0.sum(-1, keepdim=True)
        verts = v0 + torch.sin(3 * t + phase) * w - torch.sin(phase) * w  # (T, n, 3), frame 0 == rest pose
        samples.append(LoaderSample(key=f"mesh{b}", vertices=verts.numpy().astype(np.float32), faces=m["f"],
                                    edges=m["edges"], normals=m["normals"], caption="",
                                    center=np.zeros(3, np.float32), scale=1.0, num_chunks=T // CHUNK_FRAMES))
    return collate_samples(samples)


def randomize_zero_init(net, std=0.05, seed=123):
    """Give the zero-initialised layers (head, residual output projections) random weights,
    so that tests comparing two code paths compare non-trivial outputs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for lin in net.zero_init_layers():
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * std)
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * std)
    return net
