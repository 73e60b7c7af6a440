"""The text-use check (amm_lightning/evaluation/text_use.py): exact on a network that cannot
read the text, and it sees a network that does."""

import io
import tarfile
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from amm_lightning.data.latent_shards import META_FIELDS, encode_latent_sample
from amm_lightning.evaluation.text_use import caption_words, format_text_use, text_use, text_use_or_skip
from amm_lightning.models.sgtt import SGTT

D_TEXT, N_TOK = 16, 6


def _write_latents(folder, captions, seed=0):
    g = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    with tarfile.open(folder / "x-latents-000000.tar", "w") as tar:
        for i, cap in enumerate(captions):
            meta = dict(dict.fromkeys(META_FIELDS, 0), caption=cap, num_chunks=1, num_tokens=N_TOK,
                        num_frames=16, num_vertices=8, center=[0.0, 0.0, 0.0], scale=1.0)
            raw = encode_latent_sample(f"s{i:03d}", g.normal(size=(N_TOK, 32)), g.normal(size=(1, N_TOK, 32)),
                                       np.full((1, N_TOK, 32), -4.0), g.normal(size=(8, 3)),
                                       np.array([[0, 1, 2]]), meta, g.normal(size=(3 + i % 3, D_TEXT)))
            for k, v in raw.items():
                if k.startswith("__"):
                    continue
                info = tarfile.TarInfo(f"s{i:03d}.{k}")
                info.size = len(v)
                tar.addfile(info, io.BytesIO(v))
    return folder


class _NullEncoder:
    def null(self, batch):
        return SimpleNamespace(tokens=torch.zeros(batch, 2, D_TEXT), mask=torch.ones(batch, 2, dtype=torch.bool))


def _bundle(net):
    stats = {k: {"mean": [0.0] * 32, "std": [1.0] * 32} for k in ("traj", "vertex")}
    return SimpleNamespace(sgtt=net, latent_stats=stats, text_encoder=lambda device: _NullEncoder())


def test_caption_words_name_every_procedural_caption():
    words = caption_words()
    assert words["a ball jumps up and down"] == "jump" and len(set(words.values())) == 9


def test_a_network_that_cannot_read_text_gives_equal_losses(tmp_path):
    folder = _write_latents(tmp_path / "val", ["a ball jumps up and down", "a ball spins around",
                                               "a cube sways from side to side", "the ring pulses"])
    net = SGTT.from_preset("tiny", text_dim=D_TEXT)  # zero-init: v = 0 whatever the text
    r = text_use(_bundle(net), str(folder), timesteps=(0.5,))
    assert r["samples"] == 3  # "the ring pulses" is no procedural caption: skipped
    m = r["mean"]
    assert m["own"] == m["other_word"] == m["null"] > 0
    assert "the text is not used" in format_text_use(r)


def test_a_network_that_reads_text_gives_different_losses(tmp_path):
    folder = _write_latents(tmp_path / "val", ["a ball jumps up and down", "a ball spins around"] * 2)
    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_dim=D_TEXT, text_pooled=True)
    with torch.no_grad():  # a readout of the pooled text: the text now moves the prediction
        net.final.linear.weight.normal_(0, 0.5)
        for lin in [net.final.mod[-1]] + [b.mod_x[-1] for b in net.blocks]:
            lin.weight.normal_(0, 0.5)
    r = text_use(_bundle(net), str(folder), timesteps=(0.3, 0.9))
    assert set(r["loss"]) == {0.3, 0.9}
    assert abs(r["mean"]["own"] - r["mean"]["other_word"]) > 1e-3
    with pytest.raises(FileNotFoundError, match="no latent shards"):
        text_use(_bundle(net), str(tmp_path / "missing"))
    one_word = _write_latents(tmp_path / "one", ["a ball jumps up and down"] * 3)
    with pytest.raises(ValueError, match="at least 2 motion words"):
        text_use(_bundle(net), str(one_word))
    assert "not measured" in format_text_use(text_use_or_skip(_bundle(net), str(one_word)))
