"""An export folder that already holds files is refused (one line, exit 2) unless
--overwrite: cached latents and SGTT runs are tied to a VAE bundle's hash, so replacing it
silently would orphan them."""
from __future__ import annotations

from amm_lightning import bundles as B
from test_export_checkpoints import _export, _run_folder


def test_export_refuses_a_folder_with_a_bundle_unless_overwrite(tmp_path, capsys):
    ckpt, _ = _run_folder(tmp_path / "run")
    out = tmp_path / "bundle"
    assert _export([str(ckpt), "--out", str(out)], capsys)[0] == 0
    before = (out / B.WEIGHTS_NAME).stat().st_mtime_ns
    rc, err = _export([str(ckpt), "--out", str(out)], capsys)
    assert rc == 2 and err == (f"amm-export: error: {out}: already holds a bundle; pass --overwrite to "
                               "replace it, or choose another folder"), err
    assert (out / B.WEIGHTS_NAME).stat().st_mtime_ns == before  # untouched
    rc, err = _export([str(ckpt), "--out", str(out), "--overwrite"], capsys)
    assert rc == 0, err
    B.load_bundle(out)


def test_export_refuses_a_folder_with_other_files(tmp_path, capsys):
    ckpt, _ = _run_folder(tmp_path / "run")
    out = tmp_path / "notes"
    out.mkdir()
    (out / "todo.txt").write_text("mine")
    rc, err = _export([str(ckpt), "--out", str(out)], capsys)
    assert rc == 2 and f"{out}: already holds files; pass --overwrite" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["todo.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder is fine
    assert _export([str(ckpt), "--out", str(empty)], capsys)[0] == 0
