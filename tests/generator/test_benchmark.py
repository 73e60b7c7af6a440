"""The text-alignment benchmark (issue 18): held-out meshes and paraphrased prompts really are
held out, its classifier and measures are right on the ground-truth motions, and the CLI
runs end to end on a tiny bundle."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from amm_lightning import benchmark as bm
from data_prep.synthetic import CAPTIONS, MOTIONS, animate as synth_motion, clip_spec


def test_prompts_are_paraphrases_not_in_the_training_captions():
    captions = bm.training_captions()
    assert len(captions) > 100
    templates = {t for temps in CAPTIONS.values() for t in temps}
    for name, prompts in bm.PROMPT_SETS.items():
        assert set(prompts) == set(MOTIONS), name
        for mesh in bm.held_out_meshes(None) + [{"obj": o} for o in bm.STATIC_MESHES]:
            for w in MOTIONS:
                assert bm.prompt_for(w, mesh["obj"], prompt_set=name).lower() not in captions
        assert not templates & set(prompts.values()), name
    # the two sets are different sentences for every word
    assert all(bm.PARAPHRASES[w] != bm.PARAPHRASES_CHECK[w] for w in MOTIONS)


def test_held_out_shapes_are_never_drawn_by_the_clip_generator():
    drawn = {(s["shape"], s["res"]) for s in (clip_spec(seed, i) for seed in range(3) for i in range(400))}
    assert not drawn & set(bm.HELD_OUT_SHAPES)
    # the --training-shapes diagnostic: the same shapes, each at a resolution the generator draws
    assert set(bm.TRAINING_SHAPES) <= drawn and {s for s, _ in bm.TRAINING_SHAPES} == {s for s, _ in bm.HELD_OUT_SHAPES}


def test_measures_on_ground_truth_motions():
    frames = 48
    for mesh in bm.held_out_meshes(None, ["sphere10", "figure5", "flag10"]):
        rest = mesh["vertices"]
        rel = {w: bm.relative(bm.ground_truth(mesh, w, frames), rest) for w in MOTIONS}
        for w in MOTIONS:  # each ground truth is nearest to itself, also up to a rotation
            d = [bm.distance(rel[w], rel[v]) for v in MOTIONS]
            assert int(np.argmin(d)) == MOTIONS.index(w)
            assert bm.aligned_distance(rel[w], rel[w]) < 1e-9
        lift, _ = bm.lift_and_turn(bm.ground_truth(mesh, "jump", 32), rest)
        _, turn = bm.lift_and_turn(bm.ground_truth(mesh, "spin", 32), rest)
        assert lift > 0.2 and turn > 90
    # a motion that goes back to the rest pose at every chunk boundary is caught
    t = np.arange(48)
    pulse = np.sin(np.pi * (t % 16) / 16)[:, None, None] * np.ones((1, 5, 3))
    assert bm.boundary_continuity(pulse)["return"] < 0.05
    smooth = (t / 47.0)[:, None, None] * np.ones((1, 5, 3))
    assert bm.boundary_continuity(smooth)["return"] > 0.9


def test_rotated_motion_is_recognised_only_up_to_rotation():
    mesh = bm.held_out_meshes(None, ["box5"])[0]
    rel = bm.relative(bm.ground_truth(mesh, "jump", 32), mesh["vertices"])
    c, s = np.cos(1.2), np.sin(1.2)
    r = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert bm.aligned_distance(rel @ r.T, rel) < 1e-6 < bm.distance(rel @ r.T, rel)


def test_cli_end_to_end_on_a_tiny_bundle(tiny_vae_bundle, tmp_path, capsys):
    from test_sgtt_stats import tiny_sgtt_bundle

    bundle = tiny_sgtt_bundle(tiny_vae_bundle, tmp_path / "sgtt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = bm.main(["--bundle", str(bundle), "--no-static", "--meshes", "sphere10", "--frames", "20",
                      "--steps", "1", "--out", str(tmp_path / "b")])
    out = capsys.readouterr().out
    assert rc == 0 and "accuracy" in out and "confusion" in out and "rho_abn2" in out
    report = json.loads((tmp_path / "b" / "benchmark.json").read_text())
    assert np.asarray(report["confusion"]).shape == (9, 9) and np.asarray(report["confusion"]).sum() == 9
    assert len(list((tmp_path / "b" / "sheets").glob("sphere10_*.png"))) == 9
    assert bm.main(["--bundle", str(bundle), "--static-dir", str(tmp_path / "nope")]) == 2
    assert "benchmark: error:" in capsys.readouterr().err
    # the diagnostic on a training resolution: the held-out name is unknown there, sphere8 is not
    assert bm.main(["--bundle", str(bundle), "--training-shapes", "--meshes", "sphere10"]) == 2
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert bm.main(["--bundle", str(bundle), "--training-shapes", "--meshes", "sphere8", "--frames", "20",
                        "--steps", "1", "--no-sheets", "--out", str(tmp_path / "t"), "--prompt-set", "check"]) == 0
    assert "1 TRAINING shapes (diagnostic) x 9 words, paraphrased prompts (set check)" in capsys.readouterr().out
    report = json.loads((tmp_path / "t" / "benchmark.json").read_text())
    assert report["training_shapes"] is True and report["prompt_set"] == "check"
    assert {r["prompt"] for r in report["rows"]} == {bm.prompt_for(w, "ball", prompt_set="check") for w in MOTIONS}
    # --rigidity: the measured motions are ARAP-projected, the decoder's own metrics printed beside
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert bm.main(["--bundle", str(bundle), "--training-shapes", "--meshes", "sphere8", "--frames", "20",
                        "--steps", "1", "--no-sheets", "--out", str(tmp_path / "r"), "--prompt-set", "check",
                        "--rigidity", "10"]) == 0
    out = capsys.readouterr().out
    assert "ARAP rigidity 10" in out and "the decoder's own output: amd" in out
    rigid = json.loads((tmp_path / "r" / "benchmark.json").read_text())
    assert rigid["rigidity"] == 10.0 and report["rigidity"] == 0.0 and "generated_raw" not in report["rows"][0]
    for a, b in zip(report["rows"], rigid["rows"]):  # same seed: the raw motions are the unprojected run's
        assert b["generated_raw"] == a["generated"]
    assert any(b["generated"] != b["generated_raw"] for b in rigid["rows"])
    assert bm.main(["--bundle", str(bundle), "--rigidity", "-1"]) == 2
    assert "--rigidity must be a finite number >= 0" in capsys.readouterr().err
    assert bm.main(["--bundle", str(bundle), "--rigidity", "1e9"]) == 2  # past the range: one line, no traceback
    assert "rigidity 1e+09: must be between 0 and 10000" in capsys.readouterr().err


def test_motion_family_recognises_a_word_at_another_tempo_and_phase():
    # a jump at another amplitude / frequency, starting mid-hop, is nearest the jump family; the
    # single instance (amp 0.8, freq 1, phase 0) need not say so
    frames = 32
    for name in ("sphere10", "box5"):
        mesh = bm.held_out_meshes(None, [name])[0]
        rest = mesh["vertices"]
        words = list(MOTIONS)
        jump = list(bm.motion_family(mesh, "jump", frames))
        assert len(jump) == len(bm.FAMILY_AMPS) * len(bm.FAMILY_FREQS) * len(bm.FAMILY_PHASES)
        assert all(f.shape == (frames, len(rest), 3) and np.abs(f[0]).max() == 0 for f in jump)  # from frame 0
        rels = []
        for w in words:
            t = 0.5 / 1.4 + np.arange(frames) / bm.FPS  # frequency 1.4, half a period in
            x = bm._normalised(synth_motion(w, rest, mesh["labels"], t, 0.6, 1.4, mesh["kind"]), rest)
            rels.append(x - x[:1])
        d = bm.family_distances(mesh, np.stack(rels), words, frames)  # (9, 9)
        assert (d.argmin(axis=1) == np.arange(len(words))).all() and np.diag(d).max() < 1e-9, (name, d)
        assert (d > 1e-6).sum() == len(words) * (len(words) - 1)  # no other word's family holds it


def test_the_words_line_counts_words_right_on_more_than_half_their_meshes():
    from amm_lightning.benchmark_report import words_line

    conf = [[5, 3, 0], [4, 4, 0], [0, 1, 7]]  # 8 meshes per word: 5 > 4 counts, 4 of 8 does not
    line = words_line({"words": ["jump", "spin", "wave"], "confusion_family": conf})
    assert line == "words right on more than half of their 8 meshes: 2 of 3 (jump 5, spin 4, wave 7)"
