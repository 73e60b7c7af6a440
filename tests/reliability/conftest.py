"""Tiny shards for the cluster-reliability tests.

The shards are procedural clips of 18-216 vertices (as in tests/test_evaluate.py), so a
training step of the tiny VAE takes a fraction of a second on one CPU core."""

from __future__ import annotations

from pathlib import Path

import pytest

CLIPS = (2, 7, 11, 16, 23, 26)


@pytest.fixture(scope="session")
def tiny_data_root(tmp_path_factory) -> Path:
    from data_prep.pipeline import prepare
    from data_prep.synthetic import synthetic_sources

    root = tmp_path_factory.mktemp("rel_data")
    sources = [s for i in CLIPS for s in synthetic_sources(1, 0, start=i)]
    summary = prepare([], root / "demo", sources=sources, windows=(16,), subset_max_vertices=(4096,))
    assert summary["subsets"]["DM_4096v_16f_train"] > 0 and summary["subsets"]["DM_4096v_16f_val"] > 0
    return root
