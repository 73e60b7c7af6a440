"""Readers other than glTF, and hostile inputs."""

import os
import pickle
import struct

import numpy as np
import pytest

from data_prep.readers import read_any
from data_prep.readers.anime import read_anime, write_anime
from data_prep.readers.dymesh_bin import UnsafePickleError, restricted_loads
from data_prep.types import ReadError


def wobble(t=20, n=30):
    rng = np.random.default_rng(0)
    base = rng.normal(size=(n, 3)).astype(np.float32)
    phase = np.linspace(0, 2 * np.pi, t, dtype=np.float32)
    v = base[None] + 0.3 * np.sin(phase)[:, None, None] * base[None, :, ::-1]
    faces = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
    return v.astype(np.float32), faces


def test_anime_round_trip(tmp_path):
    v, f = wobble()
    write_anime(tmp_path / "a.anime", v, f)
    size = (tmp_path / "a.anime").stat().st_size
    assert size == 12 + 12 * 30 + 12 * len(f) + 12 * 19 * 30
    clip = read_anime(tmp_path / "a.anime")[0]
    np.testing.assert_allclose(clip.vertices, v, atol=1e-6)
    np.testing.assert_array_equal(clip.faces, f)
    assert read_anime(tmp_path / "a.anime", max_frames=5)[0].num_frames == 5


def test_anime_lying_header_is_refused_before_allocation(tmp_path):
    v, f = wobble()
    write_anime(tmp_path / "a.anime", v, f)
    data = bytearray((tmp_path / "a.anime").read_bytes())
    data[0:12] = struct.pack("<iii", 100000, 2_000_000, 10)  # would be ~2.4 TB
    (tmp_path / "liar.anime").write_bytes(bytes(data))
    with pytest.raises(ReadError, match="implies .* bytes, file has"):
        read_anime(tmp_path / "liar.anime")
    (tmp_path / "short.anime").write_bytes(b"\x01\x00")
    with pytest.raises(ReadError, match="truncated"):
        read_anime(tmp_path / "short.anime")
    (tmp_path / "neg.anime").write_bytes(struct.pack("<iii", -1, 5, 5))
    with pytest.raises(ReadError, match="implausible"):
        read_anime(tmp_path / "neg.anime")


def test_npz_reader(tmp_path):
    v, f = wobble()
    np.savez(tmp_path / "m.npz", vertices=v, faces=f, fps=24.0, caption="a wobbling blob")
    clip = read_any(tmp_path / "m.npz")[0]
    assert clip.fps == 24.0 and clip.caption == "a wobbling blob"
    np.testing.assert_array_equal(clip.vertices, v)
    np.savez(tmp_path / "bad.npz", verts=v)
    with pytest.raises(ReadError, match="lacks array 'vertices'"):
        read_any(tmp_path / "bad.npz")
    np.savez(tmp_path / "obj.npz", vertices=np.array([object()]), faces=f)
    with pytest.raises(ReadError):
        read_any(tmp_path / "obj.npz")


def test_obj_and_ply_frame_folders(tmp_path):
    import trimesh

    v, f = wobble(t=4)
    for ext in ("obj", "ply"):
        folder = tmp_path / ext
        folder.mkdir()
        for t in range(4):  # frame_10 must sort after frame_2
            name = f"frame_{[0, 2, 10, 11][t]}.{ext}"
            trimesh.Trimesh(v[t], f, process=False).export(folder / name)
        clip = read_any(folder)[0]
        assert clip.num_frames == 4 and clip.num_vertices == 30
        np.testing.assert_allclose(clip.vertices, v, atol=1e-5)
    # a frame with another topology
    trimesh.Trimesh(v[0][:10], f[:5], process=False).export(tmp_path / "obj" / "frame_99.obj")
    with pytest.raises(ReadError, match="different topology"):
        read_any(tmp_path / "obj")


