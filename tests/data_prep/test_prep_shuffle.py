"""Assembly writes a subset's samples in a seeded shuffled order across its shards."""

import json

import pytest
import webdataset as wds

from data_prep import prepare, schema
from data_prep.cli import build_parser
from data_prep.assembly import shuffle_order
from data_prep.synthetic import synthetic_sources

SUBSET = "DM_4096v_16f_train"
OPTIONS = dict(windows=(16,), subset_max_vertices=(4096,), shard_max_samples=8,
               val_fraction=0.0, test_fraction=0.0, min_val_sources=0, min_test_sources=0)


def shard_order(out, subset=SUBSET):
    """[(shard index, key, source)] in file order, checked against the manifest."""
    folder = out / subset
    manifest = json.loads((folder / schema.MANIFEST_NAME).read_text())
    rows = []
    for i, shard in enumerate(manifest["shards"]):
        samples = [schema.decode_sample(raw)
                   for raw in wds.WebDataset(str(folder / shard), shardshuffle=False)]
        assert len(samples) == manifest["shard_samples"][i]
        rows += [(i, s.key, s.meta["source"]) for s in samples]
    assert len(rows) == manifest["num_samples"]
    return rows


def same_source_neighbours(rows) -> float:
    return sum(a[2] == b[2] for a, b in zip(rows, rows[1:])) / (len(rows) - 1)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same 12 synthetic sources with seed 0 (-j 1 and -j 2), seed 1 and no shuffle."""
    root = tmp_path_factory.mktemp("shuffle")
    sources = synthetic_sources(12, seed=2)
    out = {}
    for name, jobs, seed in (("s0_j1", 1, 0), ("s0_j2", 2, 0), ("s1", 1, 1), ("plain", 1, None)):
        prepare([], root / name, sources=sources, jobs=jobs, shuffle_seed=seed, **OPTIONS)
        out[name] = shard_order(root / name)
    return out


def test_samples_of_one_source_spread_over_shards(runs):
    plain, shuffled = runs["plain"], runs["s0_j1"]
    assert len(shuffled) >= 40 and len({r[0] for r in shuffled}) >= 5
    assert sorted(r[1] for r in plain) == sorted(r[1] for r in shuffled)
    # source order: a shard holds one or two sources; shuffled: neighbours rarely share one
    assert same_source_neighbours(plain) > 0.75
    assert same_source_neighbours(shuffled) < 0.4
    shards_of: dict[str, set] = {}
    for shard, _, source in shuffled:
        shards_of.setdefault(source, set()).add(shard)
    big = [s for s in shards_of if sum(r[2] == s for r in shuffled) >= 4]
    assert big and all(len(shards_of[s]) >= 2 for s in big)


def test_order_is_seeded_and_independent_of_jobs(runs):
    assert runs["s0_j1"] == runs["s0_j2"]
    assert [r[1] for r in runs["s0_j1"]] != [r[1] for r in runs["s1"]]
    assert sorted(runs["s0_j1"], key=lambda r: r[1]) != runs["s0_j1"]


def test_shuffle_order_is_a_permutation_of_the_keys():
    keys = [f"k{i:03d}" for i in range(50)]
    order = shuffle_order(keys, 0, SUBSET)
    assert sorted(order) == list(range(50)) and order != list(range(50))
    assert order == shuffle_order(keys, 0, SUBSET)
    assert order != shuffle_order(keys, 0, "DM_4096v_16f_val")  # subsets differ
    assert shuffle_order(keys, None, SUBSET) == list(range(50))


def test_cli_shuffle_options():
    parse = build_parser().parse_intermixed_args
    assert parse(["--out", "o"]).shuffle_seed == 0
    assert parse(["--out", "o", "--shuffle-seed", "7"]).shuffle_seed == 7
    assert parse(["--out", "o", "--no-shuffle"]).shuffle_seed is None
