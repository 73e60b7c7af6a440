"""amm-sample: a corpus of bad sampling inputs (issue 19). Each case must exit 2 with one line
`amm-sample: error: ...` naming the problem, no traceback, no output left behind, and every
input file (mesh, bundle) byte-identical afterwards. Run in-process through main(argv) on one
tiny bundle per session (conftest.tiny_sampling_bundle); bundle variants are copies."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from safetensors.torch import load_file, save_file

from amm_lightning import sample
from amm_lightning.bundles import bundle_hash


def _tree(root: Path) -> dict[str, str]:
    """Every file under root -> sha256 of its bytes (symlinks by target)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p)] = "link:" + os.readlink(p)
        elif p.is_file():
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[str(p)] = "dir"
    return out


def _sphere(path: Path, scale: float = 1.0) -> Path:
    s = trimesh.creation.icosphere(subdivisions=1, radius=scale)
    s.export(path)
    return path


def _copy_bundle(bundle: Path, root: Path) -> Path:
    dst = root / "bundle_copy"
    shutil.copytree(bundle, dst)
    return dst


def _rehash(sgtt_dir: Path) -> None:
    """Record the (changed) vae/ folder's hash and the SGTT's statistics digest, as an export
    of such a model would."""
    from amm_lightning.bundles import file_sha256

    cfg = json.loads((sgtt_dir / "config.json").read_text())
    cfg["vae_bundle"]["hash"] = bundle_hash(sgtt_dir / "vae")
    cfg["latent_stats_sha256"] = file_sha256(sgtt_dir / "latent_stats.json")
    (sgtt_dir / "config.json").write_text(json.dumps(cfg))


def _nan_weights(path: Path) -> None:
    tensors = load_file(str(path))
    save_file({k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
               for k, v in tensors.items()}, str(path))


def _edit_stats(sgtt_dir: Path, fn) -> None:
    """The same edit to the VAE's statistics and to the SGTT's own (the ones sampling uses)."""
    for p in (sgtt_dir / "vae" / "latent_stats.json", sgtt_dir / "latent_stats.json"):
        doc = json.loads(p.read_text())
        p.write_text(json.dumps({**fn({k: doc[k] for k in ("vertex", "traj")}),
                                 **{k: v for k, v in doc.items() if k not in ("vertex", "traj")}}))


