"""amm-eval --generated: generation metrics of amm-sample's npz files (hand-made animations
with known answers), the paper's values beside them, previews, and one-line exit-2 errors
for files that cannot be scored."""

import json

import numpy as np
import pytest
from PIL import Image

from amm_lightning.evaluate import main
from amm_lightning.modules.generation_metrics import PAPER_REFERENCE, generation_metrics


def _grid_mesh(n: int = 5):
    """A bent n x n vertex sheet (non-planar, so rotations are well defined per 1-ring)."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), 0.3 * np.sin(3 * x.ravel()) * y.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, faces


def _rotz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rigid_motion(v: np.ndarray, frames: int = 6) -> np.ndarray:
    """Rotation about z plus a translation per frame: (T, N, 3)."""
    return np.stack([v @ _rotz(0.25 * t).T + np.array([0.05 * t, 0.0, 0.02 * t]) for t in range(frames)])


def _save(path, vertices, faces, **extra):
    # the layout amm-sample --format npz writes (io/sequence.write_npz)
    np.savez(path, vertices=np.asarray(vertices, np.float32), faces=np.asarray(faces, np.int64),
             fps=np.float32(30.0), prompt=np.array("a sheet turns"), **extra)
    return path


def test_rigid_rotation_scores_zero_distortion_and_table_shows_the_paper(tmp_path, capsys):
    v, faces = _grid_mesh()
    anim = _rigid_motion(v)
    path = _save(tmp_path / "rigid.npz", anim, faces)
    out_json = tmp_path / "res.json"
    assert main(["--generated", str(path), "--json", str(out_json)]) == 0
    table = capsys.readouterr().out
    res = json.loads(out_json.read_text())
    m = res["metrics"]
    assert m["lre"] < 1e-10  # a rigid motion has no ARAP residual
    assert m["rho_abn2"] == 0.0 and m["sir"] == 0.0
    assert m["amd"] > 0.01  # it does move
    # the same numbers as the library on the file's float32 arrays (no duplicate maths)
    direct = generation_metrics(anim.astype(np.float32), faces)
    for k in ("amd", "rho_abn2", "lre", "sir"):
        assert m[k] == pytest.approx(direct[k], rel=1e-9, abs=1e-15), k
    assert res["paper_reference"] == PAPER_REFERENCE
    assert res["num_samples"] == 1 and res["samples"][0]["rest"] == "frame 0"
    assert res["samples"][0]["frames"] == 6 and res["samples"][0]["vertices"] == 25
    # table: ours next to the paper's value for each of the four metrics
    rows = {line.split("(")[0].strip(): line.split() for line in table.splitlines() if "(" in line}
    assert set(rows) >= {"AMD", "rho_abn^2", "LRE", "SIR"}
    assert float(rows["AMD"][-1]) == PAPER_REFERENCE["amd"]
    assert float(rows["LRE"][-1]) == PAPER_REFERENCE["lre"]
    assert float(rows["SIR"][-1]) == PAPER_REFERENCE["sir"]
    assert float(rows["AMD"][-2]) == pytest.approx(m["amd"], rel=1e-3)


def test_rest_array_is_the_reference_when_present(tmp_path, capsys):
    """Every frame is the rest mesh stretched 3x along x: against frame 0 nothing deforms,
    against the file's rest pose the x edges are anomalous and the rings are not rigid."""
    v, faces = _grid_mesh()
    stretched = np.broadcast_to(v * np.array([3.0, 1.0, 1.0]), (4, *v.shape))
    with_rest = _save(tmp_path / "with_rest.npz", stretched, faces, rest=v.astype(np.float32))
    without = _save(tmp_path / "without.npz", stretched, faces)
    assert main(["--generated", str(with_rest), str(without), "--json", "-"]) == 0
    res = json.loads(capsys.readouterr().out)  # --json -: stdout is the JSON document alone
    by_file = {s["file"]: s for s in res["samples"]}
    a, b = by_file[str(with_rest)], by_file[str(without)]
    assert a["rest"] == "rest" and b["rest"] == "frame 0"
    assert a["rho_abn2"] > 0.2 and a["lre"] > 1e-4
    assert b["rho_abn2"] == 0.0 and b["lre"] < 1e-10
    assert res["metrics"]["rho_abn2"] == pytest.approx((a["rho_abn2"] + b["rho_abn2"]) / 2)


