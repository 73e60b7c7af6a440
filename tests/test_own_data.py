"""The README's "Train on your own animations" recipe, run as written on a temporary folder
(issue 22): data_prep -> VAE -> latents -> SGTT -> sample, every command read from the README
code block and run in a subprocess with a handful of steps appended. Also the one-line errors
(exit 2) for a missing/empty data folder, a missing subset and a missing VAE bundle, and what a
short run shows (validation after its last step, no noise warnings)."""
from __future__ import annotations

import csv
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

import amm_lightning.train  # noqa: F401  imported here: lightning's log handlers bind stderr at import
from inprocess_train import run_main
from test_demo_end_to_end import REAL_DATA, REPO, check_samples

SECTION = "## Train on your own animations"
# the recipe on a few small real files: two skinned figures (greenman has 4 clips) and two morph
# animations, so that data_prep's source split gives train, val and test samples
FILES = ["RiggedFigure.glb", "greenman.glb", "AnimatedMorphCube.glb", "SimpleSkin.gltf"]
# tiny settings appended to each command (last value wins in argparse and Hydra)
TINY = {
    "data_prep": ["-j", "1"],
    "vae_demo": ["trainer.max_steps=3", "data.batch_size=2", "trainer.limit_val_batches=1",
                 "callbacks.latent_stats.max_batches=2"],
    "amm_lightning.encode_latents": ["--batch-size", "4"],
    "sgtt_tiny": ["trainer.max_steps=2", "data.batch_size=2", "trainer.limit_val_batches=1",
                  "model.sample_steps=2"],
    "amm_lightning.sample": ["--steps", "2", "--preview-size", "64"],
}
# messages no user can act on (amm_lightning/utils/quiet.py); none may reach the output
NOISE = ["LeafSpec", "`IterableDataset` has `__len__`", "litlogger", "Trainer already configured"]


