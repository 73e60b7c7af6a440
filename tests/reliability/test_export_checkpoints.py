"""amm-export: checkpoints only through torch.load(weights_only=True), one-line refusals with
exit status 2, the run config looked up in the run folder only, and a bundle that loads."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from amm_lightning import bundles as B
from amm_lightning.export import main as export_main
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

NET_CFG = {"_target_": "amm_lightning.models.dymesh_vae.DyMeshVAEFlex", "preset": "tiny", "width": 48,
           "num_heads": 2, "dec_blocks": 2}


class _Touch:
    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _run_folder(root: Path, net_cfg: dict = NET_CFG) -> tuple[Path, dict]:
    """A run folder as train.py leaves it: config_resolved.yaml + checkpoints/last.ckpt."""
    (root / "checkpoints").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create({"model": {"net": net_cfg}}), root / "config_resolved.yaml")
    torch.manual_seed(0)
    kwargs = {k: v for k, v in net_cfg.items() if k != "_target_"}
    sd = DyMeshVAEFlex(**kwargs).state_dict()
    ema = {k: v + 1.0 for k, v in sd.items() if v.is_floating_point()}
    torch.save({"state_dict": {f"net.{k}": v for k, v in sd.items()}, "global_step": 7,
                "ema_state_dict": {"shadow": ema, "num_updates": 7}}, root / "checkpoints" / "last.ckpt")
    return root / "checkpoints" / "last.ckpt", ema


def _export(args: list[str], capsys) -> tuple[int, str]:
    try:
        rc = export_main(args)
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err.strip()


def test_export_writes_a_class_named_bundle_that_loads(tmp_path, capsys):
    ckpt, ema = _run_folder(tmp_path / "run")
    rc, err = _export([str(ckpt), "--out", str(tmp_path / "bundle")], capsys)
    assert rc == 0, err
    cfg = B.read_json(tmp_path / "bundle" / B.CONFIG_NAME)
    assert cfg["format_version"] == B.BUNDLE_FORMAT_VERSION == 2
    assert cfg["net"] == {"class": "DyMeshVAEFlex",
                          "kwargs": {"preset": "tiny", "width": 48, "num_heads": 2, "dec_blocks": 2}}
    assert cfg["ema"] is True and cfg["global_step"] == 7
    loaded = B.load_bundle(tmp_path / "bundle")
    for k, v in loaded.net.state_dict().items():
        if k in ema:
            torch.testing.assert_close(v, ema[k])  # the EMA weights were exported
    assert not list((tmp_path / "bundle").glob(".*tmp*"))  # no temp files left behind


def _bad_checkpoints(tmp_path: Path, marker: Path) -> dict[str, tuple[Path, str]]:
    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"net.w": torch.zeros(4)}, "global_step": 1}, good)
    data = good.read_bytes()
    files = {"missing": (None, "checkpoint not found"),
             "empty": (b"", "empty"),
             "truncated": (data[: len(data) // 2], "cannot read checkpoint"),
             "truncated_header": (data[:3], "not a torch.save checkpoint"),
             "raw_pickle": (pickle.dumps({"state_dict": _Touch(marker)}), "not a torch.save checkpoint"),
             "garbage": (os.urandom(2048), "not a torch.save checkpoint")}
    torch.save({"state_dict": {"net.w": _Touch(marker)}}, tmp_path / "evil.ckpt")
    files["zip_with_code"] = ((tmp_path / "evil.ckpt").read_bytes(), "cannot read checkpoint")
    torch.save([1, 2], tmp_path / "list.ckpt")
    files["not_a_dict"] = ((tmp_path / "list.ckpt").read_bytes(), "not a dict")
    torch.save({"global_step": 1}, tmp_path / "nosd.ckpt")
    files["no_state_dict"] = ((tmp_path / "nosd.ckpt").read_bytes(), "no state_dict")
    out = {}
    for name, (content, words) in files.items():
        run = tmp_path / name
        (run / "checkpoints").mkdir(parents=True)
        OmegaConf.save(OmegaConf.create({"model": {"net": NET_CFG}}), run / "config_resolved.yaml")
        path = run / "checkpoints" / "last.ckpt"
        if content is not None:
            path.write_bytes(content)
        out[name] = (path, words)
    return out


def test_bad_checkpoints_are_one_line_exit_2_and_run_nothing(tmp_path, capsys):
    marker = tmp_path / "MARKER"
    for name, (ckpt, words) in _bad_checkpoints(tmp_path, marker).items():
        rc, err = _export([str(ckpt), "--out", str(tmp_path / "out" / name)], capsys)
        assert rc == 2, (name, err)
        assert err.startswith("amm-export: error: ") and "\n" not in err and "Traceback" not in err, err
        assert words in err and str(ckpt) in err, (name, err)
        assert not (tmp_path / "out" / name / B.CONFIG_NAME).exists()
    assert not marker.exists()


def test_config_is_not_searched_above_the_run_folder(tmp_path, capsys):
    ckpt, _ = _run_folder(tmp_path / "a" / "run")
    (tmp_path / "a" / "run" / "config_resolved.yaml").rename(tmp_path / "a" / "config_resolved.yaml")
    rc, err = _export([str(ckpt), "--out", str(tmp_path / "out")], capsys)
    assert rc == 2 and "no config_resolved.yaml" in err and "--config" in err, err
    rc, err = _export([str(ckpt), "--out", str(tmp_path / "out"),
                       "--config", str(tmp_path / "a" / "config_resolved.yaml")], capsys)
    assert rc == 0, err


def test_unregistered_or_hostile_run_config_is_refused(tmp_path, capsys):
    for i, net in enumerate([dict(NET_CFG, _target_="amm_lightning.models.dymesh_vae.torch.hub.Path.touch"),
                             dict(NET_CFG, width={"_target_": "pathlib.Path.touch"}),
                             dict(NET_CFG, bogus=1)]):
        ckpt, _ = _run_folder(tmp_path / f"r{i}", NET_CFG)
        OmegaConf.save(OmegaConf.create({"model": {"net": net}}), tmp_path / f"r{i}" / "config_resolved.yaml")
        rc, err = _export([str(ckpt), "--out", str(tmp_path / f"o{i}")], capsys)
        assert rc == 2 and "\n" not in err, err


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(B.BundleError, match="checkpoint not found"):
        export_main([str(tmp_path / "nope.ckpt"), "--out", str(tmp_path / "o"), "--debug"])