def test_dymesh_bin_plain_pickle(tmp_path):
    v, f = wobble()
    for proto in (2, 4, 5):
        data = pickle.dumps({"vertices": v, "faces": f.astype(np.int64), "caption": "blob"},
                            protocol=proto)
        (tmp_path / f"p{proto}.bin").write_bytes(data)
        clip = read_any(tmp_path / f"p{proto}.bin")[0]
        np.testing.assert_array_equal(clip.vertices, v)
        assert clip.caption == "blob"
    data = pickle.dumps([{"vertices": v, "faces": f}, {"vertices": v[:5], "faces": f}])
    (tmp_path / "list.bin").write_bytes(data)
    assert [c.num_frames for c in read_any(tmp_path / "list.bin")] == [20, 5]


class Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


class EvilSystem:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


@pytest.mark.parametrize("payload_cls", [Evil, EvilSystem])
def test_malicious_pickle_is_rejected_and_never_executes(tmp_path, payload_cls):
    marker = tmp_path / "pwned"
    data = pickle.dumps({"vertices": np.zeros((2, 3, 3)), "faces": [[0, 1, 2]],
                         "caption": payload_cls(str(marker))})
    (tmp_path / "evil.bin").write_bytes(data)
    with pytest.raises(UnsafePickleError, match="refused, nothing was executed"):
        read_any(tmp_path / "evil.bin")
    assert not marker.exists()


def test_restricted_unpickler_refuses_numpy_helpers_beyond_arrays():
    import numpy.lib.npyio  # noqa: F401

    data = pickle.dumps(np.load)  # a reference to a function
    with pytest.raises(UnsafePickleError):
        restricted_loads(data)
    assert restricted_loads(pickle.dumps({"a": [1, 2.5, "x", (3,)], "b": {1, 2}})) == \
        {"a": [1, 2.5, "x", (3,)], "b": {1, 2}}


def test_truncated_glb(real_data_dir, tmp_path):
    data = (real_data_dir / "CesiumMan.glb").read_bytes()
    (tmp_path / "cut.glb").write_bytes(data[: len(data) // 2])
    with pytest.raises(ReadError, match="truncated GLB"):
        read_any(tmp_path / "cut.glb")
    (tmp_path / "tiny.glb").write_bytes(data[:10])
    with pytest.raises(ReadError, match="truncated GLB"):
        read_any(tmp_path / "tiny.glb")
    (tmp_path / "junk.gltf").write_text("{not json")
    with pytest.raises(ReadError, match="JSON does not parse"):
        read_any(tmp_path / "junk.gltf")


@pytest.mark.parametrize("vertices, faces, problem", [
    (np.zeros((4, 5, 2)), np.array([[0, 1, 2]]), "vertices must be (T, N, 3), got (4, 5, 2)"),
    (np.zeros((4, 5, 3)), np.array([[0.0, 1.0, 2.0]]), "faces must be integer (M, 3)"),
    (np.zeros((4, 5, 3)), np.array([0, 1, 2]), "faces must be integer (M, 3)"),
    (np.array([["a", "b", "c"]] * 3), np.array([[0, 1, 2]]), "vertices are not numeric"),
])
def test_npz_and_dymesh_bin_check_arrays_alike(tmp_path, vertices, faces, problem):
    np.savez(tmp_path / "m.npz", vertices=vertices, faces=faces)
    (tmp_path / "m.bin").write_bytes(pickle.dumps({"vertices": vertices, "faces": faces}))
    for name, prefix in (("m.npz", "npz "), ("m.bin", "record 0: ")):
        with pytest.raises(ReadError) as e:
            read_any(tmp_path / name)
        assert str(e.value).startswith(prefix + problem), str(e.value)


def test_static_mesh_arrays_get_one_frame_and_max_frames_cuts(tmp_path):
    v, f = wobble(t=12)
    np.savez(tmp_path / "static.npz", vertices=v[0], faces=f)
    (clip,) = read_any(tmp_path / "static.npz")
    assert clip.vertices.shape == (1, 30, 3) and clip.vertices.dtype == np.float32
    assert clip.faces.dtype == np.int64
    (tmp_path / "m.bin").write_bytes(pickle.dumps({"vertices": v.astype(np.float64), "faces": f}))
    (clip,) = read_any(tmp_path / "m.bin", max_frames=5)
    assert clip.vertices.shape == (5, 30, 3) and clip.vertices.dtype == np.float32
