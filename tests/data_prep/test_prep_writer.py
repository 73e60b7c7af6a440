"""Shard tars: the same bytes as webdataset's writer, readable by webdataset."""

import numpy as np
import webdataset as wds

from data_prep import schema
from data_prep.writer import ShardTar


def samples():
    rng = np.random.default_rng(0)
    for i in range(3):
        key = f"{'long-source-name-' * 8}{i}__s00000_16f"  # > 100 characters: PAX headers
        yield {"__key__": key, schema.VERTICES_KEY: schema.npy_bytes(rng.normal(size=(16, 5, 3))),
               schema.FACES_KEY: schema.npy_bytes(np.array([[0, 1, 2]], np.int32)),
               schema.META_KEY: b'{"a": 1}'}


def test_shard_tar_matches_webdataset_tarwriter(tmp_path):
    ours, theirs = tmp_path / "ours.tar", tmp_path / "theirs.tar"
    tar = ShardTar(ours)
    for s in samples():
        tar.write(s)
    tar.close()
    ref = wds.TarWriter(str(theirs), mtime=0, user="amm", group="amm", mode=0o444)
    for s in samples():
        ref.write(s)
    ref.close()
    assert ours.read_bytes() == theirs.read_bytes()
    back = list(wds.WebDataset(str(ours), shardshuffle=False))
    assert [b["__key__"] for b in back] == [s["__key__"] for s in samples()]
    assert all(b[schema.META_KEY] == b'{"a": 1}' for b in back)
