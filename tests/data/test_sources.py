import itertools

import pytest

from amm_lightning.data.sources import plan_split, resolve_shards, select_every


def test_subset_name_resolves_through_manifest(shard_root):
    urls = resolve_shards("DM_4096v_16f_train", str(shard_root))
    assert len(urls) == 6 and all(u.endswith(".tar") for u in urls)
    assert urls == sorted(urls)


def test_glob_brace_list_and_double_colon(shard_root):
    folder = shard_root / "DM_4096v_16f_train"
    by_glob = resolve_shards(str(folder / "*.tar"))
    by_brace = resolve_shards(str(folder / "DM_4096v_16f_train-{000000..000005}.tar"))
    assert by_glob == by_brace
    both = resolve_shards([str(folder / "*.tar"), "DM_4096v_16f_val"], str(shard_root))
    assert len(both) == 6 + 5
    assert len(resolve_shards(f"{by_glob[0]}::{by_glob[1]}")) == 2
    # relative patterns are looked up under data_dir
    assert resolve_shards("DM_4096v_16f_train/*.tar", str(shard_root)) == by_glob


def test_remote_specs_pass_through_unchecked():
    urls = resolve_shards("pipe:cat /nowhere/a-{0..2}.tar")
    assert urls == [f"pipe:cat /nowhere/a-{i}.tar" for i in range(3)]
    assert resolve_shards("s3://bucket/x-{00..01}.tar") == ["s3://bucket/x-00.tar", "s3://bucket/x-01.tar"]


@pytest.mark.parametrize("spec", ["DM_4096v_16f_tset", "DM_9999v_16f_train", "nope/*.tar",
                                  "DM_4096v_16f_train/missing-{0..3}.tar"])
def test_missing_spec_is_a_clear_error(shard_root, spec):
    with pytest.raises(FileNotFoundError, match=spec.split("/")[0].split("{")[0]):
        resolve_shards(spec, str(shard_root))


@pytest.mark.parametrize("num_shards,world,workers", list(itertools.product((1, 2, 3, 5, 8), (1, 2, 3), (1, 2, 4))))
def test_split_plan_reads_every_sample_once(num_shards, world, workers):
    per_shard = 3
    shards = [f"s{i}" for i in range(num_shards)]
    seen = []
    for rank in range(world):
        for worker in range(workers):
            urls, sample_filter = plan_split(shards, rank, world, worker, workers)
            samples = ((u, j) for u in urls for j in range(per_shard))
            seen.extend(select_every(samples, sample_filter))
    assert sorted(seen) == sorted((u, j) for u in shards for j in range(per_shard))
