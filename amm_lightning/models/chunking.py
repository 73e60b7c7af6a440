"""Trajectory chunking (paper Eq. v_sep) and Time-Dependent Gradient Weighting (TDGW).

A relative trajectory ``traj`` (B, T, N, 3) (frame 0 == 0) is cut into chunks of
``L_C`` frames whose last ``L_S`` frames do not overlap the previous chunk:

    chunk_0 = concat(zeros(L_O), traj[0:L_S])
    chunk_i = traj[(i+1) L_S - L_C : (i+1) L_S]          L_O = L_C - L_S

so chunk i covers global frames [i L_S - L_O, (i+1) L_S).  Decoding blends the
overlap of chunk i (local frames L_S..L_C-1) with chunk i+1 (local 0..L_O-1):

    V[t_ov] = (1 - W(t)) chunk_i[t_ov] + W(t) chunk_{i+1}[t],  W(t) = (t+1)/(L_O+1)

With ``tdgw=False`` (ablation: hard cut) every chunk contributes only its last L_S
frames. Holistic mode (the conference DyMeshVAE, ablation "no chunk") is a single
chunk holding the whole sequence.
"""

from __future__ import annotations

import math

import torch

# The network's chunk (DyMeshVAEConfig.chunk_stride / chunk_size defaults). The shards' chunk,
# data_prep.schema.CHUNK_FRAMES, must equal CHUNK_STRIDE; models/ does not import data_prep,
# so the check sits where shard chunks become the model's frames (amm_lightning/data/collate.py).
CHUNK_STRIDE = 16  # L_S: frames a chunk adds (paper)
CHUNK_SIZE = 24  # L_C: frames a chunk spans, L_O = L_C - L_S overlapping the previous one


def num_chunks_for(num_frames: int, L_S: int = CHUNK_STRIDE) -> int:
    """Chunks of a T-frame sequence, ceil(T / L_S), at least 1 (the model side; a shard's
    meta num_chunks is data_prep.schema.num_chunks, the same count for T >= 1)."""
    return max(1, math.ceil(num_frames / L_S))


def split_chunks(traj: torch.Tensor, L_S: int = CHUNK_STRIDE, L_C: int = CHUNK_SIZE) -> torch.Tensor:
    """(B, T, N, D) -> (B, C, L_C, N, D), C = ceil(T / L_S). T is zero-padded at the end
    to C * L_S frames first (padded frames are masked out of the loss by the caller)."""
    B, T, N, D = traj.shape
    L_O = L_C - L_S
    C = num_chunks_for(T, L_S)
    pad_end = C * L_S - T
    # (B, L_O + C*L_S, N, D): L_O leading zeros, then the (end-padded) sequence
    x = torch.cat([traj.new_zeros(B, L_O, N, D), traj, traj.new_zeros(B, pad_end, N, D)], dim=1)
    # chunk i = x[i*L_S : i*L_S + L_C]
    chunks = x.unfold(1, L_C, L_S)  # (B, C, N, D, L_C)
    return chunks.permute(0, 1, 4, 2, 3).contiguous()  # (B, C, L_C, N, D)


def tdgw_weights(L_O: int = CHUNK_SIZE - CHUNK_STRIDE, device=None, dtype=torch.float32) -> torch.Tensor:
    """W(t) = (t + 1) / (L_O + 1), t = 0..L_O-1 (weight of the succeeding chunk)."""
    t = torch.arange(L_O, device=device, dtype=dtype)
    return (t + 1) / (L_O + 1)


def tdgw_blend(chunks: torch.Tensor, num_frames: int | None = None, tdgw: bool = True,
               L_S: int = CHUNK_STRIDE) -> torch.Tensor:
    """(B, C, L_C, N, D) -> (B, T, N, D). Exact inverse of ``split_chunks`` when the
    chunks agree on their overlaps (blend is computed as a + W (b - a))."""
    B, C, L_C, N, D = chunks.shape
    L_O = L_C - L_S
    T_full = C * L_S
    num_frames = T_full if num_frames is None else num_frames
    # non-overlapping part of every chunk, laid end to end: frames [i L_S, (i+1) L_S)
    out = chunks[:, :, L_O:].reshape(B, T_full, N, D)
    if tdgw and C > 1 and L_O > 0:
        w = tdgw_weights(L_O, device=chunks.device, dtype=chunks.dtype).view(1, 1, L_O, 1, 1)
        prev = chunks[:, :-1, L_C - L_O:]  # (B, C-1, L_O, N, D) tail of chunk i
        nxt = chunks[:, 1:, :L_O]  # (B, C-1, L_O, N, D) head of chunk i+1
        blended = prev + w * (nxt - prev)
        # overlap of chunk i / i+1 sits at global frames [(i+1) L_S - L_O, (i+1) L_S)
        out = out.view(B, C, L_S, N, D)
        out = torch.cat([out[:, :-1, :L_S - L_O], blended], dim=2)
        out = torch.cat([out.reshape(B, (C - 1) * L_S, N, D),
                         chunks[:, -1, L_O:]], dim=1)
    return out[:, :num_frames]


def split_holistic(traj: torch.Tensor, num_frames: int) -> torch.Tensor:
    """Holistic (no chunk) mode: (B, T, N, D) -> (B, 1, num_frames, N, D), end-padded."""
    B, T, N, D = traj.shape
    if T > num_frames:
        raise ValueError(f"holistic model built for {num_frames} frames, got {T}")
    x = torch.cat([traj, traj.new_zeros(B, num_frames - T, N, D)], dim=1)
    return x.unsqueeze(1)


def blend_holistic(chunks: torch.Tensor, num_frames: int) -> torch.Tensor:
    return chunks[:, 0, :num_frames]
