"""amm-sample: bad inputs are one-line errors with exit code 2; a tiny end-to-end run (untrained
tiny VAE + tiny SGTT bundles, packaged MiniLM) writes GLB / npz, previews and metrics."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import torch
import trimesh
from PIL import Image

from amm_lightning import sample
from amm_lightning.bundles import bundle_hash
from sampling_bundle import tiny_vae_kwargs, write_net  # tests/: one tiny bundle writer



@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """(SGTT bundle made by export's complete_sgtt_bundle, holding vae/; another VAE bundle)."""
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
    from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS
    from amm_lightning.bundles import build_text_encoder_from_config, complete_sgtt_bundle, text_encoder_id

    root = tmp_path_factory.mktemp("sample_bundles")
    torch.manual_seed(0)
    kwargs = tiny_vae_kwargs()
    vae = DyMeshVAEFlex(**kwargs)
    with torch.no_grad():  # zero-initialised head: give the decoder some motion
        vae.head.weight.normal_(0.0, 0.02)
    stats = {k: {"mean": [0.0] * 32, "std": [1.0] * 32} for k in ("vertex", "traj")}
    vae_src = write_net(root / "vae_src", "DyMeshVAEFlex", vae, kwargs)
    (vae_src / "latent_stats.json").write_text(json.dumps(stats))
    other = write_net(root / "other_vae", "DyMeshVAEFlex", DyMeshVAEFlex(**kwargs), kwargs)
    (other / "latent_stats.json").write_text(json.dumps(stats))
    sgtt_kwargs = dict(SGTT_PRESETS["tiny"])
    sgtt_dir = write_net(root / "sgtt", "SGTT", SGTT(**sgtt_kwargs), sgtt_kwargs)
    # the packaged MiniLM (no download), cached per configuration for the CLI runs below
    encoder = build_text_encoder_from_config("minilm")
    complete_sgtt_bundle(sgtt_dir, {"vae_bundle": str(vae_src), "vae_bundle_hash": bundle_hash(vae_src),
                                    "text_encoder": text_encoder_id(encoder)})
    assert (sgtt_dir / "vae" / "model.safetensors").is_file()
    return sgtt_dir, other


@pytest.fixture(scope="module")
def sphere_obj(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sample_mesh") / "sphere.obj"
    s = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    s.apply_translation([5.0, 1.0, -2.0])  # own coordinates: not the unit cube
    s.export(path)
    return path


def _run(capsys, argv):
    try:
        code = sample.main([str(a) for a in argv])
    except SystemExit as e:  # argparse errors exit from the parser
        code = e.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _args(bundle, mesh, out, *extra, prompt="a ball bounces"):
    return ["--bundle", bundle, "--mesh", mesh, "--prompt", prompt, "--out", out, *extra]


def test_bad_inputs_exit_2_with_one_line(tmp_path, capsys, bundles, sphere_obj):
    sgtt_dir, other_vae = bundles
    (tmp_path / "points.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "junk.glb").write_bytes(b"this is not a mesh")
    wrong_version = tmp_path / "v3"
    wrong_version.mkdir()
    cfg = json.loads((sgtt_dir / "config.json").read_text())
    (wrong_version / "config.json").write_text(json.dumps({**cfg, "format_version": 3}))
    # a bundle whose vae/ was swapped for another VAE
    swapped = tmp_path / "swapped"
    shutil.copytree(sgtt_dir, swapped)
    shutil.copyfile(other_vae / "model.safetensors", swapped / "vae" / "model.safetensors")
    out = tmp_path / "o.glb"
    cases = [
        (_args(sgtt_dir, tmp_path / "points.ply", out), "no triangle faces"),
        (_args(sgtt_dir, tmp_path / "nan.obj", out), "NaN"),
        (_args(sgtt_dir, tmp_path / "junk.glb", out), "not a readable mesh"),
        (_args(sgtt_dir, tmp_path / "missing.obj", out), "no such file"),
        (_args(sgtt_dir, sphere_obj, out, prompt="   "), "only spaces"),
        (_args(sgtt_dir, sphere_obj, out, "--frames", "0"), "at least 1 frame"),
        (_args(sgtt_dir, sphere_obj, out, "--frames", "1.5"), "not a whole number"),
        (_args(sgtt_dir, sphere_obj, out, "--frames", "many"), "not a number"),
        (_args(sgtt_dir, sphere_obj, out, "--vae-bundle", other_vae), "does not belong together"),
        (_args(swapped, sphere_obj, out), "not the one this SGTT was trained with"),
        (_args(wrong_version, sphere_obj, out), "format_version 3"),
        (_args(sgtt_dir / "vae", sphere_obj, out), "needs an SGTT bundle"),
        (_args(sgtt_dir, sphere_obj, tmp_path / "o.fbx"), "cannot tell the format"),
        (_args(sgtt_dir, sphere_obj, out, "--format", "npz"), "does not end in .npz"),
        (_args(sgtt_dir, sphere_obj, out, "--preview", tmp_path / "p.png"), ".gif or .mp4"),
        (_args(sgtt_dir, sphere_obj, out, "--sampler", "rk4"), "invalid choice"),
        (_args(sgtt_dir, sphere_obj, out, "--device", "tpu:x"), "not a torch device"),
        (_args(sgtt_dir, sphere_obj, out, "--prompt", "\t "), "--prompt 2 is empty"),
    ]
    if not torch.cuda.is_available():
        cases.append((_args(sgtt_dir, sphere_obj, out, "--device", "cuda"), "CUDA is not available"))
    for argv, needle in cases:
        code, _, err = _run(capsys, argv)
        assert code == 2, (argv, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("amm-sample: error:"), err
        assert needle in lines[0], (needle, lines[0])
        assert "Traceback" not in err
    assert not out.exists()
    # mesh errors name the file
    code, _, err = _run(capsys, _args(sgtt_dir, tmp_path / "nan.obj", out))
    assert "nan.obj" in err
    # --debug: the exception itself, with its traceback
    with pytest.raises(sample.SampleError, match="only spaces"):
        sample.main([str(a) for a in _args(sgtt_dir, sphere_obj, out, "--debug", prompt=" ")])


def test_frames_are_rounded_up_to_chunks_and_trimmed():
    assert sample.chunk_plan(40) == (3, 48)
    assert sample.chunk_plan(48) == (3, 48)
    assert sample.chunk_plan(1) == (1, 16)
    assert sample.parse_frames("64") == 64 and sample.parse_frames("48.0") == 48
    paths = sample.output_paths("out/a.glb", "glb", 2, 2)
    assert [p.name for p in paths] == ["a_p0_s0.glb", "a_p0_s1.glb", "a_p1_s0.glb", "a_p1_s1.glb"]
    assert sample.output_paths("out/a.glb", "glb", 1, 1) == [Path("out/a.glb")]


def test_end_to_end_two_prompts_48_frames_glb_preview_metrics(tmp_path, capsys, bundles, sphere_obj):
    sgtt_dir, _ = bundles
    out = tmp_path / "gen" / "ball.glb"
    argv = ["--bundle", sgtt_dir, "--mesh", sphere_obj, "--prompt", "a ball bounces",
            "--prompt", "a ball spins", "--frames", 48, "--steps", 2, "--out", out,
            "--preview", tmp_path / "gen" / "ball.gif", "--preview-size", 48, "--fps", 24]
    code, stdout, err = _run(capsys, argv)
    assert code == 0, err
    mesh = trimesh.load(sphere_obj, process=False)
    for i in range(2):
        glb = tmp_path / "gen" / f"ball_p{i}_s0.glb"
        g = pygltflib.GLTF2().load(str(glb))
        prim = g.meshes[0].primitives[0]
        assert g.accessors[prim.attributes.POSITION].count == len(mesh.vertices)
        assert len(prim.targets) == 48
        assert g.accessors[g.animations[0].samplers[0].input].max[0] == pytest.approx(48 / 24)
        with Image.open(tmp_path / "gen" / f"ball_p{i}_s0.gif") as im:
            assert im.n_frames == 48 and im.size == (96, 48)  # input | generation
        assert (tmp_path / "gen" / f"ball_p{i}_s0_sheet.png").is_file()
    summary = json.loads((tmp_path / "gen" / "ball_metrics.json").read_text())
    assert [r["prompt"] for r in summary["results"]] == ["a ball bounces", "a ball spins"]
    assert set(summary["metrics_mean"]) >= {"amd", "rho_abn2", "lre", "sir"}
    assert np.isfinite(list(summary["metrics_mean"].values())).all()
    assert "LRE" in stdout and "wrote" in stdout
    assert "animate.flow" in stdout and "animate.decode" in stdout  # stage split

    # 40 frames: 3 chunks sampled, 40 kept; npz in the input's own coordinates, frame 0 = input
    npz = tmp_path / "gen" / "ball40.npz"
    code, stdout, err = _run(capsys, ["--bundle", sgtt_dir, "--mesh", sphere_obj, "--prompt", "a ball",
                                      "--frames", 40, "--steps", 2, "--out", npz, "--no-metrics"])
    assert code == 0, err
    assert "sampling 3 chunks (48 frames) and keeping the first 40" in stdout
    data = np.load(npz)
    assert data["vertices"].shape == (40, len(mesh.vertices), 3)
    np.testing.assert_allclose(data["vertices"][0], mesh.vertices, atol=1e-4)
    assert np.abs(data["vertices"][1:] - data["vertices"][:1]).max() > 0  # it moves


def test_chunk_rule_is_the_models():
    """sample.py keeps a torch-free copy of the chunk length: it must be the model's."""
    from amm_lightning.models.chunking import CHUNK_STRIDE, num_chunks_for
    from amm_lightning.sample import CHUNK_FRAMES, chunk_plan

    assert CHUNK_FRAMES == CHUNK_STRIDE
    for t in range(1, 130):
        assert chunk_plan(t) == (num_chunks_for(t), num_chunks_for(t) * CHUNK_STRIDE)


def test_rigidity_flag_projects_the_output_and_is_recorded(tmp_path, capsys, bundles, sphere_obj):
    """--rigidity W: the npz is the ARAP projection of the --rigidity 0 output (the bundle without
    a record defaults to 0, the paper), and the summary records the value used."""
    from amm_lightning.arap import arap_project

    sgtt_dir, _ = bundles
    outs = {}
    for r in (None, "0", "10"):
        npz = tmp_path / f"r{r}.npz"
        code, stdout, err = _run(capsys, _args(sgtt_dir, sphere_obj, npz, "--frames", 16, "--steps", 2,
                                          *(["--rigidity", r] if r is not None else [])))
        assert code == 0, err
        assert f"ARAP rigidity {0 if r is None else r}" in stdout
        outs[r] = np.load(npz)["vertices"]
        summary = json.loads((tmp_path / f"r{r}_metrics.json").read_text())
        assert summary["rigidity"] == (0.0 if r is None else float(r))
    assert np.array_equal(outs[None], outs["0"])
    mesh = trimesh.load(sphere_obj, process=False)
    expect = arap_project(outs["0"], np.asarray(mesh.vertices), np.asarray(mesh.faces), rigidity=10.0)
    assert np.abs(outs["10"] - expect).max() < 1e-4 * 3.0  # radius 3
    assert np.abs(outs["10"] - outs["0"]).max() > 1e-5
