"""What keeps sampling fast without changing its results: the sampling path does not import the
training stack (Lightning, torchmetrics, Hydra: ~2 s of a 5 s run), nor transformers or
torch._dynamo (~1 s and ~1.6 s: the bundle's size check builds networks on the meta device,
models/buffers.py), and a still preview panel is rendered once yet gives the same images as
rendering every frame."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

TRAINING_STACK = ("lightning", "torchmetrics", "hydra", "pytorch_lightning")
HEAVY = (*TRAINING_STACK, "transformers", "torch._dynamo")


def test_loading_a_sampling_bundle_imports_no_training_stack_transformers_or_dynamo(tiny_sampling_bundle, repo_root):
    code = ("import json, sys\n"
            "from amm_lightning.animator import Animator\n"
            f"a = Animator.from_bundle({str(tiny_sampling_bundle)!r})\n"
            f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))\n")
    env = dict(os.environ, PYTHONPATH=str(repo_root))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         cwd=repo_root, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    imported = json.loads(out.stdout.strip().splitlines()[-1])
    assert imported == [], f"the sampling path imports {imported}"


def test_the_check_sees_lightning_when_it_is_imported(repo_root):
    # the same probe on the training module must report Lightning (the check above can fail)
    code = ("import json, sys\nimport amm_lightning.modules.sgtt_module\n"
            f"print(json.dumps([m for m in {TRAINING_STACK!r} if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(repo_root)), cwd=repo_root, timeout=120)
    assert "lightning" in json.loads(out.stdout.strip().splitlines()[-1])


def test_the_console_entry_returns_mains_code_and_freezes_the_heap_at_exit(repo_root, tmp_path):
    """amm-sample / python -m run ``cli``: main's exit code, then gc.freeze() so that Python's
    last collection skips torch's import graph; ``main`` itself (library, tests) freezes nothing."""
    import tomllib

    scripts = tomllib.loads((repo_root / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["amm-sample"] == "amm_lightning.sample:cli"
    code = ("import gc, sys\nfrom amm_lightning import sample\n"
            f"sys.argv = ['amm-sample', '--bundle', {str(tmp_path / 'missing')!r}, '--mesh', 'm.obj', '--prompt', 'x',"
            f" '--out', {str(tmp_path / 'o.glb')!r}]\n"
            "print('main', sample.main(sys.argv[1:]), gc.get_freeze_count() > 0)\n"
            "print('cli', sample.cli(), gc.get_freeze_count() > 0)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(repo_root)), cwd=repo_root, timeout=120)
    assert out.stdout.split("\n")[:2] == ["main 2 False", "cli 2 True"], out.stdout + out.stderr[-2000:]


def test_still_frames_render_once_with_the_same_images():
    import trimesh

    from amm_lightning.render import rasterizer
    from amm_lightning.render.preview import render_comparison, render_frames

    sphere = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    moving = np.stack([v * (1.0 + 0.1 * t) + [0.05 * t, 0, 0] for t in range(4)])
    still = np.broadcast_to(v, moving.shape)
    calls = []
    original = rasterizer.render_mesh

    def counting(*a, **k):
        calls.append(1)
        return original(*a, **k)

    import amm_lightning.render.preview as preview

    preview.render_mesh = counting
    try:
        video = render_comparison([("input", still), ("moving", moving)], f, size=48)
    finally:
        preview.render_mesh = original
    assert len(calls) == 1 + 4  # the still panel once, the moving one per frame
    # the same pixels as rendering each frame on its own (the camera comes from all frames)
    cam = rasterizer.fit_camera(np.concatenate([still.reshape(-1, 3), moving.reshape(-1, 3)]), 48, 48)
    for t in range(4):
        alone = original(still[t], f, cam, color=preview.COMPARE_COLORS[0])
        assert np.array_equal(preview.label_image(alone, "input"), video[t, :, :48])
    frames = render_frames(moving, f, size=32)
    assert not np.array_equal(frames[0], frames[-1])  # moving frames stay distinct


def _reference_rasterize(tri: np.ndarray, width: int, height: int) -> np.ndarray:
    # per pixel and triangle, the barycentric test at the pixel centre; the nearest wins, the
    # lower triangle index on equal depth
    face = np.full((height, width), -1)
    best = np.full((height, width), -np.inf)
    for i, (a, b, c) in enumerate(tri):
        d = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if abs(d) <= 1e-12:
            continue
        for y in range(height):
            for x in range(width):
                cx, cy = x + 0.5, y + 0.5
                w1 = ((cx - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (cy - a[1])) / d
                w2 = ((b[0] - a[0]) * (cy - a[1]) - (cx - a[0]) * (b[1] - a[1])) / d
                w0 = 1.0 - w1 - w2
                z = w0 * a[2] + w1 * b[2] + w2 * c[2]
                if min(w0, w1, w2) >= 0 and z > best[y, x]:
                    best[y, x], face[y, x] = z, i
    return face


def test_rasterizer_matches_a_per_pixel_reference():
    from amm_lightning.render.rasterizer import rasterize

    rng = np.random.default_rng(3)
    tri = np.concatenate([rng.uniform(-2, 14, (12, 3, 2)), rng.uniform(-1, 1, (12, 3, 1))], axis=2)
    tri[5, 2] = tri[5, 0]  # a degenerate triangle covers nothing
    face, _ = rasterize(tri, 12, 10)
    ref = _reference_rasterize(tri, 12, 10)
    assert (face >= 0).sum() > 20 and (face == 5).sum() == 0
    assert np.array_equal(face, ref), (face != ref).sum()


def test_default_steps_stay_near_the_papers_64(tiny_sampling_bundle):
    # the default (sampling.DEFAULT_STEPS Euler steps, chosen by bench/solver_table.py) must give
    # nearly the 64-step result: far closer to it than another seed's sample is
    import trimesh

    from amm_lightning.animator import Animator
    from amm_lightning.sample import build_parser
    from amm_lightning.sampling import DEFAULT_STEPS

    args = build_parser().parse_args(["--bundle", "b", "--mesh", "m.obj", "--prompt", "p", "--out", "o.glb"])
    assert args.steps == DEFAULT_STEPS < 64 and args.sampler == "euler"
    sphere = trimesh.creation.icosphere(subdivisions=1)
    animator = Animator.from_bundle(tiny_sampling_bundle)
    run = lambda steps, seed: animator((sphere.vertices, sphere.faces), "a ball bounces", num_frames=16,  # noqa: E731
                                       num_steps=steps, seed=seed).vertices[0]
    ref = run(64, 0)
    d_default = np.linalg.norm(run(DEFAULT_STEPS, 0) - ref, axis=-1).mean()
    d_seed = np.linalg.norm(run(64, 1) - ref, axis=-1).mean()
    d_one = np.linalg.norm(run(1, 0) - ref, axis=-1).mean()
    # this untrained bundle's flow is nearly straight (one step is already close), so the default
    # must also show the Euler convergence: 1/16 of the one-step error at 16 steps (0.1 allowed)
    assert d_seed > 0 and d_default < 0.01 * d_seed, (d_default, d_seed)
    assert d_default < 0.1 * d_one, (d_default, d_one)


def test_text_states_padded_to_the_longest_prompt_equal_the_full_length_ones():
    import torch

    from amm_lightning.models.text_encoder import build_text_encoder

    enc = build_text_encoder("minilm")
    prompts = ["a dragon flaps its wings", "", "the torus whirls round and round on the spot " * 3, "go " * 200]
    states = enc(prompts)
    full = enc.tokenizer(prompts, padding="max_length", truncation=True, max_length=enc.max_length,
                         return_tensors="pt")
    with torch.no_grad():
        ref = enc.model(input_ids=full["input_ids"], attention_mask=full["attention_mask"]).last_hidden_state
    mask = full["attention_mask"].bool()
    assert states.tokens.shape == (4, enc.max_length, enc.dim) and torch.equal(states.mask, mask)
    assert (states.tokens - ref * mask[..., None]).abs().max() <= 1e-5
    assert states.mask[3].all() and not states.mask[0].all()  # truncated at 77 / padded
