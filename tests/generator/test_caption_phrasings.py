"""Every phrasing of a clip reaches the generator: data_prep keeps them (meta "captions"),
encode_latents caches each one's text states (texts.npy) and a training stream reads another
phrasing per visit, with the text states of the phrasing it names; evaluation reads the caption."""

from __future__ import annotations

import numpy as np
import pytest

from amm_lightning.data.datamodule import DEFAULT_VERTEX_BUCKETS
from amm_lightning.data.latent_datamodule import LatentStream
from amm_lightning.data.latent_shards import LatentShardError, encode_latent_sample, decode_latent_sample
from amm_lightning.data.pipeline import MeshStream, StreamSpec
from amm_lightning.data.sources import resolve_shards
from conftest import encode
from test_latents import _latent_samples


@pytest.fixture(scope="module")
def text_latents(gen_data_root, tiny_vae_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("phrasings")
    return encode(tiny_vae_bundle, gen_data_root / "demo", ["DM_4096v_16f_val"], out, "--text-encoder", "minilm")


def _spec(urls, train, **kw):
    return StreamSpec(urls=urls, frames=16, vertex_buckets=DEFAULT_VERTEX_BUCKETS, batch_size=4, train=train, **kw)


def test_encode_latents_caches_the_states_of_every_phrasing(text_latents, minilm):
    samples = _latent_samples(text_latents / "DM_4096v_16f_val")
    multi = [s for s in samples.values() if s.num_captions > 1]
    assert multi, "the procedural clips have several phrasings each"
    s = multi[0]
    caps = s.meta["captions"]
    assert caps[0] == s.caption and len(caps) == s.num_captions
    states = minilm(caps)
    for i, c in enumerate(caps):
        other = s.with_caption(i)
        want = states.tokens[i][states.mask[i]].float().numpy()
        assert other.caption == c
        np.testing.assert_allclose(other.text, want, atol=2e-2, rtol=2e-2)  # float16 in the shard
    np.testing.assert_array_equal(s.with_caption(0).text, s.text)


def test_training_streams_read_every_phrasing_and_evaluation_the_caption(text_latents, gen_data_root):
    urls = resolve_shards(str(text_latents / "DM_4096v_16f_val" / "*.tar"))
    by_key = _latent_samples(text_latents / "DM_4096v_16f_val")
    seen: dict[str, set] = {}
    for epoch in range(6):
        for batch in LatentStream(_spec(urls, True, epoch=epoch, num_batches=4, draw_captions=True)):
            for b, key in enumerate(batch["keys"]):
                s = by_key[key]
                c = batch["captions"][b]
                seen.setdefault(key, set()).add(c)
                i = s.meta.get("captions", [s.caption]).index(c)  # a phrasing of this clip
                text = batch["text"][b][batch["text_mask"][b]].numpy()
                np.testing.assert_allclose(text, s.with_caption(i).text if s.num_captions > 1 else s.text)
    assert max(len(v) for v in seen.values()) >= 2
    for batch in LatentStream(_spec(urls, False)):
        assert batch["captions"] == [by_key[k].caption for k in batch["keys"]]

    # the mesh stream (the SGTT trained on raw shards) draws the same way; batches list them all
    raw_urls = resolve_shards("DM_4096v_16f_val", str(gen_data_root / "demo"))
    drawn = {}
    for epoch in range(6):
        for batch in MeshStream(_spec(raw_urls, True, epoch=epoch, num_batches=4, normalise="rest",
                                      draw_captions=True)):
            for b, key in enumerate(batch["keys"]):
                assert batch["captions"][b] in batch["caption_lists"][b]
                drawn.setdefault(key.split("@")[0], set()).add(batch["captions"][b])
    assert max(len(v) for v in drawn.values()) >= 2
    for batch in MeshStream(_spec(raw_urls, False, normalise="rest")):
        assert batch["captions"] == [c[0] for c in batch["caption_lists"]]
    # the VAE's training stream reads no caption: no draw, so its random crops stay what they were
    pairs = [(c, lists) for b in MeshStream(_spec(raw_urls, True, num_batches=4, normalise="rest"))
             for c, lists in zip(b["captions"], b["caption_lists"])]
    assert pairs and all(c == lists[0] for c, lists in pairs)


def test_bad_phrasing_members_are_refused(text_latents):
    s = next(s for s in _latent_samples(text_latents / "DM_4096v_16f_val").values() if s.num_captions > 1)
    texts = [s.with_caption(i).text for i in range(s.num_captions)]
    args = (s.key, s.shape_latent, s.mu, s.logvar, s.rest, s.faces)
    raw = encode_latent_sample(*args, s.meta, s.text, s.token_idx, texts)
    again = decode_latent_sample({**raw, "__url__": "x.tar"})
    np.testing.assert_array_equal(again.texts, s.texts)
    short_meta = {**s.meta, "captions": s.meta["captions"][:-1]}
    with pytest.raises(LatentShardError, match="K meta captions"):
        encode_latent_sample(*args, short_meta, s.text, s.token_idx, texts)
    bad = [t.copy() for t in texts]
    bad[1][0, 0] = np.nan
    with pytest.raises(LatentShardError, match="finite"):
        encode_latent_sample(*args, s.meta, s.text, s.token_idx, bad)
    lone = {k: v for k, v in raw.items() if k != "text_lengths.npy"}
    with pytest.raises(LatentShardError, match="come together"):
        decode_latent_sample({**lone, "__url__": "x.tar"})
