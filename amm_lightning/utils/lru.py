"""A small LRU cache bounded by total cost (entries by default, or e.g. bytes)."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, Hashable


class LRUCache:
    """``cost(value)`` per entry (default 1: a bound on the number of entries). The newest
    entry is always kept, even when it alone exceeds ``max_cost``; max_cost <= 0 disables."""

    def __init__(self, max_cost: int, cost: Callable[[Any], int] | None = None):
        self.max_cost = int(max_cost)
        self.cost = cost or (lambda value: 1)
        self.entries: OrderedDict = OrderedDict()
        self.total = 0
        self.hits = self.misses = 0

    @property
    def enabled(self) -> bool:
        return self.max_cost > 0

    def get(self, key: Hashable):
        value = self.entries.get(key)
        if value is None:
            self.misses += 1
            return None
        self.hits += 1
        self.entries.move_to_end(key)
        return value

    def put(self, key: Hashable, value) -> None:
        if not self.enabled:
            return
        if key in self.entries:
            self.total -= self.cost(self.entries.pop(key))
        self.entries[key] = value
        self.total += self.cost(value)
        while self.total > self.max_cost and len(self.entries) > 1:
            _, old = self.entries.popitem(last=False)
            self.total -= self.cost(old)

    def clear(self) -> None:
        self.entries.clear()
        self.total = 0
