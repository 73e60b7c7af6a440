"""Collecting inputs: globs and folder walks over symlinks terminate and list each file once."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data_prep.sources import collect_sources, expand_glob

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def looped(tmp_path):
    """raw/a/x.npz, raw/a/b/y.npz, and two links back up the tree in every folder
    (glob.glob's `**` would follow them 2**40 times)."""
    raw = tmp_path / "raw"
    (raw / "a" / "b").mkdir(parents=True)
    for f in (raw / "a" / "x.npz", raw / "a" / "b" / "y.npz"):
        np.savez(f, vertices=np.zeros((2, 3, 3), np.float32), faces=np.array([[0, 1, 2]]))
    for d in (raw / "a", raw / "a" / "b"):
        os.symlink("..", d / "up")
        os.symlink(str(raw), d / "top")
    os.symlink(str(tmp_path / "missing"), raw / "dangling")
    return raw


def collect_in_subprocess(inputs, timeout=60):
    """collect_sources in a child, so a walk that never ends fails the test instead of hanging it."""
    code = ("import json, sys; from data_prep.sources import collect_sources; "
            "specs, rejected, _ = collect_sources(sys.argv[1:]); "
            "print(json.dumps([[s.source for s in specs], rejected]))")
    out = subprocess.run([sys.executable, "-c", code, *map(str, inputs)], cwd=REPO,
                         capture_output=True, text=True, timeout=timeout, check=True)
    return json.loads(out.stdout)


def test_recursive_glob_over_a_symlink_loop_terminates(looped):
    names, rejected = collect_in_subprocess([looped / "**" / "*.npz"])
    assert names == ["x.npz", "y.npz"] and rejected == []


def test_folder_walk_over_a_symlink_loop_lists_each_file_once(looped):
    names, rejected = collect_in_subprocess([looped])
    assert names == ["a/b/y.npz", "a/x.npz"] and rejected == []


def test_expand_glob_matches_glob_semantics(tmp_path):
    (tmp_path / "d" / "e").mkdir(parents=True)
    for rel in ("one.glb", "d/two.glb", "d/e/three.glb", "d/e/note.txt", ".hidden.glb"):
        (tmp_path / rel).write_text("x")
    (tmp_path / ".h").mkdir()
    (tmp_path / ".h" / "four.glb").write_text("x")
    rel = lambda ps: sorted(str(p.relative_to(tmp_path)) for p in ps)  # noqa: E731
    assert rel(expand_glob(str(tmp_path / "**" / "*.glb"))) == ["d/e/three.glb", "d/two.glb", "one.glb"]
    assert rel(expand_glob(str(tmp_path / "*.glb"))) == ["one.glb"]
    assert rel(expand_glob(str(tmp_path / ".*.glb"))) == [".hidden.glb"]
    assert rel(expand_glob(str(tmp_path / "d" / "*" / "*.txt"))) == ["d/e/note.txt"]
    assert rel(expand_glob(str(tmp_path / "d" / "**"))) == ["d", "d/e", "d/e/note.txt",
                                                           "d/e/three.glb", "d/two.glb"]
    assert expand_glob(str(tmp_path / "nothing" / "**" / "*.glb")) == []


def test_a_folder_linked_twice_is_collected_once(tmp_path):
    real = tmp_path / "store" / "clips"
    real.mkdir(parents=True)
    np.savez(real / "c.npz", vertices=np.zeros((2, 3, 3), np.float32), faces=np.array([[0, 1, 2]]))
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    os.symlink(str(real), corpus / "link1")
    os.symlink(str(real), corpus / "link2")
    specs, rejected, _ = collect_sources([corpus])
    assert [s.source for s in specs] == ["link1/c.npz"] and rejected == []
