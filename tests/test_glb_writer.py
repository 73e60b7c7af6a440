"""Animated GLB writer: round trip through the project's glTF reader, trimesh, spec rules."""

import json
import struct

import numpy as np
import pytest
import trimesh

from amm_lightning.io import build_glb, write_animated_glb
from data_prep.readers import read_any
from data_prep.synthetic import make_clip

COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}


def parse_glb(data: bytes) -> tuple[dict, bytes]:
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    js_len, js_type = struct.unpack_from("<II", data, 12)
    assert js_type == 0x4E4F534A and js_len % 4 == 0
    doc = json.loads(data[20:20 + js_len])
    bin_len, bin_type = struct.unpack_from("<II", data, 20 + js_len)
    assert bin_type == 0x004E4942 and bin_len % 4 == 0
    assert 28 + js_len + bin_len == len(data)
    return doc, data[28 + js_len:]


def check_spec_rules(doc: dict, bin_chunk: bytes, frames: int, vertices: int, faces: int):
    assert doc["asset"]["version"] == "2.0"
    assert doc["buffers"] == [{"byteLength": len(bin_chunk)}]
    for view in doc["bufferViews"]:
        assert view["byteOffset"] % 4 == 0
        assert view["byteOffset"] + view["byteLength"] <= len(bin_chunk)
    for acc in doc["accessors"]:
        view = doc["bufferViews"][acc["bufferView"]]
        size = acc["count"] * COMPONENTS[acc["type"]] * COMPONENT_BYTES[acc["componentType"]]
        assert acc.get("byteOffset", 0) + size <= view["byteLength"]
        assert (acc.get("byteOffset", 0) + view["byteOffset"]) % COMPONENT_BYTES[acc["componentType"]] == 0
    prim = doc["meshes"][0]["primitives"][0]
    acc = doc["accessors"]
    pos = acc[prim["attributes"]["POSITION"]]
    assert pos["count"] == vertices and pos["type"] == "VEC3" and "min" in pos and "max" in pos
    assert acc[prim["indices"]]["count"] == 3 * faces
    assert acc[prim["indices"]]["max"][0] < vertices
    targets = prim.get("targets", [])
    assert len(targets) == frames - 1 == len(doc["meshes"][0].get("weights", []))
    for t in targets:
        tp = acc[t["POSITION"]]
        assert tp["count"] == vertices and "min" in tp and "max" in tp  # required for targets
    if frames > 1:
        (anim,) = doc["animations"]
        (sampler,) = anim["samplers"]
        assert sampler["interpolation"] == "LINEAR"
        assert acc[sampler["input"]]["count"] == frames and "min" in acc[sampler["input"]]
        assert acc[sampler["output"]]["count"] == frames * (frames - 1)
        assert anim["channels"][0]["target"] == {"node": 0, "path": "weights"}


def _real_like_clip():
    clip = make_clip(0, 3)  # procedural, a few hundred vertices
    return clip.vertices[:24], clip.faces


def test_round_trip_through_the_project_reader(tmp_path):
    v, f = _real_like_clip()
    # shard coordinates: unit cube around the origin
    v = (v - v[0].mean(0)) / (2 * np.abs(v - v[0].mean(0)).max())
    path = write_animated_glb(tmp_path / "a.glb", v, f, fps=24.0, name="walk")
    (mesh,) = read_any(path, fps=24.0)
    assert mesh.vertices.shape == v.shape
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-5)
    np.testing.assert_array_equal(mesh.faces, f)
    assert mesh.clip == "walk"
    doc, bin_chunk = parse_glb(path.read_bytes())
    check_spec_rules(doc, bin_chunk, len(v), v.shape[1], len(f))
    normals = doc["meshes"][0]["primitives"][0]["attributes"]["NORMAL"]
    assert doc["accessors"][normals]["count"] == v.shape[1]


def test_trimesh_loads_the_file(tmp_path):
    v, f = _real_like_clip()
    path = write_animated_glb(tmp_path / "a.glb", v, f)
    scene = trimesh.load(path, force="scene")
    (geom,) = scene.geometry.values()
    assert len(geom.faces) == len(f)
    np.testing.assert_allclose(np.sort(geom.vertices, axis=0), np.sort(v[0], axis=0), atol=1e-5)


def test_original_coordinates_from_center_and_scale(tmp_path):
    v, f = _real_like_clip()
    center, scale = np.array([3.0, -20.0, 0.5]), 7.5
    unit = (v - center) / scale
    path = write_animated_glb(tmp_path / "orig.glb", unit, f, center=center, scale=scale)
    (mesh,) = read_any(path)
    np.testing.assert_allclose(mesh.vertices, v, atol=1e-5 * max(1.0, np.abs(v).max()))


def test_padding_rows_morph_normals_and_short_clips(tmp_path):
    v, f = _real_like_clip()
    padded = np.concatenate([f, -np.ones((5, 3), np.int64)])
    plain = build_glb(v, padded, normals=False)
    doc, _ = parse_glb(plain)
    prim = doc["meshes"][0]["primitives"][0]
    assert "NORMAL" not in prim["attributes"]
    assert doc["accessors"][prim["indices"]]["count"] == 3 * len(f)
    with_normals = build_glb(v, f, morph_normals=True)
    doc, _ = parse_glb(with_normals)
    assert all("NORMAL" in t for t in doc["meshes"][0]["primitives"][0]["targets"])
    assert len(with_normals) > len(plain)
    # float32 everywhere: size is about (T * N * 3 + ...) * 4 bytes
    assert len(plain) < 1.2 * 4 * (v.size + f.size + len(v) ** 2) + 4096
    # one frame: a static mesh, no animation
    path = write_animated_glb(tmp_path / "still.glb", v[:1], f)
    doc, bin_chunk = parse_glb(path.read_bytes())
    assert "animations" not in doc
    check_spec_rules(doc, bin_chunk, 1, v.shape[1], len(f))
    (mesh,) = read_any(path)
    np.testing.assert_allclose(mesh.vertices, v[:1], atol=1e-5)
    with pytest.raises(ValueError, match="out of range"):
        build_glb(v, np.array([[0, 1, v.shape[1]]]))
    with pytest.raises(ValueError, match=r"\(T, N, 3\)"):
        build_glb(v[..., :2], f)
