"""Hostile and malformed bundles are refused before anything runs (issue 10, security).

Every hostile payload would create a marker file if any part of it were executed (by the old
hydra.utils.instantiate path, or by unpickling); each must be refused by amm-eval with exit
status 2, a one-line message and no marker. Malformed bundles get the same treatment."""

from __future__ import annotations

import json
import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from amm_lightning import bundles as B
from amm_lightning.evaluate import main as eval_main
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

TINY = {"preset": "tiny"}
LEGACY_TARGET = "amm_lightning.models.dymesh_vae.DyMeshVAEFlex"


class _Touch:
    """Unpickling this runs `touch <marker>`."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def tiny_state():
    torch.manual_seed(0)
    return {k: v.contiguous() for k, v in DyMeshVAEFlex(**TINY).state_dict().items()}


def _bundle(root: Path, config, weights: bytes | dict | None = None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    if isinstance(config, (bytes, str)):
        (root / B.CONFIG_NAME).write_bytes(config if isinstance(config, bytes) else config.encode())
    else:
        (root / B.CONFIG_NAME).write_text(json.dumps(config))
    if isinstance(weights, dict):
        save_file(weights, str(root / B.WEIGHTS_NAME))
    elif weights is not None:
        (root / B.WEIGHTS_NAME).write_bytes(weights)
    return root


def _v2(kwargs, **extra):
    return {"format_version": 2, "net": {"class": "DyMeshVAEFlex", "kwargs": kwargs}, **extra}


def _refused(bundle: Path, capsys, match: str = "") -> str:
    rc = eval_main(["--bundle", str(bundle), "--shards", str(bundle / "no-shards"), "--device", "cpu"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err.startswith("amm-eval: error: ") and "\n" not in err and "Traceback" not in err, err
    assert match.lower() in err.lower(), err
    return err


def _hostile_configs(marker: Path) -> dict[str, dict]:
    touch = f"touch {marker}"
    sys_call = {"_target_": "os.system", "_args_": [touch]}
    path_touch = {"_target_": "pathlib.Path.touch", "_args_": [str(marker)]}
    return {
        # pass a prefix check on "amm_lightning.models." but resolve elsewhere by attribute walk
        # (the first two created the marker through the format-1 loader's hydra.utils.instantiate)
        "prefix_walk": {"format_version": 1, "net": {
            "_target_": "amm_lightning.models.dymesh_vae.torch.hub.Path.touch", "_args_": [str(marker)]}},
        "prefix_walk_copy": {"format_version": 1, "net": {
            "_target_": "amm_lightning.models.dymesh_vae.torch.serialization.shutil.copyfile",
            "_args_": [__file__, str(marker)]}},
        "prefix_walk_system": {"format_version": 1, "net": {
            "_target_": "amm_lightning.models.dymesh_vae.torch.serialization.os.system", "_args_": [touch]}},
        # a nested object in a keyword of the exact network class (created the marker before)
        "nested_path_touch_v1": {"format_version": 1, "net": {
            "_target_": LEGACY_TARGET, "preset": "tiny", "width": path_touch}},
        "prefix_walk_v2_class": _v2({}) | {"net": {"class": "amm_lightning.models.dymesh_vae.os.system",
                                                   "kwargs": {}}},
        "nested_target_in_kwarg_v1": {"format_version": 1, "net": {
            "_target_": LEGACY_TARGET, "preset": "tiny", "width": sys_call}},
        "nested_target_in_kwarg_v2": _v2({"preset": "tiny", "width": sys_call}),
        "target_in_list": _v2({"preset": "tiny", "grad_checkpoint": [sys_call]}),
        "args_on_exact_target": {"format_version": 1, "net": {"_target_": LEGACY_TARGET,
                                                              "_args_": [sys_call]}},
        "partial": {"format_version": 1, "net": {"_target_": LEGACY_TARGET, "_partial_": True,
                                                 "preset": {"_target_": "builtins.exec",
                                                            "_args_": [f"import os; os.system('{touch}')"]}}},
        "eval_string": _v2({"preset": "tiny"}) | {"net": {"_target_": "builtins.eval",
                                                          "_args_": [f"__import__('os').system('{touch}')"]}},
        "pickle_loads_inline": {"format_version": 1, "net": {"_target_": "pickle.loads", "_args_": [
            pickle.dumps(_Touch(marker), protocol=0).decode("latin-1")]}},
        "top_level_target": _v2({"preset": "tiny"}, _target_="os.system", _args_=[touch]),
        "recursive_flag": _v2({"preset": "tiny"}) | {"net": {"class": "DyMeshVAEFlex", "kwargs": {
            "preset": "tiny"}, "_recursive_": True}},
        "dunder_kwarg": _v2({"preset": "tiny", "__class__": sys_call}),
        "target_in_latent_meta": _v2({"preset": "tiny"}, meta={"hook": sys_call}),
    }


HOSTILE_NAMES = list(_hostile_configs(Path("m")))


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_hostile_config_is_refused_and_runs_nothing(name, tmp_path, tiny_state, capsys):
    marker = tmp_path / "MARKER"
    bundle = _bundle(tmp_path / "b", _hostile_configs(marker)[name], tiny_state)
    _refused(bundle, capsys)
    assert not marker.exists(), f"{name}: the payload ran"


def test_pickle_in_place_of_weights_is_never_unpickled(tmp_path, capsys):
    marker = tmp_path / "MARKER"
    for i, payload in enumerate([pickle.dumps(_Touch(marker)), pickle.dumps(_Touch(marker), protocol=0)]):
        bundle = _bundle(tmp_path / f"raw{i}", _v2(TINY), payload)
        _refused(bundle, capsys, "not a safetensors file")
    # a torch.save zip with a malicious pickle inside: refused by the header check too
    torch.save({"w": _Touch(marker)}, tmp_path / "evil.pt")
    bundle = _bundle(tmp_path / "zip", _v2(TINY), (tmp_path / "evil.pt").read_bytes())
    _refused(bundle, capsys, "not a safetensors file")
    assert not marker.exists()


def test_pickle_in_place_of_latent_stats_is_refused(tmp_path, tiny_state, capsys):
    marker = tmp_path / "MARKER"
    bundle = _bundle(tmp_path / "b", _v2(TINY), tiny_state)
    (bundle / B.LATENT_STATS_WEIGHTS_NAME).write_bytes(pickle.dumps(_Touch(marker)))
    _refused(bundle, capsys, "latent_stats.safetensors")
    assert not marker.exists()


def _header_file(header: dict | bytes, data: bytes = b"", claimed: int | None = None) -> bytes:
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<Q", len(raw) if claimed is None else claimed) + raw + data


def _malformed(tiny_state) -> dict[str, tuple[object, object, str]]:
    """name -> (config, weights, expected words in the message)."""
    wrong_shape = dict(tiny_state)
    k0 = next(k for k, v in tiny_state.items() if v.ndim == 2)
    wrong_shape[k0] = torch.zeros(wrong_shape[k0].shape[0] + 1, wrong_shape[k0].shape[1])
    missing = dict(tiny_state)
    missing.pop(k0)
    extra = dict(tiny_state, surprise=torch.zeros(1))
    wrong_dtype = dict(tiny_state, **{k0: torch.zeros(tiny_state[k0].shape, dtype=torch.int32)})
    good = _v2(TINY)
    return {
        "bad_json": ("{not json", tiny_state, "not valid JSON"),
        "json_list": ([1, 2], tiny_state, "JSON object"),
        "json_string": ('"net"', tiny_state, "JSON object"),
        "empty_config": ("", tiny_state, "empty"),
        "not_utf8": (b"\xff\xfe\x00{", tiny_state, "UTF-8"),
        "nan_in_json": ('{"format_version": 2, "net": {"class": "DyMeshVAEFlex", "kwargs": '
                        '{"gamma": NaN}}}', tiny_state, "non-finite"),
        "deep_nesting": ('{"format_version": 2, "net": {"class": "DyMeshVAEFlex", "kwargs": '
                         '{"preset": ' + "[" * 100000 + "]" * 100000 + "}}}", tiny_state, ""),
        "missing_net": ({"format_version": 2}, tiny_state, "missing key 'net'"),
        "net_not_object": ({"format_version": 2, "net": "DyMeshVAEFlex"}, tiny_state, "JSON object"),
        "unknown_class": (_v2(TINY) | {"net": {"class": "Nope", "kwargs": {}}}, tiny_state, "not registered"),
        "unknown_kwarg": (_v2({"preset": "tiny", "bogus": 1}), tiny_state, "no keyword 'bogus'"),
        "wrong_kwarg_type": (_v2({"preset": "tiny", "width": "abc"}), tiny_state, "'width' must be"),
        "bool_for_int": (_v2({"preset": "tiny", "width": True}), tiny_state, "'width' must be"),
        "constructor_rejects": (_v2({"preset": "nope"}), tiny_state, "cannot build"),
        "future_version": (good | {"format_version": 99}, tiny_state, "format_version"),
        "missing_weights": (good, None, "weights file not found"),
        "empty_weights": (good, b"", "truncated or empty"),
        "garbage_weights": (good, os.urandom(4096), "not a safetensors file"),
        "huge_header_claim": (good, _header_file({}, claimed=1 << 62), "header claims"),
        "header_not_json": (good, _header_file(b"\x00" * 16), "header is not JSON"),
        "header_is_list": (good, _header_file(b"[]"), "not a JSON object"),
        "tensor_beyond_file": (good, _header_file({"w": {"dtype": "F32", "shape": [1 << 40],
                                                         "data_offsets": [0, 4 << 40]}}), "truncated"),
        "offsets_vs_shape": (good, _header_file({"w": {"dtype": "F32", "shape": [4],
                                                       "data_offsets": [0, 8]}}, b"\0" * 8), "claims bytes"),
        "unknown_dtype": (good, _header_file({"w": {"dtype": "OBJ", "shape": [1],
                                                    "data_offsets": [0, 1]}}, b"\0"), "unknown dtype"),
        "wrong_shape": (good, wrong_shape, "has shape"),
        "missing_tensor": (good, missing, "missing"),
        "unexpected_tensor": (good, extra, "unexpected"),
        "wrong_dtype": (good, wrong_dtype, "is I32, expected torch.float32"),
        "config_larger_than_weights": (_v2({"preset": "tiny", "width": 4096}), tiny_state, "larger than its weights"),
    }


MALFORMED_NAMES = list(_malformed({"a": torch.zeros(2, 2)}))


@pytest.mark.parametrize("name", MALFORMED_NAMES)
def test_malformed_bundle_is_one_line_exit_2(name, tmp_path, tiny_state, capsys):
    config, weights, words = _malformed(tiny_state)[name]
    bundle = _bundle(tmp_path / "b", config, weights)
    _refused(bundle, capsys, words)


def test_truncated_safetensors_is_refused(tmp_path, tiny_state, capsys):
    full = _bundle(tmp_path / "full", _v2(TINY), tiny_state)
    data = (full / B.WEIGHTS_NAME).read_bytes()
    for cut in (4, 12, len(data) // 2, len(data) - 1):
        bundle = _bundle(tmp_path / f"cut{cut}", _v2(TINY), data[:cut])
        _refused(bundle, capsys, B.WEIGHTS_NAME)


def test_missing_bundle_folder(tmp_path, capsys):
    _refused(tmp_path / "nowhere", capsys, "bundle folder not found")


def test_good_bundles_load_v2_and_legacy_v1(tmp_path, tiny_state):
    v2 = B.load_bundle(_bundle(tmp_path / "v2", _v2(TINY, ema=True, global_step=3), tiny_state))
    v1 = B.load_bundle(_bundle(tmp_path / "v1", {"format_version": 1, "ema": False, "global_step": 0,
                                                 "net": {"_target_": LEGACY_TARGET, **TINY}}, tiny_state))
    for b in (v2, v1):
        assert isinstance(b.net, DyMeshVAEFlex) and not b.net.training
        assert b.net_class == "DyMeshVAEFlex" and b.net_kwargs == TINY
        for k, v in b.net.state_dict().items():
            torch.testing.assert_close(v, tiny_state[k])
    assert v2.format_version == 2 and v1.format_version == 1 and v2.config["global_step"] == 3


def test_debug_flag_shows_the_traceback(tmp_path, tiny_state):
    bundle = _bundle(tmp_path / "b", _v2({"preset": "tiny", "bogus": 1}), tiny_state)
    with pytest.raises(B.BundleError, match="no keyword 'bogus'"):
        eval_main(["--bundle", str(bundle), "--shards", "x", "--debug"])


def test_cli_process_exit_code_and_single_line(repo_root, tmp_path):
    """The installed entry point as users run it: exit status 2, one stderr line, no traceback."""
    marker = tmp_path / "MARKER"
    bundle = _bundle(tmp_path / "b", _hostile_configs(marker)["prefix_walk"], b"")
    out = subprocess.run([sys.executable, "-m", "amm_lightning.evaluate", "--bundle", str(bundle),
                          "--shards", str(tmp_path)], cwd=repo_root, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
    assert not marker.exists()


def test_registry_is_one_line_and_signature_driven():
    class Toy(torch.nn.Module):
        def __init__(self, width: int, act: str = "gelu", scale: float | None = None,
                     sizes: list[int] | None = None, hook: torch.nn.Module | None = None):
            super().__init__()
            self.lin = torch.nn.Linear(width, width)

    try:
        spec = B.register_network("Toy", Toy)
        assert set(spec.kwarg_kinds) == {"width", "act", "scale", "sizes"}  # no JSON fits `hook`
        assert spec.required == {"width"}
        assert B.check_network_kwargs("Toy", {"width": 2, "scale": 1}, "t") == {"width": 2, "scale": 1}
        for bad, words in [({}, "needs keyword"), ({"width": 2.5}, "must be int"),
                           ({"width": 2, "hook": None}, "no keyword 'hook'"),
                           ({"width": 2, "sizes": [{"_target_": "os.system"}]}, "refused")]:
            with pytest.raises(B.BundleError, match=words):
                B.check_network_kwargs("Toy", bad, "t")
    finally:
        B.NETWORK_REGISTRY.pop("Toy", None)


@pytest.mark.parametrize("change", [{"width": 16384}, {"depth": 1_000_000}, {"depth": 3}])
def test_sgtt_config_is_checked_against_the_weights_before_building(tmp_path, change):
    """A config that does not fit its weights is refused from the header and a build on the
    meta device: seconds and no memory, where building it for real would take GBs (width
    16384: 6.6 GB) or minutes (depth 1e6)."""
    import resource
    import time

    from torch.nn.modules import module as nn_module

    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS

    kwargs = dict(SGTT_PRESETS["tiny"])
    bundle = _bundle(tmp_path / "sgtt", {"format_version": 2, "net": {"class": "SGTT", "kwargs": kwargs}},
                     SGTT.from_preset("tiny").state_dict())
    assert B.load_bundle(bundle).net_class == "SGTT"
    (bundle / B.CONFIG_NAME).write_text(json.dumps({"format_version": 2, "net": {
        "class": "SGTT", "kwargs": {**kwargs, **change}}}))
    rss0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter()
    with pytest.raises(B.BundleError, match="larger than its weights|weights do not match") as e:
        B.load_bundle(bundle)
    seconds = time.perf_counter() - t0
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert seconds < 5 and grown_mb < 200, (seconds, grown_mb)
    assert len(str(e.value).splitlines()) == 1 and str(bundle) in str(e.value)
    # the construction budget's hooks are gone again
    assert not nn_module._global_parameter_registration_hooks
    assert not nn_module._global_buffer_registration_hooks