def _lying_gltf(root: Path) -> Path:
    """A .gltf whose data-URI buffer claims 4x the bytes it holds."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    f = np.array([0, 1, 2], np.uint16)
    blob = v.tobytes() + f.tobytes() + b"\0\0"
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
           "buffers": [{"byteLength": 4 * len(blob),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                           {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 0]},
                         {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"}]}
    path = root / "lying.gltf"
    path.write_text(json.dumps(doc))
    return path


def _case(root: Path, bundle: Path, name: str):
    """-> (argv, expected text in the error line) for case ``name``; inputs made under root."""
    mesh = _sphere(root / "ball.obj")
    out = root / "out" / "ball.glb"
    base = ["--bundle", bundle, "--mesh", mesh, "--prompt", "a ball bounces", "--steps", "2", "--frames", "16"]
    a = lambda *extra, **kw: [*base, "--out", kw.get("out", out), *extra]  # noqa: E731
    glb = root / "ball.glb"
    if name.startswith(("out_is", "several", "hardlink", "symlink")):
        trimesh.creation.icosphere(subdivisions=1).export(glb)
    cases = {
        # ---- outputs that would destroy an input
        "out_is_mesh": lambda: ([*base[:3], glb, *base[4:], "--out", glb], "is the input --mesh"),
        "symlink_to_mesh": lambda: (os.symlink(glb, root / "link.glb"),
                                    [*base[:3], glb, *base[4:], "--out", root / "link.glb"])[1:] + ("is the input",),
        "hardlink_to_mesh": lambda: (os.link(glb, root / "hard.glb"),
                                     [*base[:3], glb, *base[4:], "--out", root / "hard.glb"])[1:] + ("is the input",),
        "several_prompts_hit_mesh": lambda: (shutil.copyfile(glb, root / "r_p1_s0.glb"),
                                             [*base[:3], root / "r_p1_s0.glb", *base[4:], "--prompt", "b",
                                              "--out", root / "r.glb"])[1:] + ("is the input --mesh",),
        "obj_frame_hits_mesh": lambda: (shutil.copyfile(mesh, root / "o_0003.obj"),
                                        [*base[:3], root / "o_0003.obj", *base[4:], "--out", root / "o.obj"]
                                        )[1:] + ("would overwrite the input",),
        "out_inside_bundle": lambda: (a(out=bundle / "x.glb"), "inside the input --bundle"),
        "preview_inside_bundle": lambda: (a("--preview", bundle / "vae" / "p.gif"), "inside the input --bundle"),
        "out_inside_vae_bundle": lambda: (a("--vae-bundle", bundle / "vae", out=bundle / "vae" / "y.npz"),
                                          "inside the input"),
        "preview_sheet_is_texture": lambda: ([*base[:3], _textured_gltf(root), *base[4:], "--out", out,
                                              "--preview", root / "p.gif"], "p_sheet.png"),
        # ---- outputs that cannot be written
        "out_parent_is_file": lambda: ((root / "f.txt").write_text("x"), a(out=root / "f.txt" / "x.glb"))[1:]
        + ("is a file, not a folder",),
        "out_is_folder": lambda: ((root / "d.glb").mkdir(), a(out=root / "d.glb"))[1:] + ("is a folder",),
        "out_in_proc": lambda: (a(out="/proc/amm_sample_test.glb"), "cannot write into /proc"),
        "preview_in_proc": lambda: (a("--preview", "/proc/amm_p.gif"), "cannot write into /proc"),
        "preview_under_file": lambda: ((root / "g.txt").write_text("x"),
                                       a("--preview", root / "g.txt" / "sub" / "p.gif"))[1:] + ("is a file",),
        "preview_not_gif": lambda: (a("--preview", root / "p.png"), ".gif or .mp4"),
        "preview_size_0": lambda: (a("--preview", root / "p.gif", "--preview-size", "0"), "--preview-size 0"),
        "preview_size_negative": lambda: (a("--preview", root / "p.gif", "--preview-size", "-8"), "--preview-size -8"),
        # ---- memory
        "preview_size_huge": lambda: (a("--preview", root / "p.gif", "--preview-size", "10000"), "needs about 41.7 GiB (preview"),
        "preview_size_absurd": lambda: (a("--preview", root / "p.gif", "--preview-size", "100000"), "between 16 and 16384"),
        "frames_huge": lambda: (a("--frames", "1000000"), "raise the limit (--memory-limit"),
        "num_samples_huge": lambda: (a("--num-samples", "3000", "--memory-limit", "1"), "over the 1 GiB limit"),
        "too_many_results": lambda: ([*a("--num-samples", "6000"), "--prompt", "b"], "at most 10000 per run"),
        "memory_limit_nan": lambda: (a("--memory-limit", "nan"), "--memory-limit nan"),
        "memory_limit_0": lambda: (a("--memory-limit", "0"), "--memory-limit 0"),
    }
    cases.update(_value_cases(root, bundle, base, out, a))
    return cases[name]()


def _value_cases(root: Path, bundle: Path, base: list, out: Path, a) -> dict:
    """Bad numbers, devices, meshes and bundles."""
    return {
        # ---- numbers
        "guidance_nan": lambda: (a("--guidance", "nan"), "--guidance nan: must be a finite number"),
        "guidance_inf": lambda: (a("--guidance", "inf"), "--guidance inf: must be a finite number"),
        "guidance_1e308": lambda: (a("--guidance", "1e308"), "must be between 0 and 100"),
        "guidance_negative": lambda: (a("--guidance", "-2"), "must be between 0 and 100"),
        "guidance_max_t_above_1": lambda: (a("--guidance-max-t", "1.5"),
                                           "--guidance-max-t 1.5: must be between 0 and 1"),
        "guidance_max_t_nan": lambda: (a("--guidance-max-t", "nan"), "--guidance-max-t nan: must be a finite number"),
        "rigidity_negative": lambda: (a("--rigidity", "-1"), "--rigidity -1: must be between 0 and 10000"),
        "rigidity_nan": lambda: (a("--rigidity", "nan"), "--rigidity nan: must be a finite number"),
        "fps_inf": lambda: (a("--fps", "inf"), "--fps inf"),
        "fps_zero": lambda: (a("--fps", "0"), "--fps 0"),
        "fps_nan": lambda: (a("--fps", "nan"), "--fps nan"),
        "steps_zero": lambda: (a("--steps", "0"), "--steps 0"),
        "steps_huge": lambda: (a("--steps", "1000000"), "--steps 1000000: must be between 1 and 10000"),
        "seed_negative": lambda: (a("--seed", "-1"), "--seed -1: must be between 0 and 9223372036854775807"),
        "seed_too_big": lambda: (a("--seed", str(2 ** 70)), "--seed"),
        "frames_zero": lambda: (a("--frames", "0"), "at least 1 frame"),
        "frames_inf": lambda: (a("--frames", "inf"), "not a whole number"),
        "num_samples_zero": lambda: (a("--num-samples", "0"), "--num-samples 0"),
        "blank_prompt": lambda: ([*a(), "--prompt", "  "], "--prompt 2 is empty"),
        # ---- devices
        "device_meta": lambda: (a("--device", "meta"), "--device meta"),
        "device_mps": lambda: (a("--device", "mps"), "--device mps"),
        "device_xpu": lambda: (a("--device", "xpu"), "--device xpu"),
        "device_garbage": lambda: (a("--device", "gpu!!"), "not a torch device"),
        # ---- meshes
        "coordinates_1e30": lambda: ([*base[:3], _sphere(root / "huge.obj", 1e30), *base[4:], "--out", out],
                                     "coordinates reach 1e+30"),
        "gltf_data_uri_lies": lambda: ([*base[:3], _lying_gltf(root), *base[4:], "--out", out],
                                       "claims 176 bytes but holds 44"),
        "mesh_missing": lambda: ([*base[:3], root / "nope.obj", *base[4:], "--out", out], "no such file"),
        "mesh_not_a_mesh": lambda: ((root / "junk.glb").write_bytes(b"junk"),
                                    [*base[:3], root / "junk.glb", *base[4:], "--out", out])[1:]
        + ("not a readable mesh",),
        "mesh_nan": lambda: ((root / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n"),
                             [*base[:3], root / "nan.obj", *base[4:], "--out", out])[1:] + ("NaN",),
        # ---- bundles
        "bundle_missing": lambda: ([*base[:1], root / "no_bundle", *base[2:], "--out", out], "bundle folder not found"),
        "stats_wrong_length": lambda: _bundle_case(root, bundle, base, out, "stats_len"),
        "stats_scaled_1e6": lambda: _bundle_case(root, bundle, base, out, "stats_scaled"),
        "own_stats_scaled_1e6": lambda: _bundle_case(root, bundle, base, out, "own_stats_scaled"),
        "sgtt_weights_nan": lambda: _bundle_case(root, bundle, base, out, "sgtt_nan"),
        "vae_weights_nan": lambda: _bundle_case(root, bundle, base, out, "vae_nan"),
        "text_encoder_bad_device": lambda: _bundle_case(root, bundle, base, out, "text_device"),
        "text_encoder_unknown": lambda: _bundle_case(root, bundle, base, out, "text_name"),
    }


def _textured_gltf(root: Path) -> Path:
    """A .gltf whose texture is p_sheet.png: the contact sheet of --preview p.gif would replace it."""
    path = _lying_gltf(root)
    doc = json.loads(path.read_text())
    doc["images"] = [{"uri": "p_sheet.png"}]
    (root / "p_sheet.png").write_bytes(b"\x89PNG not really")
    path.write_text(json.dumps(doc))
    return path


def _bundle_case(root: Path, bundle: Path, base: list, out: Path, kind: str):
    b = _copy_bundle(bundle, root)
    argv = [base[0], b, *base[2:], "--out", out]
    if kind == "stats_len":  # a bundle exported with 31 channels of statistics for 32 latents
        _edit_stats(b, lambda s: {k: {"mean": v["mean"][:31], "std": v["std"][:31]} for k, v in s.items()})
        _rehash(b)
        return argv, "latent statistics vertex.mean is shape (31,), the VAE's latents have 32"
    if kind == "stats_scaled":  # tampered after export: the hash covers latent_stats.json
        _edit_stats(b, lambda s: {k: {"mean": v["mean"], "std": [x * 1e6 for x in v["std"]]} for k, v in s.items()})
        return argv, "not the one this SGTT was trained with"
    if kind == "own_stats_scaled":  # only the SGTT's own statistics, the ones sampling uses
        p = b / "latent_stats.json"
        doc = json.loads(p.read_text())
        doc["traj"]["std"] = [x * 1e6 for x in doc["traj"]["std"]]
        p.write_text(json.dumps(doc))
        return argv, "its sha256 differs from config.json's latent_stats_sha256"
    if kind == "sgtt_nan":
        _nan_weights(b / "model.safetensors")
        return argv, "NaN/Inf after the first ODE step"
    if kind == "vae_nan":
        _nan_weights(b / "vae" / "model.safetensors")
        _rehash(b)
        return argv, "shape encoding is NaN/Inf"
    cfg = json.loads((b / "config.json").read_text())
    cfg["text_encoder"]["config"] = ({"name": "minilm", "device": "warp9"} if kind == "text_device"
                                     else {"name": "no-such-encoder"})
    (b / "config.json").write_text(json.dumps(cfg))
    return argv, "cannot build its text encoder"


CASES = ["out_is_mesh", "symlink_to_mesh", "hardlink_to_mesh", "several_prompts_hit_mesh", "obj_frame_hits_mesh",
         "out_inside_bundle", "preview_inside_bundle", "out_inside_vae_bundle", "preview_sheet_is_texture",
         "out_parent_is_file", "out_is_folder", "out_in_proc", "preview_in_proc", "preview_under_file",
         "preview_not_gif", "preview_size_0", "preview_size_negative", "preview_size_huge", "preview_size_absurd",
         "frames_huge",
         "num_samples_huge", "too_many_results", "memory_limit_nan", "memory_limit_0", "guidance_nan", "guidance_inf",
         "guidance_1e308", "guidance_negative", "guidance_max_t_above_1", "guidance_max_t_nan",
         "rigidity_negative", "rigidity_nan", "fps_inf", "fps_zero",
         "fps_nan", "steps_zero", "steps_huge",
         "seed_negative", "seed_too_big", "frames_zero", "frames_inf", "num_samples_zero", "blank_prompt",
         "device_meta", "device_mps", "device_xpu", "device_garbage", "coordinates_1e30", "gltf_data_uri_lies",
         "mesh_missing", "mesh_not_a_mesh", "mesh_nan", "bundle_missing", "stats_wrong_length",
         "stats_scaled_1e6", "own_stats_scaled_1e6", "sgtt_weights_nan", "vae_weights_nan", "text_encoder_bad_device",
         "text_encoder_unknown"]


def test_corpus_has_at_least_40_cases():
    assert len(set(CASES)) == len(CASES) >= 40


@pytest.mark.parametrize("name", CASES)
def test_bad_sampling_input(name, tmp_path, capsys, tiny_sampling_bundle):
    if "proc" in name and not Path("/proc/self").is_dir():
        pytest.skip("needs Linux /proc (a folder no file can be created in)")
    root = tmp_path / "case"
    root.mkdir()
    argv, needle = _case(root, tiny_sampling_bundle, name)
    before = {**_tree(root), **_tree(tiny_sampling_bundle)}
    try:
        code = sample.main([str(x) for x in argv])
    except SystemExit as e:  # argparse refusals
        code = e.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("amm-sample: warning:")]
    assert code == 2, (name, err)
    assert len(lines) == 1 and lines[0].startswith("amm-sample: error:"), (name, err)
    assert needle in lines[0], (name, needle, lines[0])
    assert "Traceback" not in err
    after = {**_tree(root), **_tree(tiny_sampling_bundle)}
    assert after == before, (name, set(after) ^ set(before))  # nothing written, inputs unchanged
