"""encode_latents loses nothing (issue 23): a run killed with a shard half written leaves the
previous output as it was, and the rerun publishes a complete folder without strays; one run at
a time per output folder (data_prep's lock: wait, or --lock-timeout exits 3 naming the holder);
a rerun keeps the folders that are already up to date."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from amm_lightning.encode_latents import PAUSE_ENV, main
from data_prep.lock import output_lock

REPO = Path(__file__).resolve().parents[2]
SUBSET = "DM_4096v_16f_val"


def _args(bundle: Path, data_dir: Path, out: Path, *extra: str) -> list[str]:
    return ["--bundle", str(bundle), "--data-dir", str(data_dir), "--shards", SUBSET, "--out", str(out),
            "--batch-size", "4", "--shard-samples", "2", "-q", *extra]


def _snapshot(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _assert_complete(out: Path) -> dict:
    """The published folder: its manifest lists exactly the tars in it; nothing hidden is left."""
    folder = out / SUBSET
    manifest = json.loads((folder / "manifest.json").read_text())
    assert sorted(p.name for p in folder.glob("*.tar")) == sorted(manifest["shards"])
    assert sum(manifest["shard_samples"]) == manifest["num_samples"]
    assert [p.name for p in out.iterdir() if p.name.startswith(".") and p.name != ".prep.lock"] == []
    return manifest


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"encode_latents ended (rc {proc.returncode}) before pausing:\n"
                                 f"{proc.stderr.read()}")
        assert time.monotonic() < deadline, "encode_latents never reached the pause point"
        time.sleep(0.1)


def test_killed_mid_shard_keeps_the_previous_output_and_the_rerun_is_clean(
        gen_data_root, tiny_vae_bundle, tmp_path, capsys):
    data_dir, out = gen_data_root / "demo", tmp_path / "latents"
    assert main(_args(tiny_vae_bundle, data_dir, out)) == 0
    before = _snapshot(out / SUBSET)
    old = _assert_complete(out)
    assert old["num_samples"] >= 4, old  # the pause below is in the second shard

    # a real run, stopped with its second shard half written (flushed, open), then killed
    mark = tmp_path / "paused"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", PAUSE_ENV: f"3:{SUBSET}:{mark}"}
    proc = subprocess.Popen([sys.executable, "-m", "amm_lightning.encode_latents",
                             *_args(tiny_vae_bundle, data_dir, out, "--force")],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(mark, proc)
        partial = [p for p in out.iterdir() if ".partial-" in p.name]
        assert len(partial) == 1 and len(list(partial[0].glob("*.tar"))) == 2, partial
        assert not (partial[0] / "manifest.json").exists()
        # while it holds the folder, another run does not wait past --lock-timeout: exit 3, the holder named
        capsys.readouterr()
        assert main(_args(tiny_vae_bundle, data_dir, out, "--force", "--lock-timeout", "0")) == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"encode_latents: error: {out}: another encode_latents run")
        assert f"pid {proc.pid} on" in err[0], err
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    assert _snapshot(out / SUBSET) == before  # the previous version is untouched

    # the rerun removes the killed run's folder and publishes a complete one, no stray shard
    capsys.readouterr()
    assert main(_args(tiny_vae_bundle, data_dir, out, "--force")) == 0
    assert f"removed unfinished {partial[0].name}" in capsys.readouterr().err
    new = _assert_complete(out)
    assert new["num_samples"] == old["num_samples"] and new["shards"] == old["shards"]


def test_a_second_run_waits_for_the_lock(gen_data_root, tiny_vae_bundle, tmp_path, capsys):
    out = tmp_path / "latents"
    out.mkdir()
    released = []

    def hold():
        with output_lock(out):  # a data_prep run into the same folder
            time.sleep(1.5)
            released.append(time.monotonic())

    holder = threading.Thread(target=hold)
    holder.start()
    time.sleep(0.3)
    assert main(_args(tiny_vae_bundle, gen_data_root / "demo", out)) == 0
    done = time.monotonic()
    holder.join()
    assert released and done > released[0]
    assert "waiting for another data_prep run to finish" in capsys.readouterr().err
    _assert_complete(out)


def test_rerun_keeps_up_to_date_folders_and_redoes_changed_ones(gen_data_root, tiny_vae_bundle, tmp_path, capsys):
    data_dir, out = gen_data_root / "demo", tmp_path / "latents"
    assert main(_args(tiny_vae_bundle, data_dir, out)) == 0
    manifest_path = out / SUBSET / "manifest.json"
    first = manifest_path.stat().st_mtime_ns
    capsys.readouterr()
    assert main(_args(tiny_vae_bundle, data_dir, out)) == 0  # nothing changed: kept, same summary
    cap = capsys.readouterr()
    assert "up to date" in cap.err and manifest_path.stat().st_mtime_ns == first
    assert f"{out / SUBSET}: " in cap.out
    # other options are another output: re-encoded
    assert main(_args(tiny_vae_bundle, data_dir, out, "--normalise", "prep")) == 0
    assert "up to date" not in capsys.readouterr().err
    assert json.loads(manifest_path.read_text())["normalise"] == "prep"
    _assert_complete(out)


def test_a_folder_of_mesh_shards_is_never_replaced(gen_data_root, tiny_vae_bundle, tmp_path, capsys):
    import shutil

    out = tmp_path / "mixed"
    shutil.copytree(gen_data_root / "demo" / SUBSET, out / SUBSET)
    before = _snapshot(out / SUBSET)
    assert main(_args(tiny_vae_bundle, gen_data_root / "demo", out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a latent manifest" in err[0] and str(out / SUBSET) in err[0]
    assert _snapshot(out / SUBSET) == before


@pytest.mark.parametrize("spec", ["0:x", "3:other:/tmp/never"])
def test_pause_hook_needs_its_folder(spec, monkeypatch, tmp_path):
    """The test hook stays off unless it names the folder being written."""
    from amm_lightning.encode_latents import LatentFolderWriter

    monkeypatch.setenv(PAUSE_ENV, spec)
    assert LatentFolderWriter(tmp_path, SUBSET)._pause is None
