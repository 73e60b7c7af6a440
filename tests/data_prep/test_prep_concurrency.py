"""Runs into one output folder never interleave, and a run that dies while assembling
leaves only complete subsets (each with the manifest that describes its shards)."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import webdataset as wds

from data_prep import prepare, schema
from data_prep.cli import main as cli_main
from data_prep.lock import LOCK_NAME, OutputBusy, output_lock
from data_prep.synthetic import synthetic_sources
from data_prep.writer import OLD_TAG

REPO = Path(__file__).resolve().parents[2]
OPTIONS = dict(windows=(16,), subset_max_vertices=(4096,), shard_max_samples=4)
CLI_OPTIONS = ["--windows", "16", "--subsets", "4096", "--shard-max-samples", "4"]


def published_state(out: Path) -> set[str]:
    """Check every subset folder against its manifest sample for sample; return the
    synthetic seeds (synthetic/s<seed>/...) its samples come from."""
    seeds = set()
    folders = sorted(p for p in out.iterdir() if p.name.startswith("DM_"))
    assert folders
    for folder in folders:
        manifest = json.loads((folder / schema.MANIFEST_NAME).read_text())
        assert sorted(p.name for p in folder.glob("*.tar")) == sorted(manifest["shards"])
        for shard, count in zip(manifest["shards"], manifest["shard_samples"]):
            samples = [schema.decode_sample(raw)
                       for raw in wds.WebDataset(str(folder / shard), shardshuffle=False)]
            assert len(samples) == count
            assert all(s.meta["subset"] == folder.name for s in samples)
            seeds |= {s.meta["source"].split("/")[1] for s in samples}
        assert sum(manifest["shard_samples"]) == manifest["num_samples"]
    return seeds


def wait_for(path: Path, text: str, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while text not in (path.read_text() if path.exists() else ""):
        assert time.monotonic() < deadline, f"{path.name} never said {text!r}"
        time.sleep(0.1)


def test_two_concurrent_cli_runs_into_one_folder_do_not_interleave(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    procs, logs = [], []
    with output_lock(out):  # both runs start while the folder is busy, so both must wait
        for seed in (0, 1):
            log = tmp_path / f"run{seed}.err"
            logs.append(log)
            cmd = [sys.executable, "-m", "data_prep", "--synthetic", "6", "--synthetic-seed",
                   str(seed), "--out", str(out), "-q", *CLI_OPTIONS]
            with open(log, "w") as err:
                procs.append(subprocess.Popen(cmd, cwd=REPO, stderr=err,
                                              stdout=subprocess.DEVNULL))
        for log in logs:
            wait_for(log, "waiting for another data_prep run")
    assert [p.wait(timeout=180) for p in procs] == [0, 0]
    seeds = published_state(out)
    assert len(seeds) == 1  # every subset is from one run: the one that assembled last
    assert not [p.name for p in out.iterdir() if p.name.startswith(".DM_")]
    summary = json.loads((out / "prep_summary.json").read_text())
    assert summary["sources"] == 6


def test_busy_folder_with_lock_timeout_fails_clearly(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    with output_lock(out):
        t = time.monotonic()
        rc = cli_main(["--synthetic", "2", "--out", str(out), "--lock-timeout", "0.5", "-q",
                       *CLI_OPTIONS])
        assert time.monotonic() - t >= 0.5
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3
    assert "waiting for another data_prep run" in err[0]
    assert "another data_prep run is using this output folder (held by pid" in err[-1]
    assert f"pid {os.getpid()}" in err[-1]
    assert not list(out.glob("DM_*"))
    # released: the same command runs
    assert cli_main(["--synthetic", "2", "--out", str(out), "--lock-timeout", "0", "-q",
                     *CLI_OPTIONS]) == 0
    assert (out / LOCK_NAME).read_text() == ""  # the holder note goes with the lock


def test_array_slices_share_the_lock_but_assembly_is_exclusive(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    sources = synthetic_sources(4, seed=0)
    with output_lock(out, exclusive=False):  # another slice is staging
        part = prepare([], out, sources=sources, task_index=0, num_tasks=2, lock_timeout=0,
                       **OPTIONS)
        assert part["sources"] == 2
        with pytest.raises(OutputBusy, match="held by array-job slices"):
            prepare([], out, sources=sources, lock_timeout=0, **OPTIONS)
    assert prepare([], out, sources=sources, lock_timeout=0, **OPTIONS)["skipped_finished"] == 2


def test_a_run_killed_while_assembling_leaves_the_old_subsets(tmp_path, monkeypatch):
    out = tmp_path / "out"
    prepare([], out, sources=synthetic_sources(5, seed=0), **OPTIONS)
    assert published_state(out) == {"s0"}
    before = {p.name: (p / schema.MANIFEST_NAME).read_text() for p in out.glob("DM_*")}

    real_encode, calls = schema.encode_sample, []

    def dies_midway(*args, **kwargs):
        calls.append(1)
        if len(calls) > 6:
            raise KeyboardInterrupt("simulated kill during assembly")
        return real_encode(*args, **kwargs)

    monkeypatch.setattr(schema, "encode_sample", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        prepare([], out, sources=synthetic_sources(5, seed=1), **OPTIONS)
    monkeypatch.setattr(schema, "encode_sample", real_encode)
    assert len(calls) == 7
    # the loader's view (folders named after subsets): untouched, complete, old run
    assert published_state(out) == {"s0"}
    assert {p.name: (p / schema.MANIFEST_NAME).read_text() for p in out.glob("DM_*")} == before
    leftovers = [p for p in out.iterdir() if p.name.startswith(".DM_")]
    assert leftovers and all(not schema.MANIFEST_NAME in {q.name for q in p.iterdir()}
                             for p in leftovers)

    # killed between the two renames of a publish: the old version is put back
    victim = out / "DM_4096v_16f_train"
    victim.rename(out / f".{victim.name}{OLD_TAG}12345")
    again = prepare([], out, sources=synthetic_sources(5, seed=1), **OPTIONS)
    assert again["samples_written"] > 0
    assert published_state(out) == {"s1"}
    assert not [p.name for p in out.iterdir() if p.name.startswith(".DM_")]


def test_without_file_locking_the_run_warns_and_goes_on(tmp_path, monkeypatch):
    import data_prep.lock as lock

    monkeypatch.setattr(lock, "fcntl", None)
    said = []
    summary = prepare([], tmp_path, sources=synthetic_sources(2, seed=0), log=said.append,
                      **OPTIONS)
    assert summary["samples_written"] > 0
    assert len(said) == 1 and said[0].startswith("warning: no file locking on this platform")
