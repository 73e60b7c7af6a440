"""amm_lightning.Animator (the Python sampling API) and what amm-sample builds on it: the same
numbers as animate() called directly and as the CLI, mesh inputs (path / trimesh / arrays),
seed vs generator, the per-step callback and progress bar, the README snippet, the prompt
truncation warning, no partial output on failure, and the memory limit seen from outside
(peak RSS of a refused oversized request)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from amm_lightning import Animator, sample
from amm_lightning.animate import animate
from amm_lightning.bundles import load_sampling_bundle
from amm_lightning.io import load_static_mesh

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def animator(tiny_sampling_bundle):
    return Animator.from_bundle(tiny_sampling_bundle, device="cpu")


@pytest.fixture(scope="module")
def ball(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("animator_mesh") / "ball.obj"
    s = trimesh.creation.icosphere(subdivisions=1, radius=2.0)
    s.apply_translation([1.0, -3.0, 0.5])
    s.export(path)
    return path


def test_same_numbers_as_animate_and_as_the_cli(animator, tiny_sampling_bundle, ball, tmp_path, capsys):
    steps = []
    res = animator(ball, ["a ball bounces", "a ball spins"], num_frames=20, num_steps=3, guidance=2.0,
                   seed=5, callback=lambda i, n, t, x: steps.append((i, n, round(t, 6), tuple(x.shape))))
    assert res.vertices.shape == (2, 20, len(load_static_mesh(ball).vertices), 3)
    assert [s[:3] for s in steps] == [(0, 3, 0.666667), (1, 3, 0.333333), (2, 3, 0.0)]
    # animate() called the way amm-sample called it before the Animator existed
    b = load_sampling_bundle(tiny_sampling_bundle)
    mesh = load_static_mesh(ball)
    ref = animate(b["vae"].net, b["sgtt"], b["text_encoder"], mesh.vertices, mesh.faces,
                  ["a ball bounces", "a ball spins"], 20, latent_stats=b["vae"].latent_stats, steps=3,
                  guidance=2.0, seed=5)
    np.testing.assert_array_equal(res.vertices, ref.numpy())
    # the CLI writes exactly these numbers
    out = tmp_path / "cli.npz"
    assert sample.main(["--bundle", str(tiny_sampling_bundle), "--mesh", str(ball), "--prompt", "a ball bounces",
                        "--prompt", "a ball spins", "--frames", "20", "--steps", "3", "--guidance", "2",
                        "--seed", "5", "--out", str(out), "--no-metrics", "--quiet"]) == 0
    assert capsys.readouterr().out == ""  # --quiet
    for k in range(2):
        np.testing.assert_array_equal(np.load(tmp_path / f"cli_p{k}_s0.npz")["vertices"], res.vertices[k])


def test_mesh_inputs_seed_and_generator(animator, ball):
    kw = dict(num_frames=16, num_steps=2, seed=3)
    a = animator(ball, "a ball", **kw).vertices
    tm = trimesh.load(ball, process=False)
    b = animator(tm, "a ball", **kw).vertices
    c = animator((np.asarray(tm.vertices), np.asarray(tm.faces)), "a ball", **kw).vertices
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    g = animator(ball, "a ball", num_frames=16, num_steps=2, generator=torch.Generator().manual_seed(3)).vertices
    np.testing.assert_array_equal(a, g)
    assert not np.array_equal(a, animator(ball, "a ball", num_frames=16, num_steps=2, seed=4).vertices)


def test_saves_and_progress_bar(animator, ball, tmp_path, capsys):
    res = animator(ball, "a ball", num_frames=16, num_steps=2, num_samples=2, progress=True)
    assert "ODE steps" in capsys.readouterr().err
    assert [p.name for p in res.save_npz(tmp_path / "r.npz")] == ["r_p0_s0.npz", "r_p0_s1.npz"]
    glbs = res.save_glb(tmp_path / "g" / "r.glb", fps=24)
    assert all(p.is_file() for p in glbs)
    previews = res.save_preview(tmp_path / "p" / "r.gif", size=32)
    assert len(previews) == 4 and all(p.is_file() for p in previews)  # gif + sheet per sample
    assert len(res.metrics()) == 2
    assert len(res.save_obj(tmp_path / "objs")) == 2 * 16
    with pytest.raises(sample.SampleError, match="is the input mesh"):  # the API never overwrites its input
        animator(ball, "a ball", num_frames=16, num_steps=1).save_npz(ball.with_suffix(".obj"))
    with pytest.raises(sample.SampleError, match="guidance nan"):
        animator(ball, "a ball", guidance=float("nan"))
    with pytest.raises(sample.SampleError, match="guidance_max_t -0.1: must be between 0 and 1"):
        animator(ball, "a ball", guidance_max_t=-0.1)
    with pytest.raises(sample.SampleError, match="over the 0.001 GiB limit"):
        Animator(animator.sgtt, animator.vae, animator.text_encoder, animator.latent_stats,
                 memory_limit_gib=0.001)(ball, "a ball", num_frames=64)


def test_readme_snippet_runs(tiny_sampling_bundle, tmp_path, monkeypatch, capsys):
    text = (REPO / "README.md").read_text()
    section = text.split("### Sampling from Python", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    (tmp_path / "exports").mkdir()
    os.symlink(tiny_sampling_bundle, tmp_path / "exports" / "sgtt_tiny")
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "dragon.glb")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "step 8/8" in out
    for name in ("dragon_p0_s0.glb", "dragon_p1_s0.glb", "dragon_p1_s0.npz", "dragon_p0_s0.gif",
                 "dragon_p1_s0_sheet.png"):
        assert (tmp_path / "out" / name).is_file(), name


def test_long_prompt_is_said_to_be_truncated(tiny_sampling_bundle, ball, tmp_path, capsys):
    prompt = "a ball bounces and " * 1053  # 20,007 characters
    code = sample.main(["--bundle", str(tiny_sampling_bundle), "--mesh", str(ball), "--prompt", prompt,
                        "--frames", "16", "--steps", "1", "--out", str(tmp_path / "a.npz"), "--no-metrics"])
    err = capsys.readouterr().err
    assert code == 0, err
    warn = [ln for ln in err.splitlines() if ln.startswith("amm-sample: warning: --prompt 1")]
    assert len(warn) == 1 and "reads the first 77 tokens" in warn[0] and "characters" in warn[0], err


def test_failure_while_writing_leaves_nothing(tiny_sampling_bundle, ball, tmp_path, capsys, monkeypatch):
    from amm_lightning.render import PreviewError

    def broken(*a, **k):
        raise PreviewError("disk full (simulated)")

    monkeypatch.setattr("amm_lightning.render.render_comparison", broken)
    out = tmp_path / "new" / "deep" / "a.glb"
    code = sample.main(["--bundle", str(tiny_sampling_bundle), "--mesh", str(ball), "--prompt", "a",
                        "--prompt", "b", "--frames", "16", "--steps", "1", "--out", str(out),
                        "--preview", str(tmp_path / "prev" / "a.gif")])
    assert code == 2 and "disk full" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # the GLB written before the failure and the folders: gone


def test_preview_into_a_missing_folder_is_created(tiny_sampling_bundle, ball, tmp_path, capsys):
    code = sample.main(["--bundle", str(tiny_sampling_bundle), "--mesh", str(ball), "--prompt", "a",
                        "--frames", "16", "--steps", "1", "--out", str(tmp_path / "a.npz"), "--no-metrics",
                        "--preview", str(tmp_path / "not" / "yet" / "a.gif"), "--preview-size", "32"])
    assert code == 0, capsys.readouterr().err
    assert (tmp_path / "not" / "yet" / "a.gif").is_file()


_PROBE = ("import resource, sys\nfrom amm_lightning.sample import main\nrc = main(sys.argv[1:])\n"
          "print('MAXRSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
          "sys.exit(rc)\n")


@pytest.mark.parametrize("extra", [["--frames", "100000"], ["--preview", "p.gif", "--preview-size", "12000"]])
def test_oversized_request_is_refused_under_the_limit(tiny_sampling_bundle, ball, tmp_path, extra):
    """Peak RSS of the whole process (Python, torch, MiniLM, the bundle) stays under the
    configured limit: the request is refused from its estimate, nothing big is allocated."""
    limit_gib = 2.0
    argv = ["--bundle", str(tiny_sampling_bundle), "--mesh", str(ball), "--prompt", "a ball",
            "--out", str(tmp_path / "o.glb"), "--memory-limit", str(limit_gib), *extra]
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=120)
    seconds = time.perf_counter() - t
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert lines[0].startswith("amm-sample: error:") and "--memory-limit" in lines[0], proc.stderr
    peak_gib = int(lines[-1].split()[1]) * 1024 / 2 ** 30
    assert peak_gib < limit_gib, (peak_gib, lines[0])
    assert seconds < 60
    assert not (tmp_path / "o.glb").exists()


def test_bundle_records_its_default_guidance(tiny_sampling_bundle, ball, tmp_path, monkeypatch):
    """Export records the training config's guidance (conditioning["sampling"]) in config.json;
    the Animator samples with it when no guidance is passed; a bundle without the record gets the
    paper's (3.0 at every step); a broken record is refused naming the file."""
    import json
    import shutil

    from amm_lightning.bundles import (BundleError, build_text_encoder_from_config, bundle_hash, complete_sgtt_bundle,
                                       text_encoder_id)

    assert Animator.from_bundle(tiny_sampling_bundle).sampling == {"guidance": 3.0, "guidance_max_t": 1.0, "rigidity": 0.0}
    root = tmp_path / "copy"
    shutil.copytree(tiny_sampling_bundle.parent, root)
    sg, vae_src = root / "sgtt", root / "vae_src"
    complete_sgtt_bundle(sg, {"vae_bundle": str(vae_src), "vae_bundle_hash": bundle_hash(vae_src),
                              "text_encoder": text_encoder_id(build_text_encoder_from_config("minilm")),
                              "sampling": {"guidance": 5.0, "guidance_max_t": 0.8, "rigidity": 7.0}})
    cfg = json.loads((sg / "config.json").read_text())
    assert cfg["sampling"] == {"guidance": 5.0, "guidance_max_t": 0.8, "rigidity": 7.0}
    anim = Animator.from_bundle(sg)
    assert anim.sampling == {"guidance": 5.0, "guidance_max_t": 0.8, "rigidity": 7.0}
    import amm_lightning.animate as animate_mod

    seen = []
    real = animate_mod.guided_velocity

    def spy(*a, scale, max_t, **kw):
        seen.append((scale, max_t))
        return real(*a, scale=scale, max_t=max_t, **kw)

    monkeypatch.setattr(animate_mod, "guided_velocity", spy)
    import amm_lightning.arap as arap_mod

    rigid = []
    real_proj = arap_mod.ArapProjection

    def spy_proj(rest, faces, rigidity, *a, **kw):
        rigid.append(rigidity)
        return real_proj(rest, faces, rigidity, *a, **kw)

    monkeypatch.setattr(arap_mod, "ArapProjection", spy_proj)
    anim(ball, "a ball", num_frames=16, num_steps=2)
    anim(ball, "a ball", num_frames=16, num_steps=2, guidance=2.0, guidance_max_t=1.0, rigidity=0.0)
    assert seen == [(5.0, 0.8)] * 2 + [(2.0, 1.0)] * 2
    assert rigid == [7.0]  # the bundle's rigidity, then none where the call says 0
    with pytest.raises(sample.SampleError, match="rigidity -2: must be between 0 and 10000"):
        anim(ball, "a ball", num_frames=16, num_steps=2, rigidity=-2.0)
    for bad, msg in (({"guidance": "loud"}, "sampling.guidance 'loud' is not a number"),
                     ({"guidance_max_t": 2}, "sampling.guidance_max_t 2: must be between 0 and 1"),
                     ({"rigidity": "stiff"}, "sampling.rigidity 'stiff' is not a number"),
                     ({"cfg": 1.0}, "'sampling' must be an object")):
        (sg / "config.json").write_text(json.dumps({**cfg, "sampling": bad}))
        with pytest.raises(BundleError, match=re.escape(f"{sg / 'config.json'}: ") + ".*" + re.escape(msg)):
            Animator.from_bundle(sg)


def test_text_calibration_is_asked_for_by_name(animator, ball):
    """A bundle without the read-out's calibration: False is the default's result, True is refused in one line."""
    kw = dict(num_frames=16, num_steps=2, seed=3)
    np.testing.assert_array_equal(animator(ball, "a ball", **kw).vertices,
                                  animator(ball, "a ball", text_calibration=False, **kw).vertices)
    with pytest.raises(sample.SampleError, match="text_calibration=True needs") as e:
        animator(ball, "a ball", text_calibration=True, **kw)
    assert "ball" in str(e.value)
