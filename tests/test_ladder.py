"""The reconstruction ladder (amm_lightning.ladder): motions, scoring and the command."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from amm_lightning import ladder
from amm_lightning.animate import normalise_rest
from amm_lightning.bundles import WEIGHTS_NAME, write_bundle_config
from amm_lightning.io.mesh_input import load_static_mesh
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex


@pytest.fixture(scope="module")
def alien(real_data_dir):
    m = load_static_mesh(real_data_dir / "static" / "alien.glb")
    return "alien.glb", m.vertices, m.faces


def _edge_lengths(v, faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.linalg.norm(v[..., e[:, 0], :] - v[..., e[:, 1], :], axis=-1)


@pytest.mark.parametrize("motion", list(ladder.MOTIONS))
def test_motion_starts_at_rest_and_moves(alien, motion):
    _, v, f = alien
    rest, _, _ = normalise_rest(v)
    clip = ladder.motion_clip(motion, rest, 32)
    assert clip.shape == (32,) + rest.shape
    np.testing.assert_allclose(clip[0], rest, atol=1e-9)
    assert np.abs(clip - rest).max() > 0.02, "a ladder motion must move the mesh"
    lengths = _edge_lengths(clip, f)
    if motion in ladder.RIGID:  # rigid motions keep every edge length
        np.testing.assert_allclose(lengths, lengths[:1].repeat(32, 0), rtol=1e-9, atol=1e-12)
    else:
        assert not np.allclose(lengths, lengths[:1].repeat(32, 0), rtol=1e-3)


def test_spin_is_a_half_turn_about_y(alien):
    """One speed for every length: a half turn over the 32-frame cycle, a quarter in 16 frames."""
    _, v, _ = alien
    quarter = ladder.motion_clip("spin_y", v, 16)[-1] - v.mean(0)
    a, rel = 15 / 31 * np.pi, v - v.mean(0)  # frame 15 of the 32-frame cycle
    np.testing.assert_allclose(quarter[:, 0], np.cos(a) * rel[:, 0] + np.sin(a) * rel[:, 2], atol=1e-9)
    np.testing.assert_allclose(ladder.motion_clip("spin_y", v, 64)[:32], ladder.motion_clip("spin_y", v, 32))
    clip = ladder.motion_clip("spin_y", v, 32)
    c = v.mean(0)
    last = clip[-1] - c
    np.testing.assert_allclose(last[:, 0], -(v - c)[:, 0], atol=1e-9)
    np.testing.assert_allclose(last[:, 1], (v - c)[:, 1], atol=1e-9)
    np.testing.assert_allclose(last[:, 2], -(v - c)[:, 2], atol=1e-9)


class _Oracle(torch.nn.Module):
    """Returns the ground truth (ratio 0) or, with ``static``, frame 0 (ratio 1)."""

    def __init__(self, static: bool):
        super().__init__()
        self.static = static

    def forward(self, vertices, vertex_mask, edge_index, **_):
        from types import SimpleNamespace

        rec = vertices[:, :1].expand_as(vertices) if self.static else vertices
        return SimpleNamespace(vertices_rec=rec.clone())


def test_scores_against_exact_answers(alien):
    exact = ladder.run_ladder(_Oracle(False), [alien], ["hop", "bend"], [16, 32])
    static = ladder.run_ladder(_Oracle(True), [alien], ["hop", "bend"], [16, 32])
    for r in exact:
        assert r.ave == 0 and r.ratio == 0 and r.rho2_rec == 0
        assert r.rho2_rest_rec == r.rho2_rest_gt
    for r in static:
        assert r.ave == pytest.approx(r.static_ave) and r.ratio == pytest.approx(1.0)
        assert r.rho2_rest_rec == 0  # the rest pose has no anomalous edge
    assert next(r for r in exact if r.motion == "hop").rho2_rest_gt == 0
    table = ladder.format_table(static)
    assert "hop" in table and "bend" in table and "all" in table


def test_command_on_a_bundle(tmp_path, alien, real_data_dir):
    """amm-ladder on an untrained tiny bundle: its zero-initialised head predicts the rest
    pose, so every ratio is 1; sheets and JSON are written."""
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny")
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(bundle / WEIGHTS_NAME))
    write_bundle_config(bundle, "DyMeshVAEFlex", {"preset": "tiny"}, ema=False, global_step=0)
    out, js = tmp_path / "sheets", tmp_path / "ladder.json"
    rc = ladder.main(["--bundle", str(bundle), "--mesh", str(real_data_dir / "static" / "alien.glb"),
                      "--frames", "16", "32", "--motions", "spin_y", "translate_x", "--out", str(out),
                      "--json", str(js), "--sheet-size", "64"])
    assert rc == 0
    doc = json.loads(js.read_text())
    assert len(doc["rungs"]) == 4
    for r in doc["rungs"]:
        assert r["ratio"] == pytest.approx(1.0, abs=1e-5)
    sheets = sorted(p.name for p in out.glob("*_sheet.png"))
    assert sheets == ["alien_spin_y_16f_sheet.png", "alien_spin_y_32f_sheet.png",
                      "alien_translate_x_16f_sheet.png", "alien_translate_x_32f_sheet.png"]


def test_command_refuses_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # a missing bundle: one line from bundle.cli_errors
        ladder.main(["--bundle", str(tmp_path / "nope"), "--mesh", "x.glb"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0] and "not found" in err[0]
    assert ladder.main(["--bundle", str(tmp_path), "--mesh", "x.glb", "--frames", "1"]) == 2
    assert "--frames 1" in capsys.readouterr().err


def test_rest_coordinates_scale_by_the_first_frame(alien):
    _, v, f = alien
    clip = ladder.motion_clip("hop", v, 16)
    prep = ladder.clip_batch(clip, f, normalise="prep")["vertices"][0].numpy()
    rest = ladder.clip_batch(clip, f, normalise="rest")["vertices"][0].numpy()
    assert abs(np.abs(prep).max() - 0.5) < 1e-5  # every frame inside the cube
    assert abs(np.abs(rest[0] - rest[0].mean(0)).max() - 0.5) < 1e-5  # the rest pose fills it
    assert np.abs(rest).max() > 0.6  # so the hop leaves it
    with pytest.raises(ValueError, match="normalise"):
        ladder.clip_batch(clip, f, normalise="unit")
