"""bundle_hash (v2) covers every file a bundle loader reads, latent statistics included; a hash
recorded before v2 (weights + config only) still matches its bundle, with a warning, so that
existing SGTT bundles, checkpoints and latent shards keep loading; export records the v2 hash."""

from __future__ import annotations

import json
import shutil

import pytest

from amm_lightning.bundles import bundle_hash, bundle_hash_matches, legacy_bundle_hash


def _vae(tiny_sampling_bundle, tmp_path):
    dst = tmp_path / "vae"
    shutil.copytree(tiny_sampling_bundle / "vae", dst)
    return dst


def test_every_file_is_covered(tiny_sampling_bundle, tmp_path):
    vae = _vae(tiny_sampling_bundle, tmp_path)
    h = bundle_hash(vae)
    stats = json.loads((vae / "latent_stats.json").read_text())
    stats["traj"]["std"] = [s * 1e6 for s in stats["traj"]["std"]]
    (vae / "latent_stats.json").write_text(json.dumps(stats))
    assert bundle_hash(vae) != h
    legacy = legacy_bundle_hash(vae)
    (vae / "latent_stats.safetensors").write_bytes(b"x")
    assert legacy_bundle_hash(vae) == legacy  # the old hash does not see the statistics
    assert bundle_hash(vae) not in (h, legacy)
    (vae / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="lacks config.json"):
        bundle_hash(vae)


def test_legacy_record_matches_with_a_warning(tiny_sampling_bundle, tmp_path):
    vae = _vae(tiny_sampling_bundle, tmp_path)
    assert bundle_hash_matches(vae, bundle_hash(vae))
    assert not bundle_hash_matches(vae, "0" * 64)
    with pytest.warns(UserWarning, match="recorded before v2"):
        assert bundle_hash_matches(vae, legacy_bundle_hash(vae))


def test_sgtt_bundle_with_a_legacy_record_loads_and_export_upgrades_it(tiny_sampling_bundle, tmp_path):
    from amm_lightning.bundles import complete_sgtt_bundle, load_sgtt_bundle

    sgtt = tmp_path / "sgtt"
    shutil.copytree(tiny_sampling_bundle, sgtt)
    cfg = json.loads((sgtt / "config.json").read_text())
    cfg["vae_bundle"]["hash"] = legacy_bundle_hash(sgtt / "vae")  # as amm-export wrote it before v2
    (sgtt / "config.json").write_text(json.dumps(cfg))
    with pytest.warns(UserWarning, match="re-export"):
        load_sgtt_bundle(sgtt)
    complete_sgtt_bundle(sgtt, {"vae_bundle": str(sgtt / "vae"), "vae_bundle_hash": cfg["vae_bundle"]["hash"],
                                "text_encoder": cfg["text_encoder"]}, copy_vae=False)
    assert json.loads((sgtt / "config.json").read_text())["vae_bundle"]["hash"] == bundle_hash(sgtt / "vae")
