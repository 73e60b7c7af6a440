"""Topology planning of PLTA attention: everything the attention needs from the mesh graph
and the padded batch layout, computed apart from the network (it depends on no weight).

    plan = plan_topology(edge_index, B * N, l_hop, vertex_mask)   # -> TopologyPlan
    out = net(vertices, vertex_mask, edge_index, plan=plan)      # net builds one if none given

A plan is made of
  1. hop bands of the 1-ring graph (paper Eq. hop_band; hop_bands.py, truncated BFS);
  2. per sample, a sparse layout (sample_layout.py): vertices grouped into compact clusters (greedy balls of
     nearest unassigned vertices, seeds in reverse Cuthill-McKee order) packed into query
     blocks of <= ``block_size`` rows; a block attends to the union of its rows'
     <= 2^L_hop-hop neighbourhoods only (far pairs have weight eps / sum ~ 1e-9 relative).
     Compact blocks keep that union small (~1.5x one neighbourhood instead of a stripe of
     the mesh). Rows that only have themselves (padding, isolated vertices) are not
     attended at all. With ``skip_far=False`` a block attends to all real vertices of its
     sample: the exact formula in O(block x N) memory;
  3. the mode: "dense" (one (B, N, N) bias, one fused SDPA call) or "sparse" (the block
     layout, plta.py's kernel), chosen by ``select_plan`` by measured time within a
     memory budget (``prefers_dense``).

Band codes: l <= L_hop for Band_l, FAR = L_hop + 1 for pairs of one sample beyond 2^L_hop
hops (bias log eps); pairs that must never attend (padding, other samples) get -inf.

A TopologyPlan holds tensors, ints, strings and int tuples only (no closures, no objects):
it pickles, so DataLoader workers can build it next to the batch (key "topology_plan",
docs/CONTRACTS.md) and it crosses the worker boundary like the batch's tensors;
``plan.to(device)`` moves it (Lightning calls ``.to`` on what a batch holds). Per-sample
analysis is cached in TOPOLOGY_CACHE (per process: every loader worker has its own) keyed
by a digest of the sample's edge list, so a topology is analysed once per process,
whatever batch it lands in.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from ..utils.lru import LRUCache
from .hop_bands import HopBands, hop_bands
from .sample_layout import BlockGroup, SampleLayout, build_sample_layout, pad_block_groups

MODES = ("auto", "dense", "sparse", "flex")


# ------------------------------------------------------------------ batch plan
@dataclass
class TopologyPlan:
    """What PLTA attention needs from a batch's topology, for one padded (B, N) layout.

    dense: ``dense_flat``/``dense_band`` list every band pair (index b*N*N + i*N + j and its
    band); everything else of a sample is FAR, pairs with a padding end are forbidden.
    sparse: attention position p holds flattened slot perm[p]; positions < self_start are
    grouped into blocks (same layout as SampleLayout, positions global); positions >=
    self_start attend to themselves only."""

    mode: str  # "dense" | "sparse" | "flex" (the dense pair list, run by FlexAttention)
    B: int
    N: int
    l_hop: int
    skip_far: bool
    vertex_mask: torch.Tensor  # (B, N) bool, the layout this plan was made for
    dense_flat: torch.Tensor | None = None  # (P,) long
    dense_band: torch.Tensor | None = None  # (P,) uint8
    perm: torch.Tensor | None = None  # (B*N,) long
    inv_perm: torch.Tensor | None = None  # (B*N,) long
    self_start: int = 0
    row_ptr: tuple = ()  # (nb + 1,) int
    keys: torch.Tensor | None = None  # (sum U_i,) long key positions
    key_ptr: tuple = ()
    codes: torch.Tensor | None = None  # (sum rows_i x U_i,) uint8
    code_ptr: tuple = ()

    @property
    def far_code(self) -> int:
        return self.l_hop + 1

    @property
    def num_blocks(self) -> int:
        return max(0, len(self.row_ptr) - 1)

    @property
    def work(self) -> int:
        """Score entries per head: sparse sum of block rows x keys, dense B N^2."""
        return int(self.codes.numel()) if self.mode == "sparse" else self.B * self.N * self.N

    @property
    def device(self) -> torch.device:
        return self.vertex_mask.device

    def to(self, device, non_blocking: bool = False) -> "TopologyPlan":
        device = torch.device(device)
        if self.vertex_mask.device == device:
            return self
        moved = {f.name: getattr(self, f.name).to(device, non_blocking=non_blocking)
                 for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}
        return replace(self, **moved)

    def check(self, vertex_mask: torch.Tensor, l_hop: int) -> None:
        """A plan given to a network must be the one for this batch and this network."""
        if self.l_hop != l_hop:
            raise ValueError(f"topology plan was built with l_hop={self.l_hop}, the network needs l_hop={l_hop} "
                             f"(build plans with plan_topology(..., **net.plan_options()))")
        if tuple(vertex_mask.shape) != (self.B, self.N) or not torch.equal(
                self.vertex_mask.cpu(), vertex_mask.detach().cpu()):
            raise ValueError(f"topology plan was built for another batch layout ({self.B} x {self.N} slots, "
                             f"vertex_mask differs from the batch's {tuple(vertex_mask.shape)})")

    def cached(self, key, make):
        """make() memoised under ``key`` for the life of this plan (None: not cached). Bias
        maps of a constant band-weight table are shared by every PLTA layer of a forward."""
        if key is None:
            return make()
        cache = self.__dict__.setdefault("_derived", {})
        if key not in cache:
            if len(cache) >= 8:  # a few entries per distinct table (per layer at most)
                cache.clear()
            cache[key] = make()
        return cache[key]

    def block_groups(self, max_blocks: int = 4, max_elems: int = 1 << 24) -> list["BlockGroup"]:
        """The sparse blocks as a few uniform batches (the sparse kernel, plta.py): blocks
        sorted by key count and packed, at most ``max_blocks`` per group and about
        ``max_elems`` entries of bias + gathered keys/values, each padded to one
        (G, R, U) shape. Padded rows repeat their block's first row (same scores, output
        dropped); padded keys repeat its first key with the forbidden code (weight 0)."""
        return self.cached(("groups", max_blocks, max_elems), lambda: pad_block_groups(self, max_blocks, max_elems))

    def __getstate__(self):  # derived tensors are not part of the plan
        return {k: v for k, v in self.__dict__.items() if k != "_derived"}

    def dense_bias(self, table: torch.Tensor, key=None) -> torch.Tensor:
        """(B, N, N) float bias: table[FAR] for far pairs, -inf for pairs with a padding end,
        table[band] on band pairs (``key``: cache key of a constant table, see ``cached``)."""

        def make():
            B, N = self.B, self.N
            far = torch.full((B, N, N), float(table[self.far_code].detach()), dtype=table.dtype, device=table.device)
            vm = self.vertex_mask.cpu()
            nv = vm.sum(1)
            if bool((vm == (torch.arange(N)[None] < nv[:, None])).all()):  # collate's layout: padding at the end
                for b, n in enumerate(nv.tolist()):
                    if n < N:
                        far[b, n:] = float("-inf")
                        far[b, :, n:] = float("-inf")
            else:
                vm = self.vertex_mask.to(table.device)
                far.masked_fill_(~(vm[:, :, None] & vm[:, None, :]), float("-inf"))
            vals = table[self.dense_band.to(table.device).long()]
            if not table.requires_grad:
                far.view(-1)[self.dense_flat.to(table.device)] = vals
                return far
            return far.view(-1).index_put((self.dense_flat.to(table.device),), vals).view(B, N, N)

        return self.cached(None if key is None else ("dense",) + key, make)

    def dense_codes(self) -> torch.Tensor:
        """(B, N, N) uint8 band code of every pair (dense / flex plans): band l <= L_hop, FAR
        for the other pairs of a sample, FORBIDDEN (L_hop + 2) for pairs with a padding end;
        padding rows keep their diagonal (band 0). 1 byte per pair, 4x less than the bias."""

        def make():
            B, N = self.B, self.N
            vm = self.vertex_mask
            codes = torch.full((B, N, N), self.far_code, dtype=torch.uint8, device=vm.device)
            codes.masked_fill_(~(vm[:, :, None] & vm[:, None, :]), self.far_code + 1)
            codes.view(-1)[self.dense_flat.to(vm.device)] = self.dense_band.to(vm.device)
            return codes

        return self.cached(("codes",), make)


def _batch_mask_check(vertex_mask: torch.Tensor, num_slots: int) -> None:
    if vertex_mask.dim() != 2 or vertex_mask.dtype != torch.bool:
        raise ValueError(f"vertex_mask must be (B, N) bool, got {tuple(vertex_mask.shape)} {vertex_mask.dtype}")
    if vertex_mask.numel() != int(num_slots):
        raise ValueError(f"num_slots={num_slots} but vertex_mask is {tuple(vertex_mask.shape)} "
                         f"(num_slots must be B * N of the padded batch)")


def split_hop(hop: HopBands, B: int, N: int) -> list[HopBands]:
    """Batch bands over B*N flattened slots -> B per-sample bands (local indices)."""
    out = []
    for b in range(B):
        p0, p1 = int(hop.indptr[b * N]), int(hop.indptr[(b + 1) * N])
        d = None if hop.dist is None else hop.dist[p0:p1]
        out.append(HopBands(hop.indptr[b * N:(b + 1) * N + 1] - p0, hop.indices[p0:p1] - b * N,
                            hop.band[p0:p1], N, hop.l_hop, d))
    return out


def concat_hops(hops: list[HopBands], N: int) -> HopBands:
    """Per-sample bands (n_b <= N nodes each) -> bands of the flattened (B*N) padded batch;
    padding slots get themselves only (band 0)."""
    ptrs, idx, bands, dists, off = [torch.zeros(1, dtype=torch.long)], [], [], [], 0
    for b, h in enumerate(hops):
        pad = N - h.num_nodes
        counts = torch.cat([h.indptr[1:] - h.indptr[:-1], torch.ones(pad, dtype=torch.long)])
        ptrs.append(off + counts.cumsum(0))
        off += int(counts.sum())
        idx += [h.indices + b * N, torch.arange(h.num_nodes, N) + b * N]
        bands += [h.band, torch.zeros(pad, dtype=torch.uint8)]
        dists += [h.dist if h.dist is not None else h.band, torch.zeros(pad, dtype=torch.uint8)]
    return HopBands(torch.cat(ptrs), torch.cat(idx), torch.cat(bands), len(hops) * N, hops[0].l_hop,
                    torch.cat(dists))


def assemble_sparse(layouts: list[SampleLayout], vertex_mask: torch.Tensor, l_hop: int,
                    skip_far: bool) -> TopologyPlan:
    """Per-sample layouts (sample b owns slots b*N .. b*N + layouts[b].n - 1) -> batch plan (CPU)."""
    B, N = vertex_mask.shape
    perm, self_parts, keys, rows, kp, cp, pos = [], [], [], [0], [0], [0], 0
    for b, lay in enumerate(layouts):
        perm.append(lay.order + b * N)
        keys.append(lay.keys + pos)
        rows += [pos + r for r in lay.row_ptr[1:]]
        kp += [kp[-1] - lay.key_ptr[0] + k for k in lay.key_ptr[1:]]
        cp += [cp[-1] - lay.code_ptr[0] + c for c in lay.code_ptr[1:]]
        pos += lay.order.numel()
        self_parts += [lay.self_rows + b * N, torch.arange(lay.n, N) + b * N]
    perm = torch.cat(perm + self_parts)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.numel())
    codes = torch.cat([lay.codes for lay in layouts]) if layouts else torch.zeros(0, dtype=torch.uint8)
    return TopologyPlan("sparse", B, N, l_hop, skip_far, vertex_mask.cpu(), perm=perm, inv_perm=inv, self_start=pos,
                        row_ptr=tuple(rows), keys=torch.cat(keys), key_ptr=tuple(kp), codes=codes, code_ptr=tuple(cp))


def build_dense_plan(hop: HopBands, vertex_mask: torch.Tensor, skip_far: bool = True) -> TopologyPlan:
    """hop: bands over the flattened (B*N) slots -> dense plan (on hop's device)."""
    B, N = vertex_mask.shape
    rows = hop.rows()
    b = rows // N
    flat = rows * N + (hop.indices - b * N)  # == b*N*N + i*N + j
    return TopologyPlan("dense", B, N, hop.l_hop, skip_far, vertex_mask.to(flat.device), dense_flat=flat,
                        dense_band=hop.band)


# The "auto" policy, by measured time and a memory budget. One PLTA block fwd + bwd, width
# 256, CPU, 2 threads, interleaved runs on a quiet VM (GEMM ~300 GFLOPS): N = 4096 B = 2
# (sparse work 0.28 of dense): sparse 0.53 s, dense 0.71 s; N = 8192 B = 1 (work 0.16):
# sparse 0.55 s, dense 1.10 s. A block-sparse score entry costs ~2.7-3.2 dense fused-SDPA
# entries, so dense wins once the sparse work exceeds ~0.35 of dense. (Under heavy CPU
# contention, load 6-12 on 2 cores, the many small sparse ops suffered more and dense was
# ~1.8x faster at both sizes: do not tune this on a loaded machine.) The (B, N, N) bias
# must also fit DENSE_MAX_ELEMS (2^25: N = 4096 at B = 2, 128 MiB fp32).
DENSE_WORK_RATIO = 0.35
DENSE_MAX_ELEMS = 1 << 25


def prefers_dense(B: int, N: int, sparse_work: int, dense_max_elems: int = DENSE_MAX_ELEMS,
                  dense_work_ratio: float = DENSE_WORK_RATIO) -> bool:
    """The "auto" choice for a (B, N) layout whose sparse layout has ``sparse_work`` entries."""
    return B * N * N <= dense_max_elems and sparse_work > dense_work_ratio * B * N * N


def select_plan(vertex_mask: torch.Tensor, l_hop: int, mode: str, skip_far: bool, dense_max_elems: int,
                sample_layouts, dense_plan, dense_work_ratio: float = DENSE_WORK_RATIO,
                dense_cheap: bool = True) -> TopologyPlan:
    """The mode policy. ``sample_layouts()`` -> per-sample SampleLayouts, ``dense_plan()``
    -> the batch's dense plan; each is only called when needed. "auto": dense when
    ``prefers_dense`` (always within the memory budget when far pairs are not skipped:
    sparse then does dense work the slow way); ``dense_cheap=False`` (dense_plan would
    have to run a BFS again) keeps "auto" sparse."""
    B, N = vertex_mask.shape
    if mode not in MODES:
        raise ValueError(f"PLTA mode must be one of {MODES}, got {mode!r}")
    dense_ok = mode == "auto" and dense_cheap and B * N * N <= dense_max_elems
    if mode == "flex":  # the dense pair list; FlexAttention skips the empty tiles itself
        return replace(dense_plan(), mode="flex")
    if mode == "dense" or (dense_ok and not skip_far):
        return dense_plan()
    layouts = sample_layouts()
    if dense_ok and prefers_dense(B, N, sum(lay.work for lay in layouts), dense_max_elems, dense_work_ratio):
        return dense_plan()
    return assemble_sparse(layouts, vertex_mask, l_hop, skip_far)


def build_plan(hop: HopBands, vertex_mask: torch.Tensor, mode: str = "auto", block_size: int = 128,
               skip_far: bool = True, dense_max_elems: int = DENSE_MAX_ELEMS,
               dense_work_ratio: float = DENSE_WORK_RATIO) -> TopologyPlan:
    """Plan from precomputed bands over the flattened (B*N) slots; vertex_mask (B, N) bool.
    Uncached (the ``hop=`` path of the network); the plan lives on vertex_mask's device."""
    B, N = vertex_mask.shape
    hop = hop.to("cpu")

    def sample_layouts():
        vm = vertex_mask.cpu().numpy()
        return [build_sample_layout(h, vm[b], block_size, skip_far) for b, h in enumerate(split_hop(hop, B, N))]

    plan = select_plan(vertex_mask.cpu(), hop.l_hop, mode, skip_far, dense_max_elems, sample_layouts,
                       lambda: build_dense_plan(hop, vertex_mask.cpu(), skip_far), dense_work_ratio)
    return plan.to(vertex_mask.device)


# ------------------------------------------------------------------ cached per-sample planning
TOPOLOGY_CACHE = LRUCache(1 << 30, cost=lambda entry: entry.nbytes)


@dataclass
class DensePairs:
    """Band pairs of one sample in COO form (local indices): what a dense plan needs."""

    rows: torch.Tensor  # (P,) int32
    cols: torch.Tensor  # (P,) int32
    band: torch.Tensor  # (P,) uint8

    @classmethod
    def from_hop(cls, hop: HopBands) -> "DensePairs":
        return cls(hop.rows().to(torch.int32), hop.indices.to(torch.int32), hop.band)

    @property
    def nbytes(self) -> int:
        return 9 * self.band.numel()


def dense_plan_from_pairs(pairs: list[DensePairs], vertex_mask: torch.Tensor, l_hop: int,
                          skip_far: bool = True) -> TopologyPlan:
    """Per-sample band pairs (sample b: slots 0..n_b-1 real) -> the batch's dense plan (CPU);
    padding slots get their diagonal (band 0) only."""
    B, N = vertex_mask.shape
    flat, band = [], []
    for b, pr in enumerate(pairs):
        n = int(vertex_mask[b].sum())
        pad = torch.arange(n, N, dtype=torch.long)
        flat += [b * N * N + pr.rows.long() * N + pr.cols.long(), b * N * N + pad * (N + 1)]
        band += [pr.band, torch.zeros(N - n, dtype=torch.uint8)]
    return TopologyPlan("dense", B, N, l_hop, skip_far, vertex_mask.cpu(), dense_flat=torch.cat(flat),
                        dense_band=torch.cat(band))


@dataclass
class _CacheEntry:
    pairs: DensePairs | None  # kept only while a dense plan could still use them
    layout: SampleLayout

    @property
    def nbytes(self) -> int:
        return (self.pairs.nbytes if self.pairs is not None else 0) + self.layout.nbytes


def edge_digest(edges: np.ndarray, num_nodes: int) -> str:
    """Cheap topology key of one sample's (local) edge list."""
    e = np.ascontiguousarray(edges, dtype=np.int64)
    return hashlib.blake2b(e.tobytes(), digest_size=16).hexdigest() + f":{int(num_nodes)}:{e.shape[-1]}"


def split_batch_edges(edge_index: torch.Tensor, num_valid: list[int], N: int) -> list[np.ndarray]:
    """Flattened batch edge list (sorted by source, CONTRACTS) -> per-sample local (2, E_b) arrays."""
    e = np.asarray(edge_index.detach().cpu() if isinstance(edge_index, torch.Tensor) else edge_index)
    e = e.astype(np.int64).reshape(2, -1)
    if e.shape[1] > 1 and np.any(e[0, 1:] < e[0, :-1]):
        e = e[:, np.argsort(e[0], kind="stable")]
    bounds = np.searchsorted(e[0], np.arange(len(num_valid) + 1) * N)
    out = [e[:, bounds[b]:bounds[b + 1]] - b * N for b in range(len(num_valid))]
    for b, eb in enumerate(out):
        if eb.size and (eb.min() < 0 or eb.max() >= num_valid[b]):
            bad = int(eb.max()) if eb.max() >= num_valid[b] else int(eb.min())
            raise ValueError(f"edge_index of sample {b} references vertex slot {bad}, outside its "
                             f"{num_valid[b]} valid vertices (edges must stay within a sample's "
                             f"real vertices; padding has none)")
    return out


def plan_topology(edge_index, num_slots: int, l_hop: int, vertex_mask: torch.Tensor | None = None, *,
                  mode: str = "auto", block_size: int = 128, skip_far: bool = True,
                  dense_max_elems: int = DENSE_MAX_ELEMS, cache: LRUCache | None = TOPOLOGY_CACHE) -> TopologyPlan:
    """edge_index (2, E) over the flattened padded batch (slot b*N + i, both directions,
    sorted by source as collate writes it), num_slots = B*N, vertex_mask (B, N) bool
    (None: one sample whose num_slots vertices are all real). Keyword defaults are the
    network's (``DyMeshVAEFlex.plan_options()`` gives a network's values).

    Samples whose real vertices are a prefix of their slots (collate's layout) are analysed
    one by one through ``cache``; any other mask is planned on the batch graph uncached.
    The plan lives on vertex_mask's device."""
    if vertex_mask is None:
        vertex_mask = torch.ones(1, int(num_slots), dtype=torch.bool)
    _batch_mask_check(vertex_mask, num_slots)
    if mode not in MODES:
        raise ValueError(f"PLTA mode must be one of {MODES}, got {mode!r}")
    B, N = vertex_mask.shape
    vm = vertex_mask.detach().cpu()
    nv = vm.sum(1)
    prefix = bool((vm == (torch.arange(N)[None] < nv[:, None])).all())
    if not prefix or cache is None or not cache.enabled:
        e = edge_index if isinstance(edge_index, torch.Tensor) else torch.as_tensor(np.asarray(edge_index))
        return build_plan(hop_bands(e.cpu(), B * N, l_hop), vertex_mask, mode, block_size, skip_far,
                          dense_max_elems)
    nv = nv.tolist()
    edges = split_batch_edges(edge_index, nv, N)
    entries = []
    for b, e in enumerate(edges):
        key = (edge_digest(e, nv[b]), l_hop, block_size, skip_far)
        ent = cache.get(key)
        if ent is None:
            h = hop_bands(e, nv[b], l_hop)
            lay = build_sample_layout(h, None, block_size, skip_far)
            # the bands are only needed again by a dense plan: keep them for meshes that
            # would be dense on their own
            keep = mode in ("dense", "flex") or (mode == "auto" and prefers_dense(1, nv[b], lay.work, dense_max_elems))
            ent = _CacheEntry(DensePairs.from_hop(h) if keep else None, lay)
            cache.put(key, ent)
        entries.append(ent)

    def dense_plan():  # pairs dropped from the cache are recomputed (an explicit "dense" only)
        pairs = [e.pairs if e.pairs is not None else DensePairs.from_hop(hop_bands(edges[b], nv[b], l_hop))
                 for b, e in enumerate(entries)]
        return dense_plan_from_pairs(pairs, vm, l_hop, skip_far)

    plan = select_plan(vm, l_hop, mode, skip_far, dense_max_elems, lambda: [e.layout for e in entries],
                       dense_plan, dense_cheap=all(e.pairs is not None for e in entries))
    return plan.to(vertex_mask.device)