def readme_commands() -> list[list[str]]:
    """The commands of the section's first bash block, continuation lines joined."""
    text = (REPO / "README.md").read_text()
    assert SECTION in text, f"README.md has no section {SECTION!r}"
    block = text.split(SECTION, 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    joined = block.replace("\\\n", " ")
    return [shlex.split(line) for line in joined.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def _env() -> dict:
    """The user's environment: no AMM_* folder variables, so every default is under the cwd."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AMM_", "SLURM_"))}
    return dict(env, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", WANDB_MODE="offline")


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    proc.log = proc.stdout + proc.stderr
    return proc


def _tiny(cmd: list[str]) -> list[str]:
    assert cmd[:2] == ["python", "-m"], cmd
    extra = [v for k, v in TINY.items() if k == cmd[2] or f"+experiment={k}" in cmd]
    assert len(extra) == 1, f"no tiny settings for {cmd}"
    return [sys.executable, *cmd[1:], *extra[0]]


def _val_rows(run_root: Path) -> list[dict]:
    metrics = sorted(run_root.glob("*/csv/metrics.csv"))
    assert len(metrics) == 1, metrics
    with open(metrics[0]) as f:
        return [r for r in csv.DictReader(f) if r.get("val/loss")]


@pytest.mark.slow
def test_readme_own_data_recipe_runs_as_written(tmp_path):
    commands = readme_commands()
    assert [c[2] for c in commands] == ["data_prep", "amm_lightning.train", "amm_lightning.encode_latents",
                                        "amm_lightning.train", "amm_lightning.sample"], commands
    # the folders the README names, made from the sample files
    src = tmp_path / commands[0][3].rstrip("/")
    src.mkdir()
    for name in FILES:
        shutil.copy(REAL_DATA / name, src / name)
    mesh = commands[4][commands[4].index("--mesh") + 1]
    shutil.copy(REAL_DATA / "static" / "alien.glb", tmp_path / mesh)
    for cmd in commands:
        t0 = time.perf_counter()
        proc = _run(_tiny(cmd), tmp_path)
        print(f"{shlex.join(cmd[:3])}: {time.perf_counter() - t0:.1f} s")
        assert proc.returncode == 0, f"{shlex.join(cmd)}\n{proc.log[-5000:]}"
        noise = [n for n in NOISE if n in proc.log]
        assert not noise, f"{shlex.join(cmd)} printed {noise}:\n{proc.log[-3000:]}"
    # the keys put everything where the README says, nothing under the repo
    assert (tmp_path / "exports" / "my_vae" / "model.safetensors").is_file()
    assert (tmp_path / "exports" / "my_sgtt" / "config.json").is_file()
    # a 3-step run (an epoch is 50 steps; vae_demo validates every 4th epoch) still validated, after its last step
    rows = _val_rows(tmp_path / "runs" / "my_vae")
    assert rows and rows[-1]["val/ave"], rows
    assert _val_rows(tmp_path / "runs" / "my_sgtt")
    out = tmp_path / commands[4][commands[4].index("--out") + 1]
    check_samples(out.parent, 1, stem=out.stem)


# ------------------------------------------------------------------------ one-line errors


@pytest.fixture
def train_error(monkeypatch, capsys, tmp_path):
    """amm-train in this process (the errors come before the first step); asserts exit 2 and
    no traceback, returns the error line."""
    def run(*overrides: str) -> str:
        code = run_main(monkeypatch, *overrides, f"hydra.run.dir={tmp_path / 'run'}", "trainer.max_steps=1")
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert code == 2, err[-20:]
        assert err and not any("Traceback" in line for line in err), err[-20:]
        assert err[-1].startswith("amm-train: error: "), err[-1]
        return err[-1]

    return run


@pytest.fixture(scope="module")
def small_shards(tmp_path_factory) -> Path:
    """Two sample files -> DM_4096v_16f_train and _val, and an empty _test."""
    from data_prep.pipeline import prepare

    root = tmp_path_factory.mktemp("shards")
    summary = prepare([str(REAL_DATA / "RiggedFigure.glb"), str(REAL_DATA / "greenman.glb")], root,
                      windows=(16,), subset_max_vertices=(4096,))
    assert summary["subsets"]["DM_4096v_16f_train"] > 0
    assert summary["subsets"].get("DM_4096v_16f_test", 0) == 0, summary["subsets"]
    return root


def test_missing_data_folder_is_one_line(train_error, tmp_path):
    missing = tmp_path / "no_such_shards"
    last = train_error("+experiment=vae_tiny", f"data.data_dir={missing}")
    assert f"{missing}: no such folder; make them with: python -m data_prep" in last, last
    assert f"--out {missing} --windows 16 --subsets 4096" in last, last


def test_empty_data_folder_is_one_line(train_error, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    last = train_error("+experiment=vae_tiny", f"data.data_dir={empty}")
    assert f"{empty}: holds no shard subsets" in last and "python -m data_prep" in last, last


def test_missing_and_empty_subsets_are_one_line(train_error, tmp_path, small_shards):
    last = train_error("+experiment=vae_tiny", f"data.data_dir={small_shards}",
                        "data.stages.0.train=DM_4096v_32f_train")
    assert f"{small_shards / 'DM_4096v_32f_train'}: no such subset (the folder holds DM_4096v_16f_" in last, last
    assert "--windows 32 --subsets 4096" in last, last
    last = train_error("+experiment=vae_tiny", f"data.data_dir={small_shards}", "test=true")
    assert f"{small_shards / 'DM_4096v_16f_test'}: subset DM_4096v_16f_test holds no samples" in last, last
    assert not list(tmp_path.glob("run/checkpoints/*.ckpt")), "the empty test subset must fail before training"


def test_missing_latent_folder_names_encode_latents(train_error, tmp_path):
    bundle = tmp_path / "vae"  # only needs to look like a bundle: the data folder fails first
    bundle.mkdir()
    (bundle / "config.json").write_text("{}")
    (bundle / "model.safetensors").write_bytes(b"")
    last = train_error("+experiment=sgtt_tiny", "data=latents_demo",
                        f"data.data_dir={tmp_path / 'no_latents'}", f"model.vae_bundle={bundle}")
    # the latent data module's own refusal (LatentShardError), in the same one-line mechanism
    assert f"{tmp_path / 'no_latents' / 'DM_4096v_16f_train'}: no manifest.json" in last, last
    assert f"python -m amm_lightning.encode_latents --bundle {bundle}" in last, last


@pytest.mark.parametrize("make", ["none", "empty_folder"])
def test_missing_vae_bundle_is_one_line(train_error, tmp_path, small_shards, make):
    bundle = tmp_path / "my_vae"
    if make == "empty_folder":
        bundle.mkdir()
    last = train_error("+experiment=sgtt_tiny", f"data.data_dir={small_shards}",
                        f"model.vae_bundle={bundle}")
    problem = "no such folder" if make == "none" else "not a VAE bundle (no config.json or model.safetensors)"
    assert f"amm-train: error: {bundle}: {problem}; train and export the VAE first" in last, last


def test_export_into_a_bundle_folder_is_refused_before_training(train_error, tmp_path, small_shards):
    bundle = tmp_path / "exports" / "my_vae"
    bundle.mkdir(parents=True)
    (bundle / "config.json").write_text("{}")
    last = train_error("+experiment=vae_tiny", f"data.data_dir={small_shards}", "export=true", "task_name=my_vae",
                       f"paths.export_dir={tmp_path / 'exports'}")
    assert last == (f"amm-train: error: {bundle}: already holds a bundle; pass export_overwrite=true to replace it, "
                    "or choose another folder"), last
    assert not (tmp_path / "run" / "checkpoints").exists()
