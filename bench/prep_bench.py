"""Preparation throughput: the real sample set and a synthetic corpus.

    python bench/prep_bench.py [--real DIR] [--clips 1000] [-j 2]

Prints frames/s (frames read and processed) and MB/s (input bytes for the real set,
shard bytes written for the synthetic corpus), from a fresh output folder each time.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # runnable from a checkout without installing

from data_prep import prepare  # noqa: E402
from data_prep.synthetic import synthetic_sources  # noqa: E402


def run(label: str, inputs, sources, jobs: int) -> None:
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        s = prepare(inputs, out, jobs=jobs, sources=sources)
        dt = time.perf_counter() - t
    print(f"{label}: {s['sources']} sources ({s['accepted_sources']} accepted), "
          f"{s['frames_read']} frames, {s['windows']} windows, {s['samples_written']} samples "
          f"in {dt:.1f} s (-j {jobs})")
    print(f"  {s['frames_read'] / dt:,.0f} frames/s, input {s['bytes_in'] / dt / 1e6:.2f} MB/s, "
          f"shards written {s['bytes_out'] / dt / 1e6:.2f} MB/s ({s['bytes_out'] / 1e6:.1f} MB)")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--real", default=os.environ.get("AMM_REAL_DATA", REPO.parent / "shared/data/real"))
    p.add_argument("--clips", type=int, default=1000)
    p.add_argument("-j", "--jobs", type=int, default=os.cpu_count() or 1)
    a = p.parse_args()
    run(f"real set {a.real}", [a.real], None, a.jobs)
    run(f"synthetic x{a.clips}", [], synthetic_sources(a.clips, seed=0), a.jobs)


if __name__ == "__main__":
    main()
