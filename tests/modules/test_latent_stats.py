"""Streaming latent statistics: exact merging (Chan et al.) and the DDP gather-merge."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from amm_lightning.modules.latent_stats import RunningStats, all_gather_merge, merge, write_latent_stats


def _data(seed=0, n=1000, c=32):
    g = np.random.default_rng(seed)
    # offset and spread per channel, far from 0/1 so naive float32 sums would lose digits
    return g.normal(loc=np.linspace(-50, 300, c), scale=np.linspace(0.01, 5, c), size=(n, c))


def test_merge_of_two_shards_equals_one_pass_numpy():
    x = _data()
    a = RunningStats.from_samples(torch.from_numpy(x[:313]))
    b = RunningStats.empty(32)
    for lo in range(313, 1000, 97):  # streamed in uneven batches
        b.update(torch.from_numpy(x[lo:min(1000, lo + 97)]))
    m = merge(a, b)
    assert float(m.count) == 1000
    np.testing.assert_allclose(m.mean.numpy(), x.mean(axis=0), rtol=0, atol=1e-10)
    np.testing.assert_allclose(m.std.numpy(), x.std(axis=0), rtol=0, atol=1e-10)
    # order does not matter, empty stats are neutral
    m2 = merge(merge(RunningStats.empty(32), b), a)
    np.testing.assert_allclose(m2.mean.numpy(), m.mean.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(m2.m2.numpy(), m.m2.numpy(), rtol=1e-12)


def test_float32_input_is_accumulated_in_float64():
    x = _data(1, n=4096, c=4).astype(np.float32)
    s = RunningStats.empty(4)
    for lo in range(0, 4096, 128):
        s.update(torch.from_numpy(x[lo:lo + 128]))
    ref = x.astype(np.float64)
    assert s.mean.dtype == torch.float64
    np.testing.assert_allclose(s.mean.numpy(), ref.mean(axis=0), rtol=0, atol=1e-10)
    np.testing.assert_allclose(s.std.numpy(), ref.std(axis=0), rtol=0, atol=1e-10)


def test_write_json_and_safetensors(tmp_path):
    from safetensors.torch import load_file

    x = torch.from_numpy(_data(2, n=50, c=32))
    stats = {"vertex": RunningStats.from_samples(x), "traj": RunningStats.from_samples(x * 2)}
    jp, sp = write_latent_stats(stats, tmp_path, {"global_step": 7})
    doc = json.loads(jp.read_text())
    assert doc["vertex"]["count"] == 50 and len(doc["traj"]["std"]) == 32 and doc["meta"]["global_step"] == 7
    t = load_file(str(sp))
    assert torch.allclose(t["traj.mean"], x.mean(0) * 2)
    assert torch.allclose(t["vertex.std"], x.std(0, unbiased=False))


def _worker(rank: int, world: int, init_file: str, out_file: str, shards: list[np.ndarray]):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        local = RunningStats.empty(32)
        for lo in range(0, len(shards[rank]), 50):
            local.update(torch.from_numpy(shards[rank][lo:lo + 50]))
        merged = all_gather_merge(local)
        torch.save({"count": merged.count, "mean": merged.mean, "m2": merged.m2}, f"{out_file}.{rank}")
    finally:
        dist.destroy_process_group()


def test_ddp_gather_merge_two_processes_matches_single_process(tmp_path):
    x = _data(3, n=1200)
    # unequal shards: an average of per-rank means (or a sum of them) would be wrong here
    shards = [x[:900] + 0.0, x[900:] + 0.0]
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(tmp_path / "out"), shards), nprocs=2, join=True)
    single = RunningStats.from_samples(torch.from_numpy(x))
    results = [torch.load(tmp_path / f"out.{r}") for r in range(2)]
    for res in results:  # every rank holds the same answer
        assert float(res["count"]) == 1200
        np.testing.assert_allclose(res["mean"].numpy(), single.mean.numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(res["m2"].numpy(), single.m2.numpy(), rtol=1e-12)
    np.testing.assert_allclose(torch.sqrt(results[0]["m2"] / 1200).numpy(), x.std(axis=0), atol=1e-10)
    assert torch.equal(results[0]["mean"], results[1]["mean"])


def test_all_gather_merge_without_process_group_is_identity():
    s = RunningStats.from_samples(torch.randn(10, 3))
    assert all_gather_merge(s) is s


@pytest.mark.parametrize("n", [0, 1])
def test_tiny_inputs(n):
    s = RunningStats.from_samples(torch.ones(n, 3))
    assert float(s.count) == n and torch.isfinite(s.std).all()
