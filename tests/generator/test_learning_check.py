"""Learning check (issue 11): a tiny SGTT trained on CPU on synthetic captioned motions of two
clearly different words, "jump" and "spin", generates for each prompt on held-out shapes a
motion nearer the ground-truth motion of its own word than of the other.

Pipeline, all through the project's code: procedural clips (data_prep.synthetic), normalised
by their rest pose as animate() does -> a tiny DyMeshVAE-Flex (conf/model/vae_tiny.yaml) trained briefly on them and
exported to a bundle with latent statistics -> SGTTLitModule (sgtt_tiny preset, frozen MiniLM,
latent_sample="mean": after so short a VAE run the posterior sigma is ~2x the spread of the
means, so posterior samples would be mostly noise) trained with a Lightning Trainer on the
cached latents -> animate() on held-out meshes.

Distance: mean per-vertex L2 between relative trajectories (v_t - v_0), in the held-out mesh's
own coordinates, against the ground-truth jump and spin of that mesh (mid amplitude/frequency).
Printed per prompt: d_own, d_other and the margin d_other - d_own (asserted > 0).

Multi-chunk case (issue 18): trained on 16- and 32-frame clips (1 and 2 chunks), sampled at
48 frames (3 chunks, a count training never saw): the margins hold, and the spin keeps turning
across the chunk boundaries instead of returning to the rest pose (benchmark.boundary_continuity).

Run alone for the figures:  .venv/bin/pytest -q -s tests/generator/test_learning_check.py
"""

from __future__ import annotations

import functools
import time

import numpy as np
import pytest
import torch

# module level on purpose: pytest's sys.modules['conftest'] is this folder's only while collecting it
from conftest import export_vae_bundle, tiny_vae_kwargs
from sampling_bundle import REPO
from data_prep.synthetic import CAPTIONS, OBJECT_NAMES, animate as synth_motion, make_shape

WORDS = ("jump", "spin")
FRAMES, FPS = 16, 16.0
# (shape, resolution): small meshes, axis-aligned so "up" is +y for every clip
TRAIN_SHAPES = [("sphere", 4), ("box", 3), ("torus", 4), ("cylinder", 3), ("flag", 3), ("limb", 3)]
HELD_OUT = [("cylinder", 5), ("sphere", 6), ("box", 4)]
VAE_STEPS, SGTT_STEPS = 150, 300


def _clip(shape: str, res: int, word: str, amp: float, freq: float, frames: int = FRAMES, fps: float = FPS):
    v, f, labels = make_shape(shape, res)
    t = np.arange(frames) / fps
    frames = synth_motion(word, v, labels, t, amp, freq, shape)  # (T, N, 3)
    return frames.astype(np.float32), f.astype(np.int64)


def _loader_sample(key, frames, faces, caption, num_chunks: int = 1):
    from amm_lightning.animate import normalise_rest
    from amm_lightning.data.collate import LoaderSample
    from amm_lightning.geometry import one_ring_edges, vertex_normals_np

    # normalised by the rest pose (as animate() must, knowing only the rest pose), not by the
    # extent of all frames as data_prep does: with the latter a jump's rest pose comes out
    # smaller than a spin's, and the model reads the word from the shape instead of the text
    _, center, scale = normalise_rest(frames[0])
    v = ((frames - center) / scale).astype(np.float32)
    return LoaderSample(key=key, vertices=v, faces=faces, edges=one_ring_edges(faces, v.shape[1]),
                        normals=vertex_normals_np(v[0], faces), caption=caption,
                        center=np.asarray(center, np.float32), scale=float(scale), num_chunks=num_chunks)


