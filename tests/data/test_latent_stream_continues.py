"""The latent training stream (SGTT) uses MeshStream's endless stream: epochs continue,
overfit batches repeat, an unusable stream raises (data/latent_datamodule.LatentStream)."""

import numpy as np
import pytest

from amm_lightning.data.latent_datamodule import LatentStream
from amm_lightning.data.latent_shards import encode_latent_sample
from amm_lightning.data.pipeline import StreamError, StreamSpec
from mesh_shards import write_raw_shard


def _latent_shard(path, count=12):
    rng = np.random.default_rng(0)
    samples = []
    for i in range(count):
        n, N = 4, 6
        meta = {"caption": f"c{i}", "num_chunks": 1, "num_tokens": n, "num_frames": 16, "num_vertices": N,
                "center": [0.0, 0.0, 0.0], "scale": 1.0}
        samples.append(encode_latent_sample(f"lat{i:03d}", rng.normal(size=(n, 32)), rng.normal(size=(1, n, 32)),
                                            rng.normal(size=(1, n, 32)), rng.uniform(-0.4, 0.4, (N, 3)),
                                            np.array([[0, 1, 2], [3, 4, 5]]), meta))
    write_raw_shard(path, samples)
    return [str(path)]


def _spec(urls, **kw):
    return StreamSpec(urls=urls, frames=16, vertex_buckets=(8, 16), batch_size=2, train=True, num_batches=2,
                      shuffle_buffer=0, **kw)


def test_latent_epochs_continue(tmp_path):
    stream = LatentStream(_spec(_latent_shard(tmp_path / "l.tar")))
    epochs = [[k for b in stream for k in b["keys"]] for _ in range(3)]
    assert all(len(e) == 4 for e in epochs)
    assert len({k for e in epochs for k in e}) == 12  # 3 epochs x 4 = one full pass


def test_latent_overfit_repeats(tmp_path):
    stream = LatentStream(_spec(_latent_shard(tmp_path / "l.tar"), fixed=True))
    epochs = [[k for b in stream for k in b["keys"]] for _ in range(3)]
    assert epochs[0] == epochs[1] == epochs[2]


def test_latent_all_filtered_raises(tmp_path):
    stream = LatentStream(_spec(_latent_shard(tmp_path / "l.tar"), max_vertices=3))
    with pytest.raises(StreamError, match="12 with more than max_vertices=3"):
        next(iter(stream))
