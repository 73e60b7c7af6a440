"""The per-worker streaming pipeline: shards -> raw samples -> decode (schema) -> crop ->
shuffle -> bucket -> collate. Batching happens here, inside the worker, so the
DataLoader runs with batch_size=None.

Training streams resample shards forever (rank- and worker-split first when there are
enough shards) and stop after their share of ``num_batches``; evaluation streams read
each sample exactly once across all ranks and workers (see sources.plan_split)."""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import numpy as np
from torch.utils.data import IterableDataset, get_worker_info
import tarfile

from webdataset.tariterators import group_by_keys

from data_prep import schema
from amm_lightning.data.bucketing import Bucketer, bucketed
from amm_lightning.data.collate import LoaderSample, collate_samples
from amm_lightning.data.mesh_features import TopologyCache
from amm_lightning.data.sources import open_url, plan_split, select_every
from amm_lightning.data.tar_reader import iter_regular_members


class BadSampleWarning(UserWarning):
    """A sample or shard was skipped because it could not be read or failed the schema."""


class SkipCounter:
    """Counts skipped samples / failed shards in one worker; ``take`` returns the count
    since the previous take (it goes into each batch as ``batch["skipped"]``)."""

    def __init__(self, max_consecutive: int = 1000):
        self.total = 0
        self.pending = 0
        self.consecutive = 0
        self.max_consecutive = max_consecutive

    def skip(self, reason: str) -> None:
        self.total += 1
        self.pending += 1
        self.consecutive += 1
        warnings.warn(f"skipping: {reason}", BadSampleWarning, stacklevel=2)
        if self.consecutive >= self.max_consecutive:
            # every shard unreadable (wrong URL scheme, no credentials, ...) would otherwise
            # spin forever on a resampled stream
            raise RuntimeError(f"{self.consecutive} consecutive unreadable samples/shards; "
                               f"last: {reason}")

    def ok(self) -> None:
        self.consecutive = 0

    def take(self) -> int:
        n, self.pending = self.pending, 0
        return n

    def handler(self, exn: Exception) -> bool:
        """webdataset exception handler: count, warn, continue."""
        self.skip(f"{type(exn).__name__}: {exn}")
        return True


def _opened(urls: Iterable[str], counter: SkipCounter) -> Iterator[dict]:
    for url in urls:
        try:
            stream = open_url(url)
        except Exception as exn:
            counter.skip(f"cannot open shard {url}: {type(exn).__name__}: {exn}")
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


def _tar_members(sources: Iterable[dict], counter: SkipCounter) -> Iterator[dict]:
    """{fname, data, __url__} per regular tar member, {} after each shard (the
    group_by_keys end-of-shard marker). Seekable uncompressed files go through
    tar_reader (direct header parsing); other streams through tarfile's stream mode,
    which copies every member through 10 KB chunks."""
    for source in sources:
        url, stream = source["url"], source["stream"]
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
            counter.skip(f"shard {url}: {type(exn).__name__}: {exn}")
        yield {}


def raw_samples(urls: Iterable[str], counter: SkipCounter) -> Iterator[dict]:
    """Tar member groups {__key__, __url__, member: bytes}. No decoding here: webdataset's
    default decoders include pickle, and shards may come from anywhere."""
    return group_by_keys(_tar_members(_opened(urls, counter), counter), handler=counter.handler)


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
    epoch: int = 0
    rank: int = 0
    world_size: int = 1
    min_frames: int = 2
    max_vertices: int | None = None
    compute_normals: bool = True
    topology_cache: int = 64  # meshes whose edges/incidence a worker keeps (0: off)