def _training_batches(rng: np.random.Generator, copies: int = 4, lengths=(FRAMES,), fps: float = FPS):
    """One collated mesh batch per (shape, word, length) with `copies` random amplitude/frequency draws."""
    from amm_lightning.data.collate import collate_samples

    batches = []
    for length in lengths:
        for shape, res in TRAIN_SHAPES:
            for word in WORDS:
                group = []
                for c in range(copies):
                    frames, faces = _clip(shape, res, word, rng.uniform(0.7, 1.0), rng.uniform(0.8, 1.2), length, fps)
                    obj = OBJECT_NAMES[shape][c % len(OBJECT_NAMES[shape])]
                    caption = CAPTIONS[word][c % len(CAPTIONS[word])].format(obj=obj)
                    group.append(_loader_sample(f"{shape}{res}_{word}_{c}_{length}", frames, faces, caption,
                                                -(-length // 16)))
                batches.append(collate_samples(group))
    return batches


def _train_vae(batches, steps: int, **net_overrides):
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
    from amm_lightning.modules.losses import gaussian_kl, reconstruction_loss

    masked_mse = functools.partial(reconstruction_loss, kind="mse")

    torch.manual_seed(0)
    kwargs = {**tiny_vae_kwargs(), **net_overrides}
    net = DyMeshVAEFlex(**kwargs)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    static = float(np.mean([masked_mse(b["vertices"][:, :1].expand_as(b["vertices"]), b["vertices"],
                                       b["vertex_mask"], b["frame_mask"]).item() for b in batches]))
    for step in range(steps):
        b = batches[step % len(batches)]
        out = net(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"],
                  frame_mask=b["frame_mask"], faces=b["faces"])
        # the conference convention (L2 distance, issue 9) learns faster than the MSE
        loss = reconstruction_loss(out.vertices_rec, b["vertices"], b["vertex_mask"], b["frame_mask"], kind="l2") \
            + 1e-6 * gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        rec = float(np.mean([masked_mse(net(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"],
                                            frame_mask=b["frame_mask"], faces=b["faces"],
                                            sample_posterior=False).vertices_rec,
                                        b["vertices"], b["vertex_mask"], b["frame_mask"]).item() for b in batches]))
    return net, kwargs, rec, static


def _relative(x: np.ndarray) -> np.ndarray:
    return x - x[:1]


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean per-vertex, per-frame L2 distance of two relative trajectories (T, N, 3)."""
    return float(np.linalg.norm(_relative(a) - _relative(b), axis=-1).mean())


def run_learning_check(tmp_path, vae_steps: int = VAE_STEPS, sgtt_steps: int = SGTT_STEPS,
                       latent_sample: str = "mean", lengths=(FRAMES,), gen_frames: int = FRAMES, fps: float = FPS):
    """Train both models on clips of ``lengths`` frames, animate the held-out meshes at
    ``gen_frames``; returns (rows, summary dict) and prints them. Rows: (mesh, prompt, d_own,
    d_other, margin, chunk-boundary return of the generated motion)."""
    from amm_lightning.benchmark import boundary_continuity, vae_reconstruction
    from lightning.pytorch import Trainer

    from amm_lightning.animate import animate
    from amm_lightning.models.sgtt import SGTT
    from amm_lightning.modules.optim import warmup_cosine
    from amm_lightning.modules.sgtt_module import SGTTLitModule

    t0 = time.time()
    rng = np.random.default_rng(0)
    batches = _training_batches(rng, lengths=lengths, fps=fps)
    vae, kwargs, rec, static = _train_vae(batches, vae_steps)
    t_vae = time.time() - t0
    print(f"\n[learning check] VAE {vae_steps} steps: rec MSE {rec:.2e} vs static {static:.2e} ({t_vae:.0f}s)", flush=True)
    bundle = export_vae_bundle(vae, kwargs, tmp_path / "vae", batches)

    import json

    st = json.loads((bundle / "latent_stats.json").read_text())
    print(f"[learning check] latent std: posterior samples {np.mean(st['traj']['std']):.3f}, "
          f"means {np.mean(st['traj_mu']['std']):.3f}", flush=True)
    torch.manual_seed(0)
    module = SGTTLitModule(SGTT.from_preset("tiny"), functools.partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.0),
                           functools.partial(warmup_cosine, warmup_steps=30, min_lr_ratio=0.1),
                           vae_bundle=str(bundle), text_encoder="minilm", ema_decay=None,
                           sample_every_n_val=0, latent_sample=latent_sample)
    module.setup("fit")
    latent_batches = [module.latent_batch(b) for b in batches]  # cached: VAE and text encoded once
    trainer = Trainer(max_steps=sgtt_steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                      gradient_clip_val=1.0, max_epochs=-1)
    trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader(latent_batches, batch_size=None, shuffle=True))
    t_sgtt = time.time() - t0 - t_vae
    final_loss = float(trainer.callback_metrics["train/loss"])

    module.eval()
    frozen = module.vae
    rows, margins = [], []
    for shape, res in HELD_OUT:
        v, f, labels = make_shape(shape, res)
        v = (v * 2.0 + np.array([1.0, 3.0, -2.0])).astype(np.float32)  # own coordinates
        t = np.arange(gen_frames) / fps
        gt = {w: synth_motion(w, v, labels, t, 0.85, 1.0, shape) for w in WORDS}
        obj = OBJECT_NAMES[shape][0]
        for word in WORDS:
            prompt = CAPTIONS[word][0].format(obj=obj)
            gen = animate(frozen.net, module.net, module.text_encoder, v, f, [prompt], gen_frames,
                          latent_stats=module.latent_stats, steps=16, guidance=3.0, seed=1, num_samples=2).numpy()
            other = WORDS[1 - WORDS.index(word)]
            d_own = float(np.mean([_distance(g, gt[word]) for g in gen]))
            d_other = float(np.mean([_distance(g, gt[other]) for g in gen]))
            ret = float(np.mean([boundary_continuity(_relative(g) / scale_of(v))["return"] for g in gen]))
            rec_gt = vae_reconstruction(frozen.net, gt[word].astype(np.float32), f.astype(np.int64))
            ret_vae = boundary_continuity(_relative(rec_gt) / scale_of(v))["return"]
            rows.append((f"{shape}{res}", prompt, d_own, d_other, d_other - d_own, ret, ret_vae))
            margins.append(d_other - d_own)

    print(f"\nlearning check: VAE {vae_steps} steps (rec MSE {rec:.2e}, static-pose MSE {static:.2e}) "
          f"{t_vae:.0f}s; SGTT tiny {sgtt_steps} steps (final train loss {final_loss:.3f}) {t_sgtt:.0f}s")
    # return: the motion's displacement at the chunk boundaries t = 16, 32 / its mean (the
    # generated one, and the VAE's reconstruction of the ground truth: what this VAE can give)
    print(f"{'held-out mesh':<14} {'prompt':<36} {'d_own':>8} {'d_other':>8} {'margin':>8} {'return':>7} {'VAE':>6}")
    for name, prompt, d_own, d_other, margin, ret, ret_vae in rows:
        print(f"{name:<14} {prompt:<36} {d_own:8.4f} {d_other:8.4f} {margin:8.4f} {ret:7.3f} {ret_vae:6.3f}")
    print(f"mean margin {np.mean(margins):.4f}; total {time.time() - t0:.0f}s")
    return rows, {"rec": rec, "static": static, "final_loss": final_loss}


def scale_of(v: np.ndarray) -> float:
    from amm_lightning.geometry import rest_pose_frame

    return float(rest_pose_frame(np.asarray(v, np.float64))[1])


@pytest.mark.slow
def test_generated_motion_follows_its_word(tmp_path):
    # 150 SGTT steps (a quarter of the suite's time at 300): smallest margin 0.29 (0.40 at 300)
    rows, info = run_learning_check(tmp_path, sgtt_steps=150)
    assert info["rec"] < 0.5 * info["static"], "the VAE did not learn to reconstruct the motions"
    margins = [r[4] for r in rows]
    assert all(m > 0 for m in margins), f"a prompt generated motion nearer the other word: {rows}"


@pytest.mark.slow
def test_multi_chunk_motion_follows_its_word_across_chunk_boundaries(tmp_path):
    # 24 fps: the ground-truth jump is not back on the ground at the chunk boundaries either
    # 200 SGTT steps: the margins of 300 (smallest 0.040); at 150 two prompts fail, so this still can
    rows, info = run_learning_check(tmp_path, sgtt_steps=200, lengths=(16, 32), gen_frames=48, fps=24.0)
    assert info["rec"] < 0.5 * info["static"], "the VAE did not learn to reconstruct the motions"
    assert all(r[4] > 0 for r in rows), f"a prompt generated motion nearer the other word: {rows}"
    spins = [r for r in rows if "spin" in r[1]]
    # the ground-truth spin's return is ~1.0; one that goes back to rest at t = 16, 32 is ~0. The
    # generator must keep what the VAE can represent (the VAE's own limit: the next test)
    assert all(r[5] > r[6] - 0.15 for r in spins), f"the SGTT loses continuity the VAE keeps: {spins}"


def _demo_net_overrides() -> dict:
    """The network switches of +experiment=vae_demo (mls_head, chunk_role, ...), from the config."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(REPO / "conf/experiment/vae_demo.yaml").model.net, resolve=True)


@pytest.mark.slow
@pytest.mark.parametrize("recipe", [
    pytest.param("paper", marks=pytest.mark.xfail(strict=True, reason=(
        "the paper's decoder cannot tell the first chunk (whose local frame 8 is frame 0, always zero) from "
        "later ones, so a 48-frame spin returns to rest at t = 16, 32; chunk_role (vae_demo) fixes it"))),
    "vae_demo"])
def test_tiny_vae_reconstruction_carries_on_across_chunk_boundaries(recipe):
    from amm_lightning.benchmark import boundary_continuity, vae_reconstruction

    batches = _training_batches(np.random.default_rng(0), lengths=(16, 32), fps=24.0)
    vae, _, rec, static = _train_vae(batches, VAE_STEPS, **(_demo_net_overrides() if recipe == "vae_demo" else {}))
    v, f, labels = make_shape("cylinder", 5)
    gt = synth_motion("spin", v, labels, np.arange(48) / 24.0, 0.85, 1.0, "cylinder").astype(np.float32)
    ret = boundary_continuity(_relative(vae_reconstruction(vae, gt, f.astype(np.int64))))["return"]
    print(f"VAE reconstruction of a 48-frame spin: chunk return {ret:.3f} (ground truth "
          f"{boundary_continuity(_relative(gt))['return']:.3f}); rec MSE {rec:.2e} vs static {static:.2e}")
    assert ret > 0.5


if __name__ == "__main__":  # figures with other step counts: python tests/generator/test_learning_check.py 250 500
    import sys
    import tempfile
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    with tempfile.TemporaryDirectory() as d:
        run_learning_check(Path(d), *(int(a) for a in sys.argv[1:3]), *sys.argv[3:4])
