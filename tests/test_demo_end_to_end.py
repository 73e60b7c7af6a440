"""The full `make demo` (issue 12) end to end at tiny settings, everything under tmp_path.

Runs the real Makefile in a subprocess: data -> tiny VAE (train, export) -> eval JSON ->
cached latents -> tiny SGTT (train, export) -> two-prompt samples (GLB + GIF). Without the
bundled real data (REAL_DATA=/nonexistent) the demo animates the fallback icosphere; when the
real static mesh is present, the sample stage alone is re-run on it with the same bundle.
A second `make demo` with the same variables must redo nothing.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"
STAGE_MARK = "[demo "  # every stage prints "[demo k/7] ..." before it runs

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def demo_vars(tmp: Path) -> dict[str, str]:
    """Make variables that put every output of the demo under tmp (tiny step counts)."""
    return {
        "REAL_DATA": "/nonexistent",  # only procedural clips: small and fast; fallback mesh
        "DEMO_DATA": str(tmp / "data" / "demo"),
        "LATENTS": str(tmp / "data" / "latents" / "demo"),
        "VAE_BUNDLE": str(tmp / "exports" / "vae_tiny"),
        "SGTT_BUNDLE": str(tmp / "exports" / "sgtt_tiny"),
        "SAMPLES": str(tmp / "exports" / "samples"),
        "DEMO_MESH_FALLBACK": str(tmp / "demo_mesh.obj"),
        "DEMO_CLIPS": "3",  # one clip per split (data_prep keeps val and test non-empty)
        "DEMO_STEPS": "2",
        "SGTT_STEPS": "2",
        "SAMPLE_STEPS": "2",
        # no validation pass in the 2-step runs (the eval stage measures the VAE)
        "VAE_ARGS": "trainer.limit_val_batches=0 data.batch_size=2",
        "SGTT_ARGS": "trainer.limit_val_batches=0",
        "BENCH_ARGS": "--meshes sphere10 --max-vertices 4096",  # one held-out shape x 9 words
    }


def run_make(tmp: Path, target: str, variables: dict[str, str]) -> tuple[subprocess.CompletedProcess, float]:
    """`make TARGET VAR=...` in the repo with this interpreter's venv; the venv is never rebuilt."""
    venv = Path(sys.executable).parent.parent  # .../.venv (not resolved: keep the venv's bin)
    env = dict(os.environ, AMM_DATA_DIR=str(tmp / "data"), AMM_EXPORT_DIR=str(tmp / "exports"),
               AMM_RUNS_DIR=str(tmp / "runs"), PYTHONUNBUFFERED="1")
    # -o: treat the venv stamp as up to date (a newer pyproject.toml must not trigger pip here)
    cmd = ["make", "--no-print-directory", f"VENV={venv}", "-o", f"{venv}/bin/.installed", target]
    cmd += [f"{k}={v}" for k, v in variables.items()]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    return proc, time.perf_counter() - t0


def check_samples(samples: Path, n_vertices: int, stem: str = "demo") -> None:
    """Two prompts -> two GLBs (STEM_p{0,1}_s0.glb) that reload with morph targets on every
    primitive, and GIFs."""
    import pygltflib

    glbs = sorted(samples.glob(f"{stem}_p*_s0.glb"))
    assert [g.name for g in glbs] == [f"{stem}_p0_s0.glb", f"{stem}_p1_s0.glb"]
    for glb in glbs:
        g = pygltflib.GLTF2().load(str(glb))
        prims = [p for m in g.meshes for p in m.primitives]
        assert prims and all(p.targets for p in prims), f"{glb}: no morph targets"
        assert sum(g.accessors[p.attributes.POSITION].count for p in prims) >= n_vertices
        assert g.animations, f"{glb}: no weights animation"
        gif = glb.with_suffix(".gif")
        assert gif.is_file() and gif.read_bytes()[:3] == b"GIF", f"{gif}: missing or not a GIF"
    metrics = json.loads((samples / f"{stem}_metrics.json").read_text())
    assert metrics, "empty sample metrics"


@pytest.mark.slow
def test_make_demo_end_to_end_then_rerun_redoes_nothing(tmp_path):
    v = demo_vars(tmp_path)
    proc, first_s = run_make(tmp_path, "demo", v)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    assert out.count(STAGE_MARK) == 7, out[-3000:]
    assert "accuracy" in out and "confusion" in out  # the benchmark table ends the demo
    # stage outputs land where the variables say, nothing in the repo's default folders
    stamps = [Path(v["DEMO_DATA"]) / ".done", Path(v["VAE_BUNDLE"]) / ".done",
              Path(v["LATENTS"]) / ".done", Path(v["SGTT_BUNDLE"]) / ".done",
              Path(v["SAMPLES"]) / ".done"]
    assert all(s.is_file() for s in stamps), [str(s) for s in stamps if not s.is_file()]
    assert (tmp_path / "runs" / "vae_tiny").is_dir() and (tmp_path / "runs" / "sgtt_tiny").is_dir()

    # stage 3: the VAE eval JSON names AVE next to the static baseline
    eval_json = Path(v["VAE_BUNDLE"]) / "eval_DM_4096v_16f_test.json"
    m = json.loads(eval_json.read_text())["metrics"]
    assert m["ave"] >= 0 and m["static_ave"] > 0, m
    # stage 5: the SGTT bundle loads with its (hash-checked) VAE
    from amm_lightning.bundles import load_sgtt_bundle

    b = load_sgtt_bundle(v["SGTT_BUNDLE"])
    assert b.sgtt is not None and b.vae is not None
    # stage 6: the fallback icosphere (no real data) animated with two prompts
    import trimesh

    ico = trimesh.load(v["DEMO_MESH_FALLBACK"], process=False)
    check_samples(Path(v["SAMPLES"]), len(ico.vertices))

    # a re-run with the same variables redoes nothing and is quick
    watched = stamps + [eval_json]
    mtimes = [p.stat().st_mtime_ns for p in watched]
    proc2, second_s = run_make(tmp_path, "demo", v)
    out2 = proc2.stdout + proc2.stderr
    assert proc2.returncode == 0, out2[-3000:]
    assert STAGE_MARK not in out2, out2[-3000:]
    assert "demo finished" in out2
    assert [p.stat().st_mtime_ns for p in watched] == mtimes
    assert second_s < 30, f"re-run took {second_s:.1f} s (first run {first_s:.1f} s)"

    # the bundled static mesh (when the real data is present): only the sample stage runs
    alien = REAL_DATA / "static" / "alien.glb"
    if alien.is_file():
        real = dict(v, REAL_DATA=str(REAL_DATA), SAMPLES=str(tmp_path / "samples_real"))
        proc3, _ = run_make(tmp_path, f"{real['SAMPLES']}/.done", real)
        out3 = proc3.stdout + proc3.stderr
        assert proc3.returncode == 0, out3[-3000:]
        assert out3.count(STAGE_MARK) == 1 and "[demo 6/7]" in out3 and str(alien) in out3, out3[-3000:]
        check_samples(Path(real["SAMPLES"]), 1)
