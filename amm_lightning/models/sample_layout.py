"""Per-sample sparse attention layout of PLTA (topology.py's step 2): a sample's vertices
grouped into compact clusters packed into query blocks, each block's keys (the union of its
rows' neighbourhoods) and band codes; and the padding of a plan's blocks into groups of one
shape for the batched kernel (plta.py)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee

from .hop_bands import HopBands


@dataclass
class SampleLayout:
    """Sparse layout of one sample's n slots (local indices 0..n-1). Block i holds the
    attention positions row_ptr[i]:row_ptr[i+1] (clustered rows), its key positions are
    keys[key_ptr[i]:key_ptr[i+1]] (U_i of them, in [0, n_c)) and its (rows x U_i) band codes
    codes[code_ptr[i]:code_ptr[i+1]] (row-major)."""

    n: int
    order: torch.Tensor  # (n_c,) long, local slot of each attention position
    self_rows: torch.Tensor  # (n - n_c,) long, local slots that attend to themselves only
    row_ptr: tuple  # (nb + 1,) int
    keys: torch.Tensor  # (sum U_i,) long
    key_ptr: tuple  # (nb + 1,) int
    codes: torch.Tensor  # (sum rows_i x U_i,) uint8
    code_ptr: tuple  # (nb + 1,) int
    work: int  # sum of block rows x keys (score entries per head)

    @property
    def nbytes(self) -> int:
        # codes (uint8) + room for one float32 bias per code (what a plan derives from them)
        return 8 * (self.order.numel() + self.self_rows.numel() + self.keys.numel()) + 5 * self.codes.numel()


def _csr_gather(indptr: np.ndarray, rows: np.ndarray):
    """Concatenated CSR ranges of ``rows``: (positions into indices, local row id)."""
    starts, ends = indptr[rows], indptr[rows + 1]
    cnt = ends - starts
    tot = int(cnt.sum())
    pos = np.repeat(starts - (np.cumsum(cnt) - cnt), cnt) + np.arange(tot)
    return pos, np.repeat(np.arange(rows.size), cnt)


def ptr_of(sizes) -> tuple:
    return tuple(int(x) for x in np.concatenate([[0], np.cumsum(np.asarray(sizes, np.int64))]))


def build_sample_layout(hop: HopBands, valid: np.ndarray | None = None, block_size: int = 128,
                        skip_far: bool = True) -> SampleLayout:
    """hop: bands of ONE sample (n nodes, local indices); valid (n,) bool (None = all)."""
    n = hop.num_nodes
    FAR = hop.l_hop + 1
    indptr = hop.indptr.cpu().numpy()
    indices = hop.indices.cpu().numpy()
    band = hop.band.cpu().numpy()
    dist = hop.dist.cpu().numpy() if hop.dist is not None else band  # band order if no exact distance
    rowlen = np.diff(indptr)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    # rows attending to themselves only: padding always; isolated real vertices when far
    # pairs are skipped (their other keys would all be FAR)
    self_only = ~valid | ((rowlen <= 1) if skip_far else False)
    # seeds in RCM order of the 1-ring graph, so successive clusters grow along a front
    rows_all = np.repeat(np.arange(n), rowlen)
    ring = dist <= 1
    A1 = csr_matrix((np.ones(int(ring.sum()), np.int8), (rows_all[ring], indices[ring])), shape=(n, n))
    seeds = reverse_cuthill_mckee(A1, symmetric_mode=True).astype(np.int64)
    assigned = self_only.copy()
    clusters = []
    for s in seeds:
        if assigned[s]:
            continue
        nb = indices[indptr[s]:indptr[s + 1]]  # includes s (distance 0)
        free = ~assigned[nb]
        cand, d = nb[free], dist[indptr[s]:indptr[s + 1]][free]
        take = cand[np.argsort(d, kind="stable")[:block_size]]  # nearest unassigned first
        assigned[take] = True
        clusters.append(take)
    # pack consecutive clusters (small components, fragments) into blocks of <= block_size rows
    groups, cur, size = [], [], 0
    for c in clusters:
        if size and size + c.size > block_size:
            groups.append(np.concatenate(cur))
            cur, size = [], 0
        cur.append(c)
        size += c.size
    if cur:
        groups.append(np.concatenate(cur))
    order = np.concatenate(groups) if groups else np.zeros(0, np.int64)
    n_c = order.size
    pos_of = np.full(n, -1, np.int64)
    pos_of[order] = np.arange(n_c)
    keys_parts, code_parts = [], []
    for g in groups:
        p, lrow = _csr_gather(indptr, g)
        cols = pos_of[indices[p]]
        ok = cols >= 0  # neighbours that are attention rows (skip padding when skip_far=False)
        cols, lrow, bnd = cols[ok], lrow[ok], band[p][ok]
        keys = np.unique(cols) if skip_far else np.arange(n_c)
        codes = np.full((g.size, keys.size), FAR, np.uint8)
        codes[lrow, np.searchsorted(keys, cols)] = bnd
        keys_parts.append(keys)
        code_parts.append(codes.reshape(-1))
    cat = lambda parts, dt: torch.from_numpy(np.concatenate(parts) if parts else np.zeros(0, dt))  # noqa: E731
    return SampleLayout(n, torch.from_numpy(order), torch.from_numpy(np.flatnonzero(self_only)),
                        ptr_of([g.size for g in groups]), cat(keys_parts, np.int64), ptr_of([k.size for k in keys_parts]),
                        cat(code_parts, np.uint8), ptr_of([c.size for c in code_parts]),
                        int(sum(c.size for c in code_parts)))



@dataclass
class BlockGroup:
    """G sparse blocks padded to one shape (TopologyPlan.block_groups)."""

    rows: torch.Tensor  # (G, R) long attention positions (padding repeats the block's first row)
    keys: torch.Tensor  # (G, U) long key positions (padding repeats the block's first key)
    codes: torch.Tensor  # (G, R, U) uint8 band codes; padded keys get the forbidden code
    row_mask: torch.Tensor  # (G, R) bool, real rows
    real: torch.Tensor  # (n,) long, flat indices into G * R of the real rows
    real_rows: torch.Tensor  # (n,) long, their attention positions


def pad_block_groups(plan, max_blocks: int, max_elems: int) -> list[BlockGroup]:
    """A sparse TopologyPlan's blocks in groups of <= ``max_blocks`` padded to one (G, R, U)
    shape, blocks of similar key counts together; a group stays under ``max_elems``."""
    if plan.mode != "sparse" or plan.num_blocks == 0:
        return []
    rp, kp, cp = (np.asarray(plan.row_ptr, np.int64), np.asarray(plan.key_ptr, np.int64),
                  np.asarray(plan.code_ptr, np.int64))
    rows, nkeys = np.diff(rp), np.diff(kp)
    keys, codes = plan.keys.cpu().numpy(), plan.codes.cpu().numpy()
    forbidden = plan.l_hop + 2  # bias table: bands 0..L_hop, FAR, then -inf
    groups, cur = [], []
    for i in np.argsort(nkeys, kind="stable"):  # similar key counts share a group: little padding
        if cur:
            G, R, U = len(cur) + 1, max(int(rows[cur].max()), int(rows[i])), int(nkeys[i])
            # bias (G, R, U) + gathered keys and values (G, U, 2 x 256) at PLTA's width
            if G > max_blocks or G * U * (R + 512) > max_elems:
                groups.append(cur)
                cur = []
        cur.append(int(i))
    if cur:
        groups.append(cur)
    out = []
    for g in groups:
        G, R, U = len(g), int(rows[g].max()), int(nkeys[g].max())
        ridx, kidx = np.empty((G, R), np.int64), np.empty((G, U), np.int64)
        cg = np.full((G, R, U), forbidden, np.uint8)
        real = np.zeros((G, R), bool)
        for j, i in enumerate(g):
            r, u = int(rows[i]), int(nkeys[i])
            ridx[j, :r], ridx[j, r:] = np.arange(rp[i], rp[i + 1]), rp[i]
            kidx[j, :u], kidx[j, u:] = keys[kp[i]:kp[i + 1]], keys[kp[i]]
            c = codes[cp[i]:cp[i + 1]].reshape(r, u)
            cg[j, :r, :u], cg[j, r:, :u] = c, c[0]
            real[j, :r] = True
        flat = real.reshape(-1)
        out.append(BlockGroup(torch.from_numpy(ridx), torch.from_numpy(kidx), torch.from_numpy(cg),
                              torch.from_numpy(real), torch.from_numpy(np.flatnonzero(flat)),
                              torch.from_numpy(ridx.reshape(-1)[flat])))
    if plan.device.type != "cpu":
        out = [BlockGroup(*(getattr(bg, f.name).to(plan.device) for f in fields(bg))) for bg in out]
    return out
