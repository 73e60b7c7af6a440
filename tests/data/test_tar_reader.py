"""The direct tar reader and the fast npy parser against the standard library / numpy."""

import gzip
import io
import tarfile
import warnings

import numpy as np
import pytest

from amm_lightning.data.pipeline import BadSampleWarning, SkipCounter, _opened, _tar_members
from amm_lightning.data.tar_reader import TarFormatError, iter_regular_members
from data_prep.schema import npy_bytes, npy_load


def _write_tar(path, members, fmt=tarfile.PAX_FORMAT):
    with tarfile.open(path, "w", format=fmt) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        d = tarfile.TarInfo("somedir")
        d.type = tarfile.DIRTYPE
        tar.addfile(d)


MEMBERS = [("a/short.npy", b"x" * 700), ("b" * 150 + "/long-name.meta.json", b'{"k": 1}'),
           ("zero.bin", b""), ("exact.bin", b"y" * 1024), ("ünïcode.txt", "é".encode())]


@pytest.mark.parametrize("fmt", [tarfile.PAX_FORMAT, tarfile.GNU_FORMAT, tarfile.USTAR_FORMAT])
def test_members_match_tarfile(tmp_path, fmt):
    members = MEMBERS if fmt != tarfile.USTAR_FORMAT else [m for m in MEMBERS if len(m[0]) < 100]
    path = tmp_path / "s.tar"
    _write_tar(path, members, fmt)
    with open(path, "rb") as f:
        got = list(iter_regular_members(f))
    with tarfile.open(path) as tar:
        ref = [(i.name, tar.extractfile(i).read()) for i in tar if i.isreg()]
    assert got == ref == members


def test_truncated_and_corrupt_tars_raise(tmp_path):
    path = tmp_path / "s.tar"
    _write_tar(path, MEMBERS)
    blob = path.read_bytes()
    cut_mid_member = blob[:512 + 300]  # header of the first member + part of its data
    cut_at_boundary = blob[:512 * 3]  # pax header + header + data of the first member
    bad_checksum = bytearray(blob)
    bad_checksum[3] ^= 0xFF  # a byte of the first header's name
    for data, what in [(cut_mid_member, "truncated"), (cut_at_boundary, "end-of-archive"),
                       (bytes(bad_checksum), "checksum")]:
        with pytest.raises(TarFormatError, match=what):
            list(iter_regular_members(io.BytesIO(data)))


def test_gzip_shard_with_tar_name_falls_back_to_tarfile(tmp_path):
    plain = tmp_path / "p.tar"
    _write_tar(plain, MEMBERS)
    gz = tmp_path / "s-000000.tar"  # compressed, but named .tar
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    counter = SkipCounter()
    with warnings.catch_warnings():
        warnings.simplefilter("error", BadSampleWarning)
        items = list(_tar_members(_opened([str(gz)], counter), counter))
    assert [i["fname"] for i in items if i] == [n for n, _ in MEMBERS]
    assert counter.total == 0


@pytest.mark.parametrize("a", [np.random.default_rng(0).random((16, 50, 3), dtype=np.float32),
                               np.arange(12, dtype=np.int32).reshape(4, 3), np.zeros((0, 3), np.int32),
                               np.arange(5, dtype=np.int64), np.ones((2, 3), np.float16)])
def test_fast_npy_matches_numpy(a):
    b = npy_bytes(a)
    got, ref = npy_load(b), np.lib.format.read_array(io.BytesIO(b), allow_pickle=False)
    assert got.dtype == ref.dtype and got.shape == ref.shape and np.array_equal(got, ref)


def test_npy_wrong_size_fortran_and_object_arrays():
    with pytest.raises(ValueError, match="payload"):
        npy_load(npy_bytes(np.zeros((4, 3), np.float32))[:-4])
    buf = io.BytesIO()
    f = np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3))
    np.lib.format.write_array(buf, f)
    assert np.array_equal(npy_load(buf.getvalue()), f)  # numpy's reader handles the rest
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError):
        npy_load(buf.getvalue())  # never unpickled