class MeshStream(IterableDataset):
    """IterableDataset yielding collated batches (dicts) for one stage and one split."""

    def __init__(self, spec: StreamSpec):
        super().__init__()
        if not spec.urls:
            raise ValueError("no shard URLs")
        if spec.train and spec.num_batches is None:
            raise ValueError("a training stream needs num_batches (its epoch length)")
        self.spec = spec
        self.counter: SkipCounter | None = None
        self.topologies: TopologyCache | None = None

    def __len__(self) -> int:
        if self.spec.num_batches is None:
            raise TypeError("evaluation streams have no fixed length")
        return self.spec.num_batches

    # ---- pieces -------------------------------------------------------------------
    def _worker(self) -> tuple[int, int]:
        info = get_worker_info()
        return (0, 1) if info is None else (info.id, info.num_workers)

    def _rng(self, worker: int) -> np.random.Generator:
        s = self.spec
        # distinct and reproducible per (seed, stage, epoch, rank, worker)
        return np.random.default_rng([s.seed, s.stage_index, s.epoch, s.rank, worker])

    def _shard_urls(self, worker: int, num_workers: int, rng: np.random.Generator):
        s = self.spec
        urls, sample_filter = plan_split(s.urls, s.rank, s.world_size, worker, num_workers)
        if not s.train:
            return iter(urls), sample_filter
        # training ignores the sample filter: too few shards to split means every worker
        # resamples all of them, and distinct seeds keep the streams apart.
        # resampled with replacement: an infinite stream, no epoch end at shard boundaries
        def resampled():
            while True:
                yield urls[int(rng.integers(len(urls)))]
        return resampled(), None

    def _decoded(self, raws: Iterable[dict], rng: np.random.Generator,
                 counter: SkipCounter) -> Iterator[LoaderSample]:
        s = self.spec
        for raw in raws:
            try:
                sample = schema.decode_sample(raw)
            except schema.SampleError as exn:
                counter.skip(str(exn))
                continue
            faces_digest = hashlib.blake2b(raw[schema.FACES_KEY], digest_size=16).digest()
            counter.ok()
            T, N, _ = sample.vertices.shape
            if s.max_vertices is not None and N > s.max_vertices:
                continue  # a filter, not an error: the subset may hold bigger meshes
            if T < s.min_frames:
                continue
            yield self._crop(sample, rng, (faces_digest, N))

    def _crop(self, sample: schema.Sample, rng: np.random.Generator,
              topology_key: tuple | None = None) -> LoaderSample:
        s = self.spec
        T = sample.vertices.shape[0]
        length = min(T, s.frames)
        start = int(rng.integers(T - length + 1)) if (s.train and T > length) else 0
        vertices = np.ascontiguousarray(sample.vertices[start:start + length])
        meta = sample.meta
        if self.topologies is None:
            self.topologies = TopologyCache(s.topology_cache)
        topo = self.topologies.get(topology_key, sample.faces, vertices.shape[1])
        return LoaderSample(
            key=sample.key if start == 0 else f"{sample.key}@{start}",
            vertices=vertices,
            faces=topo.faces,
            edges=topo.edges,
            normals=topo.normals(vertices[0]) if s.compute_normals else None,
            caption=str(meta.get("caption", "")),
            center=np.asarray(meta["center"], dtype=np.float32).reshape(3),
            scale=float(meta["scale"]),
            num_chunks=schema.num_chunks(length),
        )

    @staticmethod
    def _shuffled(items: Iterable, size: int, rng: np.random.Generator) -> Iterator:
        if size <= 1:
            yield from items
            return
        buf: list = []
        for item in items:
            if len(buf) < size:
                buf.append(item)
                continue
            i = int(rng.integers(size))
            yield buf[i]
            buf[i] = item
        rng.shuffle(buf)
        yield from buf

    # ---- iteration ----------------------------------------------------------------
    def __iter__(self) -> Iterator[dict]:
        s = self.spec
        worker, num_workers = self._worker()
        rng = self._rng(worker)
        counter = self.counter = SkipCounter()
        self.topologies = TopologyCache(s.topology_cache)
        urls, sample_filter = self._shard_urls(worker, num_workers, rng)
        samples = select_every(raw_samples(urls, counter), sample_filter)
        decoded = self._decoded(samples, rng, counter)
        if s.train:
            decoded = self._shuffled(decoded, s.shuffle_buffer, rng)
        bucketer = Bucketer(s.vertex_buckets, s.batch_size, s.max_tokens)
        batches = bucketed(decoded, bucketer, flush=not s.train)
        quota = None
        if s.train:
            # exact split of the epoch over workers: the DataLoader then yields exactly
            # num_batches per epoch, so an epoch can end right at a curriculum boundary
            # (webdataset's with_epoch counts per worker and would give W x n)
            quota = s.num_batches // num_workers + (1 if worker < s.num_batches % num_workers else 0)
            if quota == 0:
                return
        for i, group in enumerate(batches):
            yield collate_samples(group, skipped=counter.take())
            if quota is not None and i + 1 >= quota:
                return

