"""data.clip_start_only / encode_latents --clip-start-only: the generator's windows that start at
frame 0 of their clip (motions from the rest pose). Every latent records its window start."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from amm_lightning.data.datamodule import MeshDataModule
import pytest

from amm_lightning.data.latent_datamodule import LatentStream, SGTTDataModule
from amm_lightning.data.latent_shards import decode_latent_sample, encode_latent_sample
from amm_lightning.data.pipeline import BadSampleWarning, SkipCounter, StreamSpec, raw_samples
from amm_lightning.data.sources import resolve_shards
from conftest import encode

SUBSET = "DM_4096v_16f_train"


def _raw_starts(data_dir: Path) -> dict[str, int]:
    """key -> data_prep's window start, read from the mesh shards themselves."""
    from data_prep import schema

    urls = resolve_shards(str(data_dir / SUBSET / "*.tar"))
    return {s.key: int(s.meta["start"]) for s in map(schema.decode_sample, raw_samples(urls, SkipCounter()))}


def _latents(folder: Path):
    return list(map(decode_latent_sample, raw_samples(resolve_shards(str(folder / "*.tar")), SkipCounter())))


def test_every_latent_records_its_window_start(latent_root, gen_data_root):
    starts = _raw_starts(gen_data_root / "demo")
    lat = _latents(latent_root / "latents" / "demo" / SUBSET)
    assert len(lat) == len(starts) and {s.meta["start"] for s in lat} != {0}  # the fixture has later windows
    assert all(s.meta["start"] == starts[s.key] for s in lat)


def test_encode_clip_start_only_keeps_the_first_window_of_each_clip(tiny_vae_bundle, gen_data_root, tmp_path):
    starts = _raw_starts(gen_data_root / "demo")
    out = encode(tiny_vae_bundle, gen_data_root / "demo", [SUBSET], tmp_path / "lat", "--clip-start-only")
    lat = _latents(out / SUBSET)
    assert sorted(s.key for s in lat) == sorted(k for k, v in starts.items() if v == 0)
    manifest = json.loads((out / SUBSET / "manifest.json").read_text())
    assert manifest["encode_settings"]["clip_start_only"] is True and manifest["num_samples"] == len(lat)


def test_mesh_stream_filters_and_crops_at_the_clip_start(gen_data_root):
    starts = _raw_starts(gen_data_root / "demo")
    stages = [{"name": "16f", "frames": 8, "train": SUBSET, "val": SUBSET}]  # 8 < 16: training would crop
    seen = {}
    for only in (False, True):
        dm = MeshDataModule(stages, data_dir=str(gen_data_root / "demo"), batch_size=4, num_workers=0,
                            epoch_steps=20, clip_start_only=only)
        dm.setup("fit")
        seen[only] = [b for b in dm.train_dataloader()]
    assert any(int(s) != 0 for b in seen[False] for s in b["starts"])  # random crops, later windows
    keys = {k for b in seen[True] for k in b["keys"]}
    assert keys and keys <= {k for k, v in starts.items() if v == 0}  # uncropped keys: no "@start" suffix
    assert all(int(s) == 0 for b in seen[True] for s in b["starts"])


def test_latent_stream_filters_and_names_latents_without_a_start(latent_root, tiny_vae_bundle):
    src = latent_root / "latents" / "demo"
    dm = SGTTDataModule(source="latents", data_dir=str(src), batch_size=2, vae_bundle=str(tiny_vae_bundle),
                        stages=[{"name": "16f", "frames": 16, "train": SUBSET, "val": SUBSET}], num_workers=0,
                        clip_start_only=True)
    dm.setup("fit")
    got = [k for b in dm.val_dataloader() for k in b["keys"]]
    assert got and sorted(got) == sorted(s.key for s in _latents(src / SUBSET) if s.meta["start"] == 0)

    # a latent encoded before the start was recorded: skipped, with a reason that says what to do
    s = next(x for x in _latents(src / SUBSET) if x.meta["start"] == 0)
    old = {k: v for k, v in s.meta.items() if k != "start"}
    raws = [encode_latent_sample(s.key, s.shape_latent, s.mu, s.logvar, s.rest, s.faces, m, s.text)
            for m in (old, s.meta)]
    stream = LatentStream(StreamSpec(urls=["unused.tar"], frames=16, vertex_buckets=[64], train=False,
                                     clip_start_only=True))
    counter = SkipCounter()
    with pytest.warns(BadSampleWarning, match="no window start recorded .* re-encode"):
        kept = list(stream._decoded(raws, np.random.default_rng(0), counter))
    assert [x.meta.get("start") for x in kept] == [0] and counter.reasons["no window start"] == 1


def test_window_start_reads_the_meta_without_decoding_and_leaves_bad_ones_to_decode(gen_data_root):
    from data_prep import schema

    raw = next(iter(raw_samples(resolve_shards(str(gen_data_root / "demo" / SUBSET / "*.tar")), SkipCounter())))
    assert schema.window_start(raw) == schema.decode_sample(raw).meta["start"]
    for bad in (b"{not json", b'{"start": "0"}', b"{}"):
        assert schema.window_start({**raw, schema.META_KEY: bad}) is None
    assert schema.window_start({k: v for k, v in raw.items() if k != schema.META_KEY}) is None
