"""Shared pieces of the module tests: batches built from small meshes by the loader's own
collate function (docs/CONTRACTS.md format), a list-backed datamodule, and a tiny
stand-in net with the DyMeshVAEFlex interface (used where a test is about the
LightningModule, not the network)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import lightning.pytorch as pl
import numpy as np
import torch
from torch import nn

from amm_lightning.data.collate import LoaderSample, collate_samples
from amm_lightning.geometry import one_ring_edges, vertex_normals_np

CHUNK = 16
# the decoder options +experiment=vae_demo trains with (MLS head, chunk role, slow trajectory bands)
DEMO_DECODER = dict(mls_head=True, chunk_role=True, traj_bands=2, traj_freq=0.25)


def rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid_animation(v0: np.ndarray, frames: int, turn: float = 0.6, shift: float = 0.1) -> np.ndarray:
    """(T, N, 3): v0 turning about z and sliding along x, frame 0 == v0."""
    out = []
    for t in range(frames):
        a = turn * t / max(1, frames - 1)
        out.append(v0 @ rotation_z(a).T + np.array([shift * t / max(1, frames - 1), 0.0, 0.0]))
    return np.stack(out).astype(np.float32)


def collate(samples: list[tuple[np.ndarray, np.ndarray]], num_chunks: int | None = None) -> dict:
    """samples: (vertices (t, n, 3), faces (m, 3)) -> the loader's batch dict, built by the
    real collate function (amm_lightning.data.collate) from LoaderSamples with 1-ring edges
    and frame-0 normals, as the loader workers make them."""
    chunks = num_chunks or max(math.ceil(v.shape[0] / CHUNK) for v, _ in samples)
    loader_samples = [
        LoaderSample(key=f"sample{b}", vertices=v, faces=f, edges=one_ring_edges(f, v.shape[1]),
                     normals=vertex_normals_np(v[0], f), caption="a shape turning",
                     center=np.zeros(3, np.float32), scale=1.0, num_chunks=chunks)
        for b, (v, f) in enumerate(samples)
    ]
    return collate_samples(loader_samples)


def small_meshes():
    """Two little closed meshes of different sizes (trimesh primitives), unit-cube scaled."""
    import trimesh

    a = trimesh.creation.icosphere(subdivisions=1, radius=0.35)  # 42 vertices
    b = trimesh.creation.box(extents=(0.5, 0.3, 0.4))  # 8 vertices
    return [(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)) for m in (a, b)]


def padded_batch(frames=(16, 11), num_chunks: int | None = None) -> dict:
    """Mixed sizes: sample 0 the sphere with frames[0] frames, sample 1 the box with
    frames[1] frames, so both vertex and frame padding occur."""
    samples = []
    for (v0, f), t in zip(small_meshes(), frames):
        samples.append((rigid_animation(v0, t), f))
    return collate(samples, num_chunks)


def _identity(x):
    return x


class ListDataModule(pl.LightningDataModule):
    """Serves fixed lists of ready batches (batch_size=None: each item is a batch)."""

    def __init__(self, train: list[dict], val: list[dict] | None = None):
        super().__init__()
        self.train, self.val = train, val if val is not None else train

    def _loader(self, items):
        return torch.utils.data.DataLoader(items, batch_size=None, shuffle=False, collate_fn=_identity)

    def train_dataloader(self):
        return self._loader(self.train)

    def val_dataloader(self):
        return self._loader(self.val)

    def test_dataloader(self):
        return self._loader(self.val)


class PerRankDataModule(ListDataModule):
    """Rank r trains on train[r] and validates on val[r] (each a list of batches):
    different ranks see different frame counts, meshes and, if wanted, a broken batch."""

    def __init__(self, train: list[list[dict]], val: list[list[dict]]):
        super().__init__(train, val)

    def train_dataloader(self):
        return self._loader(self.train[self.trainer.global_rank])

    def val_dataloader(self):
        return self._loader(self.val[self.trainer.global_rank])


@dataclass
class StandInOutput:
    traj_rec: torch.Tensor
    vertices_rec: torch.Tensor
    mu: torch.Tensor
    logvar: torch.Tensor
    z: torch.Tensor
    v0_latent: torch.Tensor
    token_mask: torch.Tensor
    chunk_mask: torch.Tensor


class StandInVAE(nn.Module):
    """Tiny net with the DyMeshVAEFlex call signature and outputs: per-vertex MLPs,
    attention pooling into a few tokens, a diagonal-Gaussian trajectory latent, and a
    decoder where every vertex attends to the tokens. Not the paper's model."""

    def __init__(self, width: int = 32, latent_dim: int = 8, num_tokens: int = 4):
        super().__init__()
        self.latent_dim = latent_dim
        self.vertex_in = nn.Sequential(nn.Linear(3, width), nn.GELU(), nn.Linear(width, width))
        self.traj_in = nn.Sequential(nn.Linear(3 * CHUNK, width), nn.GELU(), nn.Linear(width, width))
        self.queries = nn.Parameter(torch.randn(num_tokens, width) / math.sqrt(width))
        self.to_v0 = nn.Linear(width, latent_dim)
        self.to_mu = nn.Linear(width, latent_dim)
        self.to_logvar = nn.Linear(width, latent_dim)
        self.key_from_v0 = nn.Linear(latent_dim, width)
        self.value_from_z = nn.Linear(latent_dim, width)
        self.head = nn.Sequential(nn.GELU(), nn.Linear(width, 3 * CHUNK))

    def forward(self, vertices, vertex_mask, edge_index, normals=None, frame_mask=None, sample_posterior=True,
                faces=None, hop=None):
        del normals, faces, hop  # the stand-in uses positions only
        B, T, N, _ = vertices.shape
        C = T // CHUNK
        v0 = vertices[:, 0]
        traj = vertices - v0[:, None]
        fv = self.vertex_in(v0)  # (B, N, W)
        ft = self.traj_in(traj.reshape(B, C, CHUNK, N, 3).permute(0, 1, 3, 2, 4).reshape(B, C, N, 3 * CHUNK))
        scores = torch.einsum("qw,bnw->bqn", self.queries, fv).masked_fill(~vertex_mask[:, None, :], -1e4)
        pool = scores.softmax(dim=-1)  # (B, n, N)
        tok_v = pool @ fv
        tok_t = torch.einsum("bqn,bcnw->bcqw", pool, ft)
        v0_latent = self.to_v0(tok_v)
        mu, logvar = self.to_mu(tok_t), self.to_logvar(tok_t).clamp(-30, 20)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if sample_posterior else mu
        attn = torch.einsum("bnw,bqw->bnq", fv, self.key_from_v0(v0_latent)).softmax(dim=-1)  # (B, N, n)
        h = torch.einsum("bnq,bcqw->bcnw", attn, self.value_from_z(z)) + fv[:, None]
        offs = self.head(h).reshape(B, C, N, CHUNK, 3).permute(0, 1, 3, 2, 4).reshape(B, T, N, 3)
        chunk_mask = (frame_mask if frame_mask is not None else torch.ones(B, T, dtype=torch.bool,
                      device=vertices.device)).reshape(B, C, CHUNK).any(dim=-1)  # (B, C)
        return StandInOutput(offs, v0[:, None] + offs, mu, logvar, z, v0_latent,
                             torch.ones(B, mu.shape[2], dtype=torch.bool, device=mu.device), chunk_mask)

