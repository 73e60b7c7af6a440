"""The per-worker streaming pipeline: shards -> raw samples -> decode (schema) -> crop (+ augment)
-> shuffle -> bucket -> collate. Batching happens here, inside the worker (DataLoader batch_size=None).

Training streams are endless and persistent: each (rank, worker) reads its shards in a
freshly shuffled order pass after pass, and every ``iter()`` of the stream continues
where the previous epoch stopped (an epoch is the next ``num_batches`` batches), so a
short epoch never restarts at the top of a shard. Under a DataLoader with workers this
needs ``persistent_workers=True`` and the same DataLoader every epoch (the datamodule does
both). With ``fixed=True`` (``debug=overfit``) every epoch replays the same batches.
Evaluation streams read each sample exactly once across all ranks and workers (see
sources.plan_split).

A training pass that yields no usable sample at all (empty shards, every sample filtered
or rejected) raises ``StreamError`` with the counts per reason instead of spinning."""

from __future__ import annotations

import hashlib
import tarfile
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from webdataset.tariterators import group_by_keys

from data_prep import schema
from amm_lightning.data.augment import augment_clip
from amm_lightning.data.bucketing import Bucketer, bucketed
from amm_lightning.data.collate import LoaderSample, collate_samples
from amm_lightning.data.mesh_features import TopologyCache
from amm_lightning.data.sources import open_url, plan_split, select_every
from amm_lightning.data.tar_reader import iter_regular_members
from amm_lightning.geometry import rest_normalise


class BadSampleWarning(UserWarning):
    """A sample or shard was skipped because it could not be read or failed the schema."""


class StreamError(RuntimeError):
    """A training stream that cannot make a batch: no usable sample in its shards."""


def sample_error_reason(exn: Exception) -> str:
    """Short category of a schema rejection, for the per-reason counts (a ``reason``
    attribute of the exception wins; else the schema's message wording decides)."""
    reason = getattr(exn, "reason", None)
    if reason:
        return str(reason)
    msg = str(exn)
    if "NaN" in msg or "Inf" in msg:
        return "non-finite vertices"
    if "implausible" in msg or "vertex coordinate" in msg or "outside the normalised range" in msg:
        return "implausible vertex values"
    if "face index" in msg:
        return "face index out of range"
    if "missing members" in msg:
        return "missing members"
    if "unreadable member" in msg:
        return "unreadable member"
    if "meta" in msg:
        return "bad meta.json"
    return "schema"


class SkipCounter:
    """Counts skipped samples / failed shards (per reason) and filtered samples in one
    worker; ``take`` returns the skips since the previous take (each batch carries it as
    ``batch["skipped"]``)."""

    def __init__(self, max_consecutive: int = 1000):
        self.total = 0
        self.pending = 0
        self.consecutive = 0
        self.max_consecutive = max_consecutive
        self.reasons: Counter = Counter()  # skip reason -> count
        self.filtered: Counter = Counter()  # filter -> count (not errors: not in "skipped")

    def skip(self, message: str, reason: str = "unreadable") -> None:
        self.total += 1
        self.pending += 1
        self.consecutive += 1
        self.reasons[reason] += 1
        warnings.warn(f"skipping: {message}", BadSampleWarning, stacklevel=2)
        if self.consecutive >= self.max_consecutive:
            # every shard unreadable (wrong URL scheme, no credentials, ...) would otherwise
            # spin forever on a resampled stream
            raise RuntimeError(f"{self.consecutive} consecutive unreadable samples/shards; "
                               f"last: {message}")

    def filter(self, reason: str) -> None:
        self.filtered[reason] += 1

    def ok(self) -> None:
        self.consecutive = 0

    def take(self) -> int:
        n, self.pending = self.pending, 0
        return n

    def handler(self, exn: Exception) -> bool:
        """webdataset exception handler: count, warn, continue."""
        self.skip(f"{type(exn).__name__}: {exn}", "bad tar member")
        return True


def _opened(urls: Iterable[str], counter: SkipCounter) -> Iterator[dict]:
    for url in urls:
        try:
            stream = open_url(url)
        except Exception as exn:
            counter.skip(f"cannot open shard {url}: {type(exn).__name__}: {exn}", "unreadable shard")
            continue
        try:
            yield {"url": url, "stream": stream}
        finally:
            # the tar reader asks for the next shard only when done with this one
            stream.close()


