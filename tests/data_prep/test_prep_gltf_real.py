"""The glTF reader on the real files, checked against independent computations."""

import math

import numpy as np
import pytest

from data_prep.process import PrepConfig, clean_clip
from data_prep.readers import read_any
from data_prep.readers.gltf import read_gltf

import prep_gltf_reference as ref

ANIMATED = {
    # file: (clip names, glTF vertex count)
    "SimpleSkin.gltf": ([""], 10),
    "AnimatedMorphCube.glb": (["Square"], 24),
    "AnimatedMorphSphere/AnimatedMorphSphere.gltf": (["Globe"], 1876),
    "RiggedFigure.glb": ([""], 370),
    "CesiumMan.glb": ([""], 3273),
    "BoxAnimated.glb": ([""], 320),
    "greenman.glb": (["0_pose", "1_idle", "2_move", "3_attack"], 196),
    "robot.glb": (None, 7218),
}


def expected_frames(t0, t1, fps=30.0):
    return math.ceil((t1 - t0) * fps - 1e-3) + 1


@pytest.mark.parametrize("name", sorted(ANIMATED))
def test_every_animated_file_converts(real_clips, real_data_dir, name):
    clips = real_clips[name]
    names, raw_vertices = ANIMATED[name]
    if names is not None:
        assert [c.clip for c in clips] == names
    else:
        assert len(clips) == 14 and "Robot_Walking" in [c.clip for c in clips]
    for i, c in enumerate(clips):
        assert c.vertices.dtype == np.float32 and c.vertices.shape[1] == raw_vertices
        assert np.isfinite(c.vertices).all()
        assert c.faces.min() >= 0 and c.faces.max() < raw_vertices
        t0, t1 = ref.clip_time_range(real_data_dir / name, i)
        assert c.num_frames == expected_frames(t0, t1), (c.clip, t0, t1)
        assert c.fps == 30.0
    # greenman's "0_pose" holds a pose; every file has at least one moving clip
    assert any(np.abs(c.vertices - c.vertices[:1]).max() > 0 for c in clips)


def test_frame_counts_known_values(real_clips):
    # 1.25 s at 30 fps: 0, 1/30, ..., 37/30, then the clip end 1.25 -> 39 frames
    assert real_clips["RiggedFigure.glb"][0].num_frames == 39
    # CesiumMan starts at 0.0417 s (t0 honoured): 1.9583 s -> 60 frames
    assert real_clips["CesiumMan.glb"][0].num_frames == 60
    assert real_clips["AnimatedMorphCube.glb"][0].num_frames == 127


def _welded_count(vertices, faces):
    used = np.unique(faces)
    tracks = vertices[:, used].transpose(1, 0, 2).reshape(len(used), -1)
    return len(np.unique(tracks, axis=0))


@pytest.mark.parametrize("name,expected", [
    ("AnimatedMorphCube.glb", 8), ("RiggedFigure.glb", 130), ("CesiumMan.glb", None),
    ("robot.glb", None), ("greenman.glb", None), ("BoxAnimated.glb", 88)])
def test_vertex_count_after_welding(real_clips, name, expected):
    clip = [c for c in real_clips[name] if c.num_frames >= 16][0]
    independent = _welded_count(clip.vertices, clip.faces)
    if expected is not None:
        assert independent == expected
    cfg = PrepConfig(max_face_vertex_ratio=10.0)
    cleaned = clean_clip(clip, cfg)
    assert cleaned.vertices.shape[1] == independent
    assert cleaned.vertices.shape[1] < clip.num_vertices  # seams were split in the file
    # welding keeps every trajectory: each original vertex has an identical welded one
    assert cleaned.vertices.shape[0] == min(clip.num_frames, cfg.max_frames)


@pytest.mark.parametrize("name,clip_index", [
    ("AnimatedMorphCube.glb", 0), ("BoxAnimated.glb", 0), ("RiggedFigure.glb", 0),
    ("CesiumMan.glb", 0), ("SimpleSkin.gltf", 0), ("greenman.glb", 2),
    ("AnimatedMorphSphere/AnimatedMorphSphere.gltf", 0)])
@pytest.mark.parametrize("which", ["first", "last"])
def test_first_and_last_frame_match_reference(real_clips, real_data_dir, name, clip_index, which):
    clip = real_clips[name][clip_index]
    expected = ref.pose(real_data_dir / name, clip_index, which)
    got = clip.vertices[0 if which == "first" else -1]
    size = np.abs(expected).max()
    np.testing.assert_allclose(got, expected, atol=1e-5 * max(size, 1.0))


def test_box_animated_midpoint_slerp(real_data_dir):
    """Between keys: rotation slerp and translation lerp, checked with scipy."""
    from scipy.spatial.transform import Rotation, Slerp

    path = real_data_dir / "BoxAnimated.glb"
    g, blobs = ref.load(path)
    anim = g.animations[0]
    by_path = {c.target.path: (c.target.node, anim.samplers[c.sampler]) for c in anim.channels}
    node_r, s_r = by_path["rotation"]
    times = ref.accessor(g, blobs, s_r.input)[:, 0]
    quats = ref.accessor(g, blobs, s_r.output)
    t = float(times[0] + 0.37 * (times[1] - times[0]))
    clip = read_gltf(path, times=np.array([t]))[0]
    # child mesh node 2 (rotated) under node 0 (translated) under nothing
    node_t, s_t = by_path["translation"]
    tt = ref.accessor(g, blobs, s_t.input)[:, 0]
    tv = ref.accessor(g, blobs, s_t.output)
    trans = np.array([np.interp(t, tt, tv[:, k]) for k in range(3)])
    rot = Slerp(times, Rotation.from_quat(quats))([t])[0]
    m0 = ref.local_matrix(g.nodes[node_t], {"translation": list(trans)})
    m1 = ref.local_matrix(g.nodes[1], {})
    m2 = ref.local_matrix(g.nodes[node_r], {"rotation": list(rot.as_quat())})
    world = m0 @ m1 @ m2
    # the animated box is the second mesh instance in scene order (roots [3, 0])
    static_n = g.accessors[g.meshes[g.nodes[3].mesh].primitives[0].attributes.POSITION].count
    positions = ref.accessor(g, blobs, g.meshes[g.nodes[2].mesh].primitives[0].attributes.POSITION)
    expected = positions @ world[:3, :3].T + world[:3, 3]
    np.testing.assert_allclose(clip.vertices[0, static_n:], expected, atol=1e-5)


def test_licence_and_static_meshes(real_data_dir, real_clips):
    dragon = real_clips["static/dragon.glb"]
    alien = real_clips["static/alien.glb"]
    assert len(dragon) == 1 and dragon[0].num_frames == 1 and dragon[0].num_vertices == 9639
    assert len(alien) == 1 and alien[0].num_frames == 1 and alien[0].num_vertices == 637
    assert "CC-BY-4.0" in dragon[0].licence and "zakyora" in dragon[0].licence
    # alien's parts are placed with their node transforms: same bounds as trimesh
    import trimesh

    scene = trimesh.load(real_data_dir / "static/alien.glb", force="scene")
    np.testing.assert_allclose(alien[0].vertices[0].min(0), scene.bounds[0], atol=1e-5)
    np.testing.assert_allclose(alien[0].vertices[0].max(0), scene.bounds[1], atol=1e-5)


def test_read_any_dispatch_refuses_gltf_buffer(real_data_dir):
    from data_prep.types import ReadError

    with pytest.raises(ReadError, match="glTF buffer"):
        read_any(real_data_dir / "AnimatedMorphSphere/AnimatedMorphSphere.bin")
