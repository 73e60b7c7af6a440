"""End to end: the real set plus broken files -> shards, manifests, resume, determinism."""

import hashlib
import io
import json
import pickle
import shutil

import numpy as np
import pytest
import webdataset as wds

from data_prep import prepare, schema
from data_prep.cli import main as cli_main
from data_prep.process import PrepConfig, clean_clip
from data_prep.readers import read_any
from data_prep.readers.anime import write_anime
from data_prep.synthetic import synthetic_sources


class Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


def moving_mesh(t=40, n=50, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)).astype(np.float32)
    phase = np.linspace(0, 3 * np.pi, t)
    v = base[None] + 0.4 * np.sin(phase)[:, None, None] * base[None, :, [1, 2, 0]]
    faces = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
    return v.astype(np.float32), faces


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory, real_data_dir):
    d = tmp_path_factory.mktemp("inputs")
    data = (real_data_dir / "CesiumMan.glb").read_bytes()
    (d / "truncated.glb").write_bytes(data[: len(data) * 2 // 3])
    v, f = moving_mesh()
    write_anime(d / "liar.anime", v, f)
    raw = bytearray((d / "liar.anime").read_bytes())
    raw[4:8] = np.array([10_000_000], "<i4").tobytes()
    (d / "liar.anime").write_bytes(bytes(raw))
    (d / "evil.bin").write_bytes(pickle.dumps({"vertices": v, "faces": f,
                                               "caption": Evil(str(d / "pwned"))}))
    nan_v = v.copy()
    nan_v[3, 7, 1] = np.nan
    np.savez(d / "nan.npz", vertices=nan_v, faces=f)
    np.savez(d / "badidx.npz", vertices=v, faces=np.concatenate([f, [[0, 1, 999]]]))
    np.savez(d / "good.npz", vertices=v, faces=f)
    write_anime(d / "fine.anime", *moving_mesh(seed=1))
    lines = [{"source": "good", "caption": "a tangled ribbon writhes"},
             {"source": "robot.glb", "clip": "Robot_Walking", "caption": "a robot walks forward"},
             {"source": "fine", "captions": ["a ribbon coils", "a ribbon winds itself up"]}]
    (d / "captions.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    return d


@pytest.fixture(scope="module")
def prepared(tmp_path_factory, real_data_dir, bad_dir):
    out = tmp_path_factory.mktemp("shards")
    summary = prepare([real_data_dir, bad_dir], out, jobs=2)
    return out, summary


def read_subset(out, subset):
    folder = out / subset
    manifest = json.loads((folder / schema.MANIFEST_NAME).read_text())
    samples = []
    for shard in manifest["shards"]:
        for raw in wds.WebDataset(str(folder / shard), shardshuffle=False):
            samples.append(schema.decode_sample(raw))
    return manifest, samples


def test_bad_files_are_listed_and_the_run_succeeds(prepared, bad_dir):
    out, summary = prepared
    reasons = {e["source"]: e["reason"] for e in summary["rejected"]}
    assert "truncated GLB" in reasons["truncated.glb"] or "truncated" in reasons["truncated.glb"]
    assert "implies" in reasons["liar.anime"] and "file has" in reasons["liar.anime"]
    assert "refused" in reasons["evil.bin"] and "open" in reasons["evil.bin"]
    assert not (bad_dir / "pwned").exists()
    assert "NaN" in reasons["nan.npz"]
    assert "out of range" in reasons["badidx.npz"]
    assert reasons["static/alien.glb"].startswith("static")
    assert reasons["static/dragon.glb"].startswith("static")
    by_clip = {(e["source"], e["clip"]): e["reason"] for e in summary["rejected"]}
    assert by_clip[("greenman.glb", "0_pose")] == "too short (5 frames < 16)"
    # every rejected entry is in every manifest
    manifest = json.loads((out / "DM_4096v_16f_train" / "manifest.json").read_text())
    assert manifest["rejected"] == summary["rejected"]
    for source in ("good.npz", "fine.anime", "CesiumMan.glb", "robot.glb", "AnimatedMorphCube.glb",
                   "SimpleSkin.gltf", "AnimatedMorphSphere/AnimatedMorphSphere.gltf"):
        assert (source, "") not in by_clip
    assert summary["accepted_sources"] >= 7
    # the external .bin of AnimatedMorphSphere is a buffer, not an input
    assert "AnimatedMorphSphere/AnimatedMorphSphere.bin" not in reasons


def test_manifests_and_samples_follow_the_schema(prepared):
    out, summary = prepared
    total = 0
    for name, count in summary["subsets"].items():
        manifest, samples = read_subset(out, name)
        for field in schema.MANIFEST_FIELDS:
            assert field in manifest
        assert manifest["num_samples"] == len(samples) == count == sum(manifest["shard_samples"])
        assert sum(manifest["vertex_histogram"]["counts"]) == count
        assert sum(manifest["chunk_histogram"].values()) == count
        maxv, frames, split = schema.parse_subset_name(name)
        for s in samples:
            assert s.vertices.shape[0] == frames and s.meta["T"] == frames
            assert s.meta["N"] <= maxv and s.meta["split"] == split and s.meta["subset"] == name
            assert np.abs(s.vertices).max() <= 0.5 + 1e-6
            assert s.meta["num_chunks"] == frames // 16
            assert s.meta["synthetic"] is False
            assert s.meta["caption"]
        total += count
    assert total > 0
    assert summary["subsets"]["DM_4096v_16f_train"] <= summary["subsets"]["DM_8192v_16f_train"]


def test_center_and_scale_recover_the_original(prepared, real_data_dir):
    out, _ = prepared
    samples = []
    for split in schema.SPLITS:
        samples += [s for s in read_subset(out, f"DM_4096v_32f_{split}")[1]
                    if s.meta["source"] == "CesiumMan.glb"]
    assert samples
    s = samples[0]
    clip = clean_clip(read_any(real_data_dir / "CesiumMan.glb")[0], PrepConfig())
    original = clip.vertices[s.meta["start"]:s.meta["start"] + 32]
    restored = s.vertices * s.meta["scale"] + np.array(s.meta["center"])
    np.testing.assert_allclose(restored, original, atol=1e-5)
    assert s.meta["N"] == clip.vertices.shape[1]
    np.testing.assert_array_equal(s.faces, clip.faces)


def test_splits_are_by_source_and_val_is_not_empty(prepared):
    out, summary = prepared
    split_of = {}
    for name in summary["subsets"]:
        for s in read_subset(out, name)[1]:
            assert split_of.setdefault(s.meta["source_id"], s.meta["split"]) == s.meta["split"]
    assert "val" in split_of.values() and "train" in split_of.values()
    assert json.loads((out / "splits.json").read_text()) == \
        {k: v for k, v in split_of.items()} | {k: v for k, v in
                                               json.loads((out / "splits.json").read_text()).items()}


def test_captions_from_sidecar_and_fallback(prepared):
    out, summary = prepared
    captions, phrasings = {}, {}
    for name in summary["subsets"]:
        if name.startswith("DM_50000v_16f"):
            for s in read_subset(out, name)[1]:
                captions[(s.meta["source"], s.meta["clip"])] = s.meta["caption"]
                phrasings[(s.meta["source"], s.meta["clip"])] = s.meta.get("captions")
    # a "captions" list: every phrasing kept, the first is the caption; one caption: no list
    assert phrasings[("fine.anime", "")] == ["a ribbon coils", "a ribbon winds itself up"]
    assert captions[("fine.anime", "")] == "a ribbon coils"
    assert phrasings[("good.npz", "")] is None
    assert captions[("good.npz", "")] == "a tangled ribbon writhes"
    assert captions[("robot.glb", "Robot_Walking")] == "a robot walks forward"
    assert captions[("robot.glb", "Robot_Running")] == "a robot running"
    assert captions[("CesiumMan.glb", "")] == "a cesium man moving"


def _tree_digest(out):
    h = hashlib.sha256()
    for p in sorted(out.glob("DM_*/*")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def test_rerun_skips_finished_sources_and_gives_identical_output(prepared, real_data_dir, bad_dir):
    out, first = prepared
    before = _tree_digest(out)
    again = prepare([real_data_dir, bad_dir], out, jobs=1)
    assert again["skipped_finished"] == again["sources"] == first["sources"]
    assert _tree_digest(out) == before


def test_output_does_not_depend_on_jobs_or_array_tasks(tmp_path):
    sources = synthetic_sources(10, seed=3)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    sa = prepare([], a, sources=sources, jobs=1)
    prepare([], b, sources=sources, jobs=2)
    for task in range(3):  # an array job: stage slices, then one run assembles
        part = prepare([], c, sources=sources, task_index=task, num_tasks=3)
        assert "subsets" not in part
    sc = prepare([], c, sources=sources)
    assert sc["skipped_finished"] == 10
    assert _tree_digest(a) == _tree_digest(b) == _tree_digest(c)
    assert sa["samples_written"] > 0
    manifest, samples = read_subset(a, "DM_4096v_16f_train")
    assert all(s.meta["synthetic"] for s in samples)


def test_cli_with_float16_and_reverse(tmp_path, bad_dir, capsys):
    inputs = tmp_path / "in"
    inputs.mkdir()
    shutil.copy(bad_dir / "good.npz", inputs / "good.npz")
    shutil.copy(bad_dir / "nan.npz", inputs / "nan.npz")
    rc = cli_main([str(inputs / "*.npz"), "--out", str(tmp_path / "o"), "--float16", "--reverse",
                   "--windows", "16", "--stride", "16:4", "--subsets", "4096", "--val-fraction", "0",
                   "--test-fraction", "0", "--min-val-sources", "0", "--min-test-sources", "0"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "nan.npz" in text and "NaN" in text
    manifest, samples = read_subset(tmp_path / "o", "DM_4096v_16f_train")
    raw = next(iter(wds.WebDataset(str(tmp_path / "o" / "DM_4096v_16f_train" / manifest["shards"][0]),
                                   shardshuffle=False)))
    assert np.load(io.BytesIO(raw["vertices.npy"])).dtype == np.float16
    starts = sorted((s.meta["start"], s.meta["reversed"]) for s in samples)
    assert starts == sorted([(s, r) for s in range(0, 25, 4) for r in (False, True)])
    assert manifest["prep_config"]["vertex_dtype"] == "float16"


def test_displacement_mode_is_in_the_manifest_and_the_cache_key(tmp_path):
    sources = synthetic_sources(3, seed=5)
    first = prepare([], tmp_path, sources=sources, windows=(16,), subset_max_vertices=(4096,))
    manifest = json.loads((tmp_path / "DM_4096v_16f_train" / "manifest.json").read_text())
    assert manifest["prep_config"]["displacement_mode"] == "from_first"
    assert first["skipped_finished"] == 0
    # another measure means other windows: every source is staged again
    other = prepare([], tmp_path, sources=sources, windows=(16,), subset_max_vertices=(4096,),
                    displacement_mode="consecutive")
    assert other["skipped_finished"] == 0
    manifest = json.loads((tmp_path / "DM_4096v_16f_train" / "manifest.json").read_text())
    assert manifest["prep_config"]["displacement_mode"] == "consecutive"
    again = prepare([], tmp_path, sources=sources, windows=(16,), subset_max_vertices=(4096,),
                    displacement_mode="consecutive")
    assert again["skipped_finished"] == 3


def _all_samples(out):
    samples = []
    for folder in sorted(out.glob("DM_*")):
        samples += read_subset(out, folder.name)[1]
    return samples


def test_cli_one_run_mixes_real_and_synthetic_clips(tmp_path, real_data_dir, capsys):
    out = tmp_path / "demo"
    rc = cli_main([str(real_data_dir / "RiggedFigure.glb"), "--synthetic", "4",
                   "--synthetic-seed", "0", "--out", str(out), str(real_data_dir / "static"),
                   "--windows", "16", "32", "--subsets", "4096", "-q"])
    assert rc == 0  # the static meshes are rejected, the run still succeeds
    summary = json.loads((out / "prep_summary.json").read_text())
    assert summary["sources"] == 4 + 1 + 2
    assert {e["source"] for e in summary["rejected"]} == {"alien.glb", "dragon.glb"}
    assert sorted(p.name.split("_")[2] for p in out.glob("DM_*_train")) == ["16f", "32f"]
    assert all(p.name.startswith("DM_4096v_") for p in out.glob("DM_*"))
    samples = _all_samples(out)
    sources = {s.meta["source"]: s.meta["synthetic"] for s in samples}
    assert sources.pop("RiggedFigure.glb") is False
    assert sources and all(sources.values())
    assert all(k.startswith("synthetic/s0/") for k in sources)
    assert {s.meta["T"] for s in samples} == {16, 32}


def test_cli_exit_codes_and_list_spellings(tmp_path, real_data_dir, capsys):
    # nothing accepted -> 1, with the reason on stderr
    rc = cli_main([str(real_data_dir / "static"), "--out", str(tmp_path / "none"), "-q"])
    assert rc == 1
    assert "nothing accepted" in capsys.readouterr().err
    # usage errors -> 2
    assert cli_main(["--out", str(tmp_path / "u1")]) == 2
    assert cli_main(["x", "--out", str(tmp_path / "u2"), "--task-index", "0"]) == 2
    assert cli_main(["--synthetic", "-1", "--out", str(tmp_path / "u3")]) == 2
    assert cli_main(["x", "--out", str(tmp_path / "u4"), "--windows", "16", "--min-frames",
                     "16", "--displacement-mode", "consecutive", "--fps", "30",
                     "--subsets", "4096", "--max-frames", "200", "--stride", "8",
                     "--val-fraction", "0.1", "--shard-max-mb", "1", "--no-tail-window",
                     "--json"]) == 1  # a missing input is a rejection, not a usage error
    for bad in (["--windows", "16", "abc"], ["--displacement-mode", "per_frame"]):
        with pytest.raises(SystemExit) as e:
            cli_main(["--synthetic", "1", "--out", str(tmp_path / "u5"), *bad])
        assert e.value.code == 2
    assert "not an integer (put inputs before" in capsys.readouterr().err
    # comma and space separated lists mean the same
    from data_prep.cli import build_parser, _flat
    a = build_parser().parse_intermixed_args(["--out", "o", "--windows", "16", "32",
                                              "--subsets", "4096,8192"])
    b = build_parser().parse_intermixed_args(["--out", "o", "--windows", "16,32",
                                              "--subsets", "4096", "8192"])
    assert _flat(a.windows) == _flat(b.windows) == (16, 32)
    assert _flat(a.subsets) == _flat(b.subsets) == (4096, 8192)