def _compressed(stream) -> bool:
    """gzip / bzip2 / xz magic at the start of a seekable stream (position restored)."""
    pos = stream.tell()
    magic = stream.read(6)
    stream.seek(pos)
    return magic.startswith((b"\x1f\x8b", b"BZh", b"\xfd7zXZ"))


def _tarfile_members(stream, seekable: bool) -> Iterator[tuple[str, bytes]]:
    with tarfile.open(fileobj=stream, mode="r:*" if seekable else "r|*") as tar:
        for info in tar:
            if info.isreg():
                data = tar.extractfile(info).read()
                if not seekable:
                    tar.members = []  # stream mode would otherwise keep every header
                yield info.name, data


def _tar_members(sources: Iterable[dict], counter: SkipCounter, complete: dict | None = None
                 ) -> Iterator[dict]:
    """{fname, data, __url__} per regular tar member, {} after each shard (the
    group_by_keys end-of-shard marker). Seekable uncompressed files go through
    tar_reader (direct header parsing); other streams through tarfile's stream mode,
    which copies every member through 10 KB chunks. ``complete[url]`` is set to whether
    the shard was read to its end without error."""
    for source in sources:
        url, stream = source["url"], source["stream"]
        ok = True
        try:
            seekable = getattr(stream, "seekable", lambda: False)() and not url.startswith("pipe:")
            if seekable and not _compressed(stream):
                members = iter_regular_members(stream)
            else:
                members = _tarfile_members(stream, seekable)
            for name, data in members:
                if not name.startswith("__"):
                    yield {"fname": name, "data": data, "__url__": url}
        except Exception as exn:  # truncated or corrupt tar: keep what was read, go on
            ok = False
            counter.skip(f"shard {url}: {type(exn).__name__}: {exn}", "corrupt or truncated shard")
        if complete is not None:
            complete[url] = ok
        yield {}


def shard_samples(url: str, counter: SkipCounter, expected: int | None = None) -> Iterator[dict]:
    """Raw samples of one shard. When the shard is read to its end and its sample count
    differs from ``expected`` (the manifest's), that is counted as one skip: a shard
    replaced or rewritten behind the manifest's back."""
    complete: dict[str, bool] = {}
    n = 0
    for raw in group_by_keys(_tar_members(_opened([url], counter), counter, complete),
                             handler=counter.handler):
        n += 1
        yield raw
    if expected is not None and complete.get(url) and n != expected:
        counter.skip(f"shard {url} holds {n} samples, its manifest says {expected}",
                     "shard sample count differs from manifest")


def raw_samples(urls: Iterable[str], counter: SkipCounter,
                expected: dict[str, int] | None = None) -> Iterator[dict]:
    """Tar member groups {__key__, __url__, member: bytes}. No decoding here: webdataset's
    default decoders include pickle, and shards may come from anywhere."""
    for url in urls:
        yield from shard_samples(url, counter, None if expected is None else expected.get(url))


@dataclass
class StreamSpec:
    """Everything one stream needs; pickled into each DataLoader worker."""

    urls: list[str]
    frames: int  # stage window: longer sequences are cropped to this
    vertex_buckets: Sequence[int]
    batch_size: int | None = None
    max_tokens: int | None = None
    train: bool = True
    num_batches: int | None = None  # train: batches per epoch over all workers
    shuffle_buffer: int = 0
    seed: int = 0
    stage_index: int = 0
    epoch: int = 0  # training: epoch at which the stream was built (part of the seed)
    rank: int = 0
    world_size: int = 1
    min_frames: int = 2
    max_vertices: int | None = None
    compute_normals: bool = True
    topology_cache: int = 64  # meshes whose edges/incidence a worker keeps (0: off)
    start_step: int = 0  # training: global step at which the stream was built (part of the seed)
    fixed: bool = False  # training: every epoch yields the same batches (overfit runs)
    stage_name: str = ""  # for messages
    expected_samples: dict[str, int] = field(default_factory=dict)  # url -> manifest sample count
    # keyword arguments of models.topology.plan_topology (a network's plan_options()):
    # each batch then carries its PLTA plan as batch["topology_plan"]; None: no plan
    topology_plan: dict | None = None
    # "prep": coordinates as data_prep wrote them (the clip scaled by the extent of all its
    # frames); "rest": each (cropped) clip re-scaled so its first frame fills [-0.5, 0.5]^3
    # about its centroid, as animate() normalises the one mesh a sampler has (generator data)
    normalise: str = "prep"
    # training only, VAE data (off for the generator: its captions name directions): probabilities
    # of a random rigid motion / a random heading about +y on a clip (data.augment.augment_clip)
    motion_augment: float = 0.0
    heading_augment: float = 0.0
    # only windows at frame 0 of their clip (meta "start" 0), cropped at 0: motions from the rest pose (generator)
    clip_start_only: bool = False
    # training, the generator's streams: a clip with several phrasings (meta "captions") is read under a
    # random one per visit (off for the VAE, which reads no caption: its draws stay what they were)
    draw_captions: bool = False

    def caption_draw(self, n: int, rng: np.random.Generator) -> int | None:
        """The phrasing (of n) a training visit reads, or None: the caption (raw and latent streams)."""
        return int(rng.integers(n)) if self.train and self.draw_captions and n > 1 else None


