"""Group samples into batches that share a chunk count and a vertex-count bucket.

A batch is padded to the largest vertex count among its members (not to the bucket
edge), so with tight buckets the padded-slot fraction stays small. Batch size is either
fixed or set by a token budget: padded vertex slots x chunks x batch size <= max_tokens,
which keeps activation memory per step roughly constant across buckets."""

from __future__ import annotations

import bisect
from typing import Callable, Iterable, Iterator, Sequence


def vertex_bucket(num_vertices: int, edges: Sequence[int]) -> int:
    """Index of the first edge >= num_vertices; len(edges) for larger meshes."""
    return bisect.bisect_left(list(edges), int(num_vertices))


class Bucketer:
    """Per-(num_chunks, vertex bucket) queues. ``add`` returns the batches (lists of
    samples) that became complete; ``flush`` returns what is left (finite streams)."""

    def __init__(self, edges: Sequence[int], batch_size: int | None = None,
                 max_tokens: int | None = None,
                 size_of: Callable[[object], tuple[int, int]] = lambda s: (s.num_vertices, s.num_chunks)):
        if batch_size is None and max_tokens is None:
            raise ValueError("set batch_size, max_tokens or both")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if max_tokens is not None and max_tokens < 1:
            raise ValueError(f"max_tokens must be >= 1, got {max_tokens}")
        self.edges = sorted(int(e) for e in edges)
        self.batch_size = batch_size
        self.max_tokens = max_tokens
        self.size_of = size_of
        self.queues: dict[tuple[int, int], list] = {}
        self.queue_max_n: dict[tuple[int, int], int] = {}

    def _fits(self, count: int, max_n: int, chunks: int) -> bool:
        if self.batch_size is not None and count > self.batch_size:
            return False
        return self.max_tokens is None or count * max_n * chunks <= self.max_tokens

    def add(self, sample) -> list[list]:
        n, chunks = self.size_of(sample)
        key = (chunks, vertex_bucket(n, self.edges))
        queue = self.queues.setdefault(key, [])
        done = []
        if queue and not self._fits(len(queue) + 1, max(self.queue_max_n[key], n), chunks):
            done.append(queue)
            queue = self.queues[key] = []
        queue.append(sample)
        self.queue_max_n[key] = max(self.queue_max_n.get(key, 0), n) if len(queue) > 1 else n
        # emit as soon as one more sample of the current max size could not join
        if not self._fits(len(queue) + 1, self.queue_max_n[key], chunks):
            done.append(queue)
            self.queues[key] = []
        return done

    def flush(self) -> list[list]:
        left = [q for q in self.queues.values() if q]
        self.queues.clear()
        self.queue_max_n.clear()
        return left

    def buffered(self) -> int:
        return sum(len(q) for q in self.queues.values())


def bucketed(samples: Iterable, bucketer: Bucketer, flush: bool) -> Iterator[list]:
    for sample in samples:
        yield from bucketer.add(sample)
    if flush:
        yield from bucketer.flush()
