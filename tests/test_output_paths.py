"""The output rules of issue 19 outside amm-sample: amm-eval --generated, encode_latents --out and
data_prep --out refuse an output that is an input or lies inside an input folder (one line, exit
2, the inputs byte-identical, nothing written), checked before anything is loaded."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from amm_lightning.io.output_paths import OutputPathError, check_outputs


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def _one_line_exit_2(code, err: str, prog: str, needle: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error:"), err
    assert needle in lines[0], (needle, lines[0])
    assert "Traceback" not in err


def _npz(path: Path) -> Path:
    v = np.random.default_rng(0).normal(size=(4, 3, 3)).astype(np.float32)
    np.savez(path, vertices=v, faces=np.array([[0, 1, 2]]), fps=np.float32(30))
    return path


@pytest.mark.parametrize("case", ["json_is_input", "json_inside_input_folder", "preview_inside_input_folder",
                                  "json_under_a_file"])
def test_eval_generated_outputs(case, tmp_path, capsys):
    from amm_lightning.evaluate import main

    folder = tmp_path / "samples"
    folder.mkdir()
    a = _npz(folder / "a.npz")
    (tmp_path / "f.txt").write_text("x")
    argv = {"json_is_input": ["--generated", str(a), "--json", str(a)],
            "json_inside_input_folder": ["--generated", str(folder), "--json", str(folder / "r.json")],
            "preview_inside_input_folder": ["--generated", str(folder), "--preview", str(folder / "prev")],
            "json_under_a_file": ["--generated", str(a), "--json", str(tmp_path / "f.txt" / "r.json")]}[case]
    needle = {"json_is_input": "is the input --generated", "json_inside_input_folder": "inside the input",
              "preview_inside_input_folder": "inside the input", "json_under_a_file": "is a file"}[case]
    before = _snapshot(tmp_path)
    _one_line_exit_2(main(argv), capsys.readouterr().err, "amm-eval", needle)
    assert _snapshot(tmp_path) == before
    # next to the inputs (not inside) is fine
    assert main(["--generated", str(folder), "--json", str(tmp_path / "r.json")]) == 0


@pytest.mark.parametrize("case", ["out_is_the_raw_subset", "out_inside_shards", "out_inside_bundle"])
def test_encode_latents_out(case, tmp_path, capsys):
    from amm_lightning.encode_latents import main

    shards = tmp_path / "data" / "DM_16v_16f_train"
    shards.mkdir(parents=True)
    (shards / "DM_16v_16f_train-000000.tar").write_bytes(b"")  # never opened: refused first
    bundle = tmp_path / "vae"
    bundle.mkdir()
    out = {"out_is_the_raw_subset": tmp_path / "data", "out_inside_shards": shards / "lat",
           "out_inside_bundle": bundle / "lat"}[case]
    before = _snapshot(tmp_path)
    code = main(["--bundle", str(bundle), "--shards", str(shards / "*.tar"), "--out", str(out)])
    _one_line_exit_2(code, capsys.readouterr().err, "encode_latents", "inside the input")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("case", ["out_inside_input_folder", "out_is_input_folder", "out_is_input_file",
                                  "out_inside_glob_folder", "out_is_a_file"])
def test_data_prep_out(case, tmp_path, capsys):
    from data_prep.cli import main

    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "a.glb").write_bytes(b"glTF")
    os.symlink(raw, tmp_path / "link")
    inputs, out = {"out_inside_input_folder": ([raw], raw / "shards"),
                   "out_is_input_folder": ([raw], tmp_path / "link"),
                   "out_is_input_file": ([raw / "a.glb"], raw / "a.glb"),
                   "out_inside_glob_folder": ([tmp_path / "r*"], raw / "x"),
                   "out_is_a_file": ([raw], tmp_path / "notes.txt")}[case]
    (tmp_path / "notes.txt").write_text("mine")
    before = _snapshot(tmp_path)
    code = main([*map(str, inputs), "--out", str(out)])
    needle = "is a file" if case == "out_is_a_file" else "input"
    _one_line_exit_2(code, capsys.readouterr().err, "amm-prep", needle)
    assert _snapshot(tmp_path) == before


def test_check_outputs_rules(tmp_path):
    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\n")
    check_outputs([("--out", tmp_path / "new" / "a.glb", "file")], [("--mesh", mesh)])  # fine, nothing made
    assert not (tmp_path / "new").exists()
    with pytest.raises(OutputPathError, match="the same file as --out"):
        check_outputs([("--out", tmp_path / "a.glb", "file"), ("--preview", tmp_path / "b" / ".." / "a.glb", "file")])
    with pytest.raises(OutputPathError, match="is the input --mesh"):
        check_outputs([("--out", tmp_path / "." / "m.obj", "file")], [("--mesh", mesh)])