NORMALISE_MODES = ("prep", "rest")


class MeshStream(IterableDataset):
    """IterableDataset yielding collated batches (dicts) for one stage and one split."""

    def __init__(self, spec: StreamSpec):
        super().__init__()
        if not spec.urls:
            raise ValueError("no shard URLs")
        if spec.train and spec.num_batches is None:
            raise ValueError("a training stream needs num_batches (its epoch length)")
        if spec.normalise not in NORMALISE_MODES:
            raise ValueError(f"normalise must be one of {NORMALISE_MODES}, got {spec.normalise!r}")
        self.spec = spec
        self.counter: SkipCounter | None = None
        self.topologies: TopologyCache | None = None
        self._source: Iterator[dict] | None = None  # training: the endless batch stream
        self._source_worker: tuple[int, int] | None = None
        self._replay: list[dict] = []  # fixed streams: the batches made so far

    def __len__(self) -> int:
        if self.spec.num_batches is None:
            raise TypeError("evaluation streams have no fixed length")
        return self.spec.num_batches

    def __getstate__(self):
        # what goes to a DataLoader worker: the spec, never a running generator
        state = self.__dict__.copy()
        state.update(counter=None, topologies=None, _source=None, _source_worker=None, _replay=[])
        return state

    # ---- pieces -------------------------------------------------------------------
    def _worker(self) -> tuple[int, int]:
        info = get_worker_info()
        return (0, 1) if info is None else (info.id, info.num_workers)

    def _rng(self, worker: int) -> np.random.Generator:
        s = self.spec
        # distinct and reproducible per (seed, stage, build step and epoch, rank, worker)
        return np.random.default_rng([s.seed, s.stage_index, s.start_step, s.epoch, s.rank, worker])

    def _shard_urls(self, worker: int, num_workers: int, rng: np.random.Generator):
        """(url iterator, sample filter) for streams that do their own iteration
        (evaluation here; subclasses). Training: resampled with replacement, forever."""
        s = self.spec
        urls, sample_filter = plan_split(s.urls, s.rank, s.world_size, worker, num_workers)
        if not s.train:
            return iter(urls), sample_filter

        def resampled():
            while True:
                yield urls[int(rng.integers(len(urls)))]
        return resampled(), None

    def _decoded(self, raws: Iterable[dict], rng: np.random.Generator,
                 counter: SkipCounter) -> Iterator[LoaderSample]:
        s = self.spec
        for raw in raws:
            if s.clip_start_only and schema.window_start(raw) not in (0, None):  # before decoding the arrays
                counter.filter("window does not start at frame 0 of its clip (clip_start_only)")
                continue
            try:
                sample = schema.decode_sample(raw)
            except schema.SampleError as exn:
                counter.skip(str(exn), sample_error_reason(exn))
                continue
            faces_digest = hashlib.blake2b(raw[schema.FACES_KEY], digest_size=16).digest()
            counter.ok()
            T, N, _ = sample.vertices.shape
            if s.max_vertices is not None and N > s.max_vertices:
                # a filter, not an error: the subset may hold bigger meshes
                counter.filter(f"more than max_vertices={s.max_vertices} vertices")
                continue
            if T < s.min_frames:
                counter.filter(f"fewer than min_frames={s.min_frames} frames")
                continue
            yield self._crop(sample, rng, (faces_digest, N))

    def _crop(self, sample: schema.Sample, rng: np.random.Generator,
              topology_key: tuple | None = None) -> LoaderSample:
        s = self.spec
        T = sample.vertices.shape[0]
        length = min(T, s.frames)
        start = int(rng.integers(T - length + 1)) if (s.train and T > length and not s.clip_start_only) else 0
        vertices = np.ascontiguousarray(sample.vertices[start:start + length])
        meta = sample.meta
        center = np.asarray(meta["center"], dtype=np.float64).reshape(3)
        scale = float(meta["scale"])
        if s.train:
            vertices, center, scale = augment_clip(vertices, center, scale, rng, s.heading_augment, s.motion_augment)
        if s.normalise == "rest":
            vertices, center, scale = rest_normalise(vertices, center, scale)
        captions = tuple(str(c) for c in meta.get(schema.OPTIONAL_CAPTIONS) or ())
        drawn = s.caption_draw(len(captions), rng)
        caption = str(meta.get("caption", "")) if drawn is None else captions[drawn]
        if self.topologies is None:
            self.topologies = TopologyCache(s.topology_cache)
        topo = self.topologies.get(topology_key, sample.faces, vertices.shape[1])
        return LoaderSample(
            key=sample.key if start == 0 else f"{sample.key}@{start}",
            vertices=vertices,
            faces=topo.faces,
            edges=topo.edges,
            normals=topo.normals(vertices[0]) if s.compute_normals else None,
            caption=caption,
            captions=captions,
            start=int(meta["start"]) + start,
            center=center.astype(np.float32),
            scale=float(scale),
            num_chunks=schema.num_chunks(length),
        )

    def _size_of(self, sample) -> tuple[int, int]:
        """(bucketed size, chunk count) of a decoded sample."""
        return sample.num_vertices, sample.num_chunks

    def _collate(self, group: list, skipped: int) -> dict:
        batch = collate_samples(group, skipped=skipped)
        if self.spec.topology_plan is not None:
            from amm_lightning.models.topology import plan_topology

            B, N = batch["vertex_mask"].shape
            # hop-band BFS, sparse layout and dense/sparse choice run here, in the loader
            # worker (cached per worker process by topology), not in the training step
            batch["topology_plan"] = plan_topology(batch["edge_index"], B * N,
                                                   vertex_mask=batch["vertex_mask"], **self.spec.topology_plan)
        return batch

    @staticmethod
    def _shuffled(items: Iterable, size: int, rng: np.random.Generator,
                  initial: int | None = None) -> Iterator:
        """Reservoir shuffle with a buffer of ``size`` items. The first item leaves once
        ``initial`` (default size // 4) are in; the buffer then grows by one extra item per
        item out until full, so a large buffer does not delay the first batch."""
        if size <= 1:
            yield from items
            return
        initial = max(1, min(size, size // 4 if initial is None else initial))
        items = iter(items)
        buf: list = []
        for item in items:
            buf.append(item)
            if len(buf) < size:
                nxt = next(items, None)
                if nxt is not None:
                    buf.append(nxt)
            if len(buf) < initial:
                continue
            i = int(rng.integers(len(buf)))
            buf[i], buf[-1] = buf[-1], buf[i]
            yield buf.pop()
        rng.shuffle(buf)
        yield from buf

    # ---- training: endless passes over the shards --------------------------------
    def _train_samples(self, worker: int, num_workers: int, rng: np.random.Generator,
                       counter: SkipCounter) -> Iterator:
        """Decoded samples of endless passes over this (rank, worker)'s shards, each pass
        in a new random shard order. With fewer shards than (rank, worker) slots every slot
        reads all shards and keeps a disjoint share of the samples (by their position in
        the shard list, whatever the order). A pass without a usable sample widens to all
        shards of the stream once (this slot's share may just be empty); a pass over all
        of them without one raises StreamError."""
        s = self.spec
        urls, sample_filter = plan_split(s.urls, s.rank, s.world_size, worker, num_workers)
        widened = False
        while True:
            before_skips, before_filters = Counter(counter.reasons), Counter(counter.filtered)
            read = usable = empty = 0
            for i in rng.permutation(len(urls)):
                url = urls[int(i)]
                n_in_shard = 0
                raws = shard_samples(url, counter, s.expected_samples.get(url))
                if sample_filter is not None:
                    k, n = sample_filter
                    raws = (r for j, r in enumerate(raws) if (j + int(i)) % n == k)
                for raw in raws:
                    n_in_shard += 1
                    read += 1
                    for sample in self._decoded((raw,), rng, counter):
                        usable += 1
                        yield sample
                empty += n_in_shard == 0
            if usable:
                continue
            if not widened and (sample_filter is not None or len(urls) < len(s.urls)):
                widened = True
                warnings.warn(f"training stream of stage {s.stage_name!r} (rank {s.rank}, worker {worker}): "
                              f"no usable sample in its share of the shards; reading all {len(s.urls)} "
                              f"shards instead", BadSampleWarning)
                urls, sample_filter = list(s.urls), None
                continue
            raise StreamError(self._nothing_usable(
                urls, read, empty, counter.reasons - before_skips, counter.filtered - before_filters))

    def _nothing_usable(self, urls: list[str], read: int, empty: int, skips: Counter,
                        filters: Counter) -> str:
        s = self.spec
        shown = ", ".join(urls[:3]) + (f", ... ({len(urls)} shards)" if len(urls) > 3 else "")
        parts = [f"{read} samples read"]
        if filters:
            parts.append("filtered out: " + ", ".join(f"{n} with {why}" for why, n in filters.most_common()))
        if skips:
            parts.append("rejected/skipped: " + ", ".join(f"{n} x {why}" for why, n in skips.most_common()))
        if empty:
            parts.append(f"{empty} of {len(urls)} shards yielded no sample")
        hint = ""
        if filters:
            hint = " (check data.max_vertices / data.min_frames against the subset)"
        return (f"training stream of stage {s.stage_name or s.stage_index!r} found no usable sample in "
                f"a full pass over {shown}: " + "; ".join(parts) + hint)

    def _train_batches(self, worker: int, num_workers: int) -> Iterator[dict]:
        s = self.spec
        rng = self._rng(worker)
        counter = self.counter = SkipCounter()
        self.topologies = TopologyCache(s.topology_cache)
        decoded = self._shuffled(self._train_samples(worker, num_workers, rng, counter), s.shuffle_buffer, rng)
        bucketer = Bucketer(s.vertex_buckets, s.batch_size, s.max_tokens, size_of=self._size_of)
        for group in bucketed(decoded, bucketer, flush=False):
            yield self._collate(group, counter.take())

    @staticmethod
    def _copy(batch: dict) -> dict:
        # a replayed batch must not carry in-place edits of the previous epoch
        return {k: (v.clone() if torch.is_tensor(v) else list(v) if isinstance(v, list) else v)
                for k, v in batch.items()}

    # ---- iteration ----------------------------------------------------------------
    def __iter__(self) -> Iterator[dict]:
        s = self.spec
        worker, num_workers = self._worker()
        if not s.train:
            yield from self._eval_batches(worker, num_workers)
            return
        # exact split of the epoch over workers: the DataLoader then yields exactly
        # num_batches per epoch, so an epoch can end right at a curriculum boundary
        quota = s.num_batches // num_workers + (1 if worker < s.num_batches % num_workers else 0)
        if self._source is None or self._source_worker != (worker, num_workers):
            self._source, self._source_worker, self._replay = self._train_batches(worker, num_workers), (worker, num_workers), []
        for i in range(quota):
            if not s.fixed:
                yield next(self._source)
                continue
            if i == len(self._replay):
                self._replay.append(next(self._source))
            yield self._copy(self._replay[i])

    def _eval_batches(self, worker: int, num_workers: int) -> Iterator[dict]:
        s = self.spec
        rng = self._rng(worker)
        counter = self.counter = SkipCounter()
        self.topologies = TopologyCache(s.topology_cache)
        urls, sample_filter = self._shard_urls(worker, num_workers, rng)
        samples = select_every(raw_samples(urls, counter, s.expected_samples), sample_filter)
        bucketer = Bucketer(s.vertex_buckets, s.batch_size, s.max_tokens, size_of=self._size_of)
        for group in bucketed(self._decoded(samples, rng, counter), bucketer, flush=True):
            yield self._collate(group, counter.take())
