"""animate(): shape, the input's own coordinates (frame 0 == input), any number of frames
(48 = 3 chunks, 20 = not a whole number of chunks), determinism, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from amm_lightning.animate import animate
from amm_lightning.bundles import load_frozen_vae


@pytest.fixture(scope="module")
def parts(tiny_vae_bundle, minilm):
    from amm_lightning.models.sgtt import SGTT

    torch.manual_seed(0)
    sgtt = SGTT.from_preset("tiny").eval()
    with torch.no_grad():  # untrained but not the zero field: samples then differ per seed
        sgtt.final.linear.weight.normal_(0.0, 0.1)
    return load_frozen_vae(tiny_vae_bundle), sgtt, minilm


@pytest.fixture(scope="module")
def mesh():
    from data_prep.synthetic import make_shape

    v, f, _ = make_shape("box", 4)
    # own coordinates far from the unit cube: scaled and moved
    return (v * 3.0 + np.array([10.0, -2.0, 5.0])).astype(np.float32), f


def _run(parts, mesh, prompts, frames, **kw):
    vae, sgtt, enc = parts
    return animate(vae.net, sgtt, enc, mesh[0], mesh[1], prompts, frames, latent_stats=vae.latent_stats,
                   steps=kw.pop("steps", 3), **kw)


def test_shape_and_frame0_in_own_coordinates(parts, mesh):
    v = mesh[0]
    out = _run(parts, mesh, ["a box jumps up and down", "a box spins around"], 16, num_samples=2)
    assert out.shape == (4, 16, v.shape[0], 3) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    extent = float(np.abs(v - v.mean(0)).max())
    # frame 0 is the input mesh itself (float32 round trip through the unit cube)
    err = (out[:, 0] - torch.from_numpy(v)).abs().max().item()
    print(f"\nframe-0 max error {err:.2e} (mesh extent {extent:.2f}; tolerance 1e-5 x extent)")
    assert err <= 1e-5 * extent
    assert (out[:, 1:] - out[:, :1]).abs().max() > 1e-4 * extent  # it moves
    # samples of one prompt differ (different noise), prompt-major order
    assert not torch.allclose(out[0], out[1])


def test_any_number_of_frames(parts, mesh):
    v = torch.from_numpy(mesh[0])
    for frames in (48, 20):  # 3 chunks (training saw 1, 2, 4); not a whole number of chunks
        out = _run(parts, mesh, "a box spins around", frames)
        assert out.shape == (1, frames, v.shape[0], 3)
        assert torch.isfinite(out).all()
        assert (out[0, 0] - v).abs().max() <= 1e-5 * 3.0


def test_deterministic_for_a_seed(parts, mesh):
    a = _run(parts, mesh, "a box jumps", 16, seed=5)
    b = _run(parts, mesh, "a box jumps", 16, seed=5)
    c = _run(parts, mesh, "a box jumps", 16, seed=6)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


@pytest.mark.parametrize("prompts,frames,match", [
    (["   "], 16, "empty"),
    ([], 16, "at least one prompt"),
    (["a box jumps"], 0, "whole number >= 1"),
    (["a box jumps"], 2.5, "whole number >= 1"),
])
def test_bad_inputs(parts, mesh, prompts, frames, match):
    with pytest.raises(ValueError, match=match):
        _run(parts, mesh, prompts, frames)


def test_bad_meshes(parts, mesh):
    v, f = mesh
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        _run(parts, (bad, f), "a box jumps", 16)
    with pytest.raises(ValueError, match="out of range"):
        _run(parts, (v, f + len(v)), "a box jumps", 16)


def test_token_positions_reach_the_sgtt_in_the_rest_frame(parts, mesh):
    # An SGTT with token_pos_bands gets each token's FPS vertex of the rest-normalised mesh: the
    # same positions whatever the mesh's own scale and place, and the sample depends on them.
    from amm_lightning.animate import mesh_latents, normalise_rest
    from amm_lightning.models.sgtt import SGTT

    vae, _, enc = parts
    torch.manual_seed(0)
    sgtt = SGTT.from_preset("tiny", token_pos_bands=2).eval()
    with torch.no_grad():
        sgtt.final.linear.weight.normal_(0.0, 0.1)
    seen = []

    def record(z_t, t, *args, **kw):
        seen.append(kw["token_pos"])
        return sgtt(z_t, t, *args, **kw)

    v, f = mesh
    runs = [animate(vae.net, record, enc, verts, f, "a box spins", 16, latent_stats=vae.latent_stats, steps=2)
            for verts in (v, (v - 10.0) * 0.25)]
    v_norm = torch.as_tensor(normalise_rest(np.asarray(v, np.float64))[0])
    shape, _ = mesh_latents(vae.net, v_norm, f)
    want = v_norm[shape.token_idx[0]].float()
    assert len(seen) == 4 and seen[0].shape[1:] == want.shape and want.abs().max() > 0.2
    for pos in seen:
        torch.testing.assert_close(pos[0], want, rtol=0, atol=1e-5)
    assert torch.isfinite(runs[0]).all()
    seen.clear()
    with torch.no_grad():  # other positions, same everything else: another sample
        moved = animate(vae.net, lambda z, t, *a, **kw: sgtt(z, t, *a, **{**kw, "token_pos": kw["token_pos"].flip(1)}),
                        enc, v, f, "a box spins", 16, latent_stats=vae.latent_stats, steps=2)
    assert not torch.allclose(moved, runs[0])


def test_rigidity_projects_the_decoded_motion(parts, mesh):
    """animate(rigidity=W) returns arap_project of what rigidity=0 returns, frame 0 still the input."""
    from amm_lightning.arap import arap_project

    v, f = mesh
    raw = _run(parts, mesh, "a box spins around", 16)[0].numpy()
    assert np.array_equal(_run(parts, mesh, "a box spins around", 16, rigidity=0.0)[0].numpy(), raw)
    out = _run(parts, mesh, "a box spins around", 16, rigidity=10.0)[0].numpy()
    extent = float(np.abs(v - v.mean(0)).max())
    # the projection is scale- and translation-covariant: done in the unit cube or in the input's frame alike
    assert np.abs(out - arap_project(raw, v, f, rigidity=10.0)).max() < 1e-4 * extent
    assert np.abs(out[0] - v).max() < 1e-5 * extent
    assert np.abs(out - raw).max() > 1e-4 * extent  # it did something to the untrained SGTT's motion
    for bad in (-1.0, float("nan"), "stiff", True):
        with pytest.raises(ValueError, match="rigidity must be a finite number >= 0"):
            _run(parts, mesh, "a box spins around", 16, rigidity=bad)
    same = _run(parts, mesh, "a box spins around", 16, rigidity=np.float32(10.0))[0].numpy()  # numpy scalars work
    assert np.allclose(same, out, atol=1e-6 * extent)