def test_folder_of_results_and_previews(tmp_path, capsys):
    v, faces = _grid_mesh()
    runs = tmp_path / "samples"
    runs.mkdir()
    _save(runs / "p0_s0.npz", _rigid_motion(v, 5), faces)
    _save(runs / "p1_s0.npz", _rigid_motion(v * 2.0, 7), faces)
    (runs / "p0_s0_metrics.json").write_text("{}")  # what amm-sample writes beside: ignored
    prev = tmp_path / "prev"
    assert main(["--generated", str(runs), "--preview", str(prev), "--preview-size", "48",
                 "--json", str(tmp_path / "r.json")]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["num_samples"] == 2 and [s["frames"] for s in res["samples"]] == [5, 7]
    assert sorted(p.name for p in prev.iterdir()) == ["p0_s0_preview.gif", "p0_s0_preview_sheet.png",
                                                     "p1_s0_preview.gif", "p1_s0_preview_sheet.png"]
    gif = Image.open(prev / "p1_s0_preview.gif")
    assert gif.n_frames == 7 and gif.size == (2 * 48, 48)  # rest pose | generated
    assert "4 preview files" in capsys.readouterr().out


def _bad_files(tmp_path):
    v, faces = _grid_mesh()
    anim = _rigid_motion(v, 4)
    nan = anim.copy()
    nan[2, 3, 1] = np.nan
    (tmp_path / "text.npz").write_text("not an archive")
    (tmp_path / "empty.npz").write_bytes(b"")
    np.save(tmp_path / "single.npy", anim)
    np.savez(tmp_path / "no_faces.npz", vertices=anim)
    np.savez(tmp_path / "objects.npz", vertices=np.array([anim, "x"], dtype=object), faces=faces)
    return {
        "missing.npz": ("no such file", None),
        "text.npz": ("not an npz file", None),
        "empty.npz": ("not an npz file", None),
        "single.npy": ("single .npy array", None),
        "no_faces.npz": ("no faces array", None),
        "objects.npz": ("pickled objects", None),
        "flat.npz": ("vertices must be (T >= 2", (anim[..., :2], faces)),
        "one_frame.npz": ("vertices must be (T >= 2", (anim[:1], faces)),
        "bad_faces.npz": ("face index out of range", (anim, faces + 100)),
        "faces_shape.npz": ("faces must be (M >= 1, 3)", (anim, faces[:, :2])),
        "nan.npz": ("NaN/Inf in 1 of 4 frames", (nan, faces)),
        "bad_rest.npz": ("rest must be (N, 3)", (anim, faces, v[:-1])),
    }


def test_bad_inputs_are_one_line_exit_2(tmp_path, capsys):
    cases = _bad_files(tmp_path)
    for name, (words, arrays) in cases.items():
        path = tmp_path / name
        if arrays is not None:
            extra = {"rest": arrays[2]} if len(arrays) == 3 else {}
            np.savez(path, vertices=arrays[0], faces=arrays[1], **extra)
        assert main(["--generated", str(path)]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"amm-eval: error: {path}"), (name, err)
        assert words in err[0], (name, err[0])
    # a good file next to a bad one still fails the run (no partial table)
    v, faces = _grid_mesh()
    good = _save(tmp_path / "good.npz", _rigid_motion(v), faces)
    assert main(["--generated", str(good), str(tmp_path / "nan.npz")]) == 2
    captured = capsys.readouterr()
    assert "nan.npz" in captured.err and "AMD" not in captured.out


def test_usage_errors(tmp_path, capsys):
    v, faces = _grid_mesh()
    good = str(_save(tmp_path / "good.npz", _rigid_motion(v), faces))
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    for argv, words in ((["--generated", good, "--bundle", "b"], "leave out --bundle"),
                        ([], "give --bundle and --shards"),
                        (["--generated", good, "--preview"], "--preview needs a folder"),
                        (["--generated", good, "--sir-frames", "0"], "--sir-frames"),
                        (["--generated", str(empty)], "holds no .npz")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (argv, err)
