"""amm-eval on a tiny bundle and tiny synthetic shards: JSON metrics equal a direct
computation on the same batches, GLBs are written in original coordinates."""

import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from amm_lightning.data.datamodule import MeshDataModule
from amm_lightning.evaluate import main
from amm_lightning.bundles import WEIGHTS_NAME, write_bundle_config
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.modules import metrics
from data_prep.pipeline import prepare
from data_prep.readers import read_any
from data_prep.synthetic import source_name, synthetic_sources

# small procedural meshes (18-216 vertices) keep the CPU forward passes short
CLIPS = (2, 7, 11, 16, 23, 26)
TEST_CLIPS = (2, 26)
BATCH, BATCHES, NUM_GLB = 4, 3, 2


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    torch.manual_seed(0)
    net = DyMeshVAEFlex(preset="tiny")
    bundle = root / "bundle"
    bundle.mkdir()
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(bundle / WEIGHTS_NAME))
    write_bundle_config(bundle, "DyMeshVAEFlex", {"preset": "tiny"}, ema=False, global_step=0)
    sources = [s for i in CLIPS for s in synthetic_sources(1, 0, start=i)]
    summary = prepare([], root / "shards", sources=sources, windows=(16,),
                      subset_max_vertices=(4096,),
                      test_sources=tuple(source_name(0, i) for i in TEST_CLIPS))
    assert summary["subsets"]["DM_4096v_16f_test"] >= BATCH * BATCHES
    return root, bundle, net.eval()


def _direct(net, shards_root):
    """The same split read through the datamodule and scored by hand."""
    dm = MeshDataModule(stages=[{"name": "t", "train": "DM_4096v_16f_test",
                                 "test": "DM_4096v_16f_test", "frames": 16, "batch_size": BATCH}],
                        data_dir=str(shards_root), num_workers=0, val_num_workers=0,
                        prefetch_factor=None, rank=0, world_size=1)
    rows, batches = [], []
    with torch.no_grad():
        for i, batch in enumerate(dm.test_dataloader()):
            if i == BATCHES:
                break
            out = net(batch["vertices"], batch["vertex_mask"], batch["edge_index"],
                      normals=batch["normals"], frame_mask=batch["frame_mask"],
                      sample_posterior=False, faces=batch["faces"])
            pred, gt = out.vertices_rec, batch["vertices"]
            vm, fm = batch["vertex_mask"], batch["frame_mask"]
            rho = metrics.rho_abn(pred, gt, batch["edge_index"], vm, fm, taus=(2.0, 5.0, 10.0))
            values = {"ave": metrics.ave(pred, gt, vm, fm),
                      "static_ave": metrics.ave(gt[:, :1].expand_as(gt), gt, vm, fm), "rho_abn_2": rho[2.0],
                      "rho_abn_5": rho[5.0], "rho_abn_10": rho[10.0],
                      "amd_rec": metrics.amd(pred, vm, fm), "amd_gt": metrics.amd(gt, vm, fm)}
            for b, key in enumerate(batch["keys"]):
                rows.append({"key": key, **{k: float(v[b]) for k, v in values.items()}})
            batches.append(batch)
    return rows, batches


