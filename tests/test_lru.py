from amm_lightning.utils.lru import LRUCache


def test_cost_bound_evicts_least_recent_and_keeps_newest():
    lru = LRUCache(10, cost=len)
    lru.put("a", "xxxx")
    lru.put("b", "xxxx")
    assert lru.get("a") == "xxxx"  # a is now the most recent
    lru.put("c", "xxxx")  # 12 > 10: evicts b, not a
    assert lru.get("b") is None and lru.get("a") == "xxxx" and lru.total == 8
    lru.put("big", "x" * 50)  # alone over the bound: kept, everything older goes
    assert list(lru.entries) == ["big"] and lru.total == 50
    assert (lru.hits, lru.misses) == (2, 1)


def test_disabled_stores_nothing():
    lru = LRUCache(0)
    lru.put("a", 1)
    assert not lru.enabled and lru.get("a") is None and lru.total == 0