def test_metrics_json_matches_a_direct_computation_and_glbs(setup, capsys):
    root, bundle, net = setup
    out_json, glb_dir = root / "res.json", root / "glb"
    rc = main(["--bundle", str(bundle), "--shards", str(root / "shards" / "DM_4096v_16f_test"),
               "--batch-size", str(BATCH), "--max-batches", str(BATCHES), "--write-glb",
               str(glb_dir), "--num-glb", str(NUM_GLB), "--json", str(out_json),
               "--device", "cpu"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "rho_abn_10" in table and f"{BATCH * BATCHES} samples in {BATCHES} batches" in table
    names = [line.split()[0] for line in table.splitlines() if line[:1].isalpha()]
    assert names[names.index("ave") + 1] == "static_ave"  # issue 9: printed next to AVE
    res = json.loads(out_json.read_text())
    assert res["frames"] == 16 and res["num_batches"] == BATCHES
    assert res["num_samples"] == BATCH * BATCHES
    assert all(math.isfinite(v) for v in res["metrics"].values())
    assert set(res["metrics"]) == {"ave", "static_ave", "rho_abn_2", "rho_abn_5", "rho_abn_10", "amd_rec",
                                   "amd_gt"}

    rows, batches = _direct(net, root / "shards")
    assert [r["key"] for r in res["samples"]] == [r["key"] for r in rows]
    for name, value in res["metrics"].items():
        expected = np.mean([r[name] for r in rows])
        assert value == pytest.approx(expected, rel=1e-5, abs=1e-7), name
        got = [s[name] for s in res["samples"]]
        np.testing.assert_allclose(got, [r[name] for r in rows], rtol=1e-5, atol=1e-7)
    assert res["metrics"]["amd_gt"] > 0  # the clips move

    # GLBs: ground truth and reconstruction of the first NUM_GLB samples, original coordinates
    assert len(res["glb"]) == 2 * NUM_GLB == len(list(glb_dir.glob("*.glb")))
    batch = batches[0]
    for b in range(NUM_GLB):
        gt_path, rec_path = res["glb"][2 * b], res["glb"][2 * b + 1]
        assert gt_path.endswith("_gt.glb") and rec_path.endswith("_rec.glb")
        n = int(batch["num_vertices"][b])
        original = (batch["vertices"][b, :, :n] * batch["scale"][b]
                    + batch["center"][b]).numpy()
        (gt,) = read_any(gt_path)
        assert gt.vertices.shape == original.shape
        tol = 1e-5 * max(1.0, float(np.abs(original).max()))
        np.testing.assert_allclose(gt.vertices, original, atol=tol)
        faces = batch["faces"][b].numpy()
        np.testing.assert_array_equal(gt.faces, faces[(faces >= 0).all(axis=1)])
        (rec,) = read_any(rec_path)
        assert rec.vertices.shape == original.shape


def test_missing_bundle_or_shards_exit_2_naming_the_path(setup, capsys, tmp_path):
    root, bundle, _ = setup
    shards = str(root / "shards" / "DM_4096v_16f_test")
    missing = tmp_path / "no_bundle"
    assert main(["--bundle", str(missing), "--shards", shards]) == 2
    assert str(missing) in capsys.readouterr().err
    empty = tmp_path / "empty_bundle"
    empty.mkdir()
    assert main(["--bundle", str(empty), "--shards", shards]) == 2
    assert "config.json" in capsys.readouterr().err
    gone = root / "shards" / "DM_4096v_16f_nope"
    assert main(["--bundle", str(bundle), "--shards", str(gone)]) == 2
    assert str(gone) in capsys.readouterr().err


def test_preview_gifs_and_contact_sheets_of_the_written_samples(setup, capsys, tmp_path):
    """--preview without a folder renders into the --write-glb folder: one GIF (ground truth |
    reconstruction) + PNG contact sheet per sample that got GLBs; --preview DIR elsewhere."""
    from PIL import Image

    root, bundle, _ = setup
    shards = str(root / "shards" / "DM_4096v_16f_test")
    glb_dir = tmp_path / "glb"
    rc = main(["--bundle", str(bundle), "--shards", shards, "--batch-size", str(BATCH),
               "--max-batches", "1", "--write-glb", str(glb_dir), "--num-glb", str(NUM_GLB),
               "--preview", "--preview-size", "48", "--json", str(tmp_path / "r.json"), "--device", "cpu"])
    assert rc == 0
    assert f"{2 * NUM_GLB} preview files in {glb_dir}" in capsys.readouterr().out
    res = json.loads((tmp_path / "r.json").read_text())
    gifs = sorted(glb_dir.glob("*_preview.gif"))
    sheets = sorted(glb_dir.glob("*_preview_sheet.png"))
    assert len(gifs) == len(sheets) == NUM_GLB and len(res["previews"]) == 2 * NUM_GLB
    # the previews belong to the samples that got GLBs
    glb_keys = sorted(p.name[:-len("_gt.glb")] for p in glb_dir.glob("*_gt.glb"))
    assert sorted(p.name[:-len("_preview.gif")] for p in gifs) == glb_keys
    gif = Image.open(gifs[0])
    assert gif.n_frames == 16 and gif.size == (2 * 48, 48)  # all frames, two panels
    assert Image.open(sheets[0]).format == "PNG"

    own = tmp_path / "previews"
    assert main(["--bundle", str(bundle), "--shards", shards, "--batch-size", str(BATCH),
                 "--max-batches", "1", "--num-glb", "1", "--preview", str(own),
                 "--preview-size", "32", "--device", "cpu"]) == 0
    assert len(list(own.glob("*_preview.gif"))) == 1 and not list(own.glob("*.glb"))
    capsys.readouterr()
    assert main(["--bundle", str(bundle), "--shards", shards, "--preview"]) == 2
    assert "--preview needs a folder" in capsys.readouterr().err
