"""Static mesh input (load + weld) and animated outputs (GLB with materials, npz, OBJ)."""

import numpy as np
import pygltflib
import pytest
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from amm_lightning.io import (MeshInputError, load_static_mesh, static_mesh_from_arrays,
                              write_animated_scene_glb, write_npz, write_obj_frames)
from data_prep.readers.gltf import read_gltf
from data_prep.readers.gltf_container import GltfFile

FPS = 12.0


def _wave(mesh, frames=6, amp=0.05):
    """A smooth test motion of the welded vertices; frame 0 is the input itself."""
    v = mesh.vertices
    t = np.arange(frames)[:, None, None]
    return v[None] + amp * np.sin(t * 0.7 + 3.0 * v[None, :, [1, 2, 0]]) * (t > 0)


def _textured_box(path):
    """A 24-vertex box (split at every corner for UV seams) with a 4x4 texture."""
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    verts = box.vertices[box.faces].reshape(-1, 3)  # 36 corners: no vertex shared
    faces = np.arange(len(verts)).reshape(-1, 3)
    uv = np.stack([np.linspace(0, 1, len(verts)), np.linspace(1, 0, len(verts))], 1)
    image = Image.fromarray((np.arange(48).reshape(4, 4, 3) * 5).astype(np.uint8))
    m = trimesh.Trimesh(verts + np.array([10.0, -3.0, 1.0]), faces, process=False,
                        visual=trimesh.visual.TextureVisuals(uv=uv, image=image))
    m.export(path)
    return verts + np.array([10.0, -3.0, 1.0]), uv


def test_weld_maps_duplicates_and_glb_keeps_texture_uvs(tmp_path):
    src = tmp_path / "box.glb"
    raw, uv = _textured_box(src)
    mesh = load_static_mesh(src)
    assert mesh.is_gltf and len(mesh.raw_to_welded) == 36
    assert mesh.vertices.shape == (8, 3) and mesh.faces.shape == (12, 3)  # welded as data_prep
    np.testing.assert_allclose(mesh.vertices[mesh.raw_to_welded], raw, atol=1e-6)

    frames = _wave(mesh)
    out = write_animated_scene_glb(tmp_path / "anim.glb", mesh, frames, fps=FPS)
    g = pygltflib.GLTF2().load(str(out))
    (gm,) = g.meshes
    (prim,) = gm.primitives
    assert g.accessors[prim.attributes.POSITION].count == 36
    assert len(prim.targets) == len(frames)
    assert all("NORMAL" in t for t in prim.targets)  # morph normals
    (anim,) = g.animations
    times = g.accessors[anim.samplers[0].input]
    assert times.max[0] == pytest.approx(len(frames) / FPS) and times.min[0] == 0
    # material + texture + UVs survive
    mat = g.materials[prim.material]
    assert mat.pbrMetallicRoughness.baseColorTexture is not None
    assert len(g.images) == 1 and len(g.textures) == 1
    gl = GltfFile(out)
    uv_out = gl.accessor(prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(uv_out[:, 1], 1.0 - uv[:, 1], atol=1e-6)  # glTF flips v
    np.testing.assert_allclose(uv_out[:, 0], uv[:, 0], atol=1e-6)
    # every duplicate of a corner moves with its welded vertex
    (played,) = read_gltf(out, fps=FPS)
    np.testing.assert_allclose(played.vertices[:len(frames)], frames[:, mesh.raw_to_welded],
                               atol=1e-5)


def test_player_animation_equals_npz_and_frame0_equals_input(tmp_path, real_data_dir):
    src = real_data_dir / "static" / "alien.glb"  # 18 primitives on 6 nodes
    mesh = load_static_mesh(src)
    assert len(mesh.parts) == 18 and mesh.info["raw_vertices"] == 637
    # merged in world space: the same point set data_prep's reader builds from the file
    (ref,) = read_gltf(src)

    near_ref, _ = cKDTree(ref.vertices[0]).query(mesh.raw_vertices)
    near_ours, _ = cKDTree(mesh.raw_vertices).query(ref.vertices[0])
    assert near_ref.max() < 1e-5 and near_ours.max() < 1e-5

    frames = _wave(mesh, frames=5)
    glb = write_animated_scene_glb(tmp_path / "alien_anim.glb", mesh, frames, fps=FPS)
    npz = write_npz(tmp_path / "alien_anim.npz", frames, mesh.faces, fps=FPS)
    data = np.load(npz)
    assert data["vertices"].shape == (5, len(mesh.vertices), 3)
    np.testing.assert_array_equal(data["faces"], mesh.faces)
    (played,) = read_gltf(glb, fps=FPS)
    assert played.num_frames == 6  # keys 0..T: the closing key holds the last frame
    expected = data["vertices"].astype(np.float64)[:, mesh.raw_to_welded]
    np.testing.assert_allclose(played.vertices[:5], expected, atol=1e-5)
    np.testing.assert_allclose(played.vertices[5], expected[4], atol=1e-5)
    # frame 0 is the input mesh in its own coordinates
    np.testing.assert_allclose(played.vertices[0], mesh.raw_vertices, atol=1e-5)
    g = pygltflib.GLTF2().load(str(glb))
    assert sum(g.accessors[m.primitives[0].attributes.POSITION].count for m in g.meshes) == 637
    assert all(len(m.primitives[0].targets) == 5 for m in g.meshes)
    assert len(g.materials) >= 5  # the five source materials
    anim = g.animations[0]
    assert len(anim.channels) == 18


def test_step_interpolation_holds_each_frame(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=1)
    mesh = static_mesh_from_arrays(sphere.vertices, sphere.faces)
    frames = _wave(mesh, frames=4, amp=0.2)
    out = write_animated_scene_glb(tmp_path / "s.glb", mesh, frames, fps=FPS, interpolation="STEP")
    # halfway between keys a STEP player still shows the earlier frame
    times = (np.arange(4) + 0.5) / FPS
    (played,) = read_gltf(out, times=times)
    np.testing.assert_allclose(played.vertices, frames, atol=1e-5)
    g = pygltflib.GLTF2().load(str(out))
    assert g.animations[0].samplers[0].interpolation == "STEP"
    # no material in the input -> a plain one
    assert g.materials[g.meshes[0].primitives[0].material].name == "plain"


def test_obj_input_and_outputs(tmp_path):
    box = trimesh.creation.box()
    src = tmp_path / "box.obj"
    box.export(src)
    mesh = load_static_mesh(src)
    assert not mesh.is_gltf and mesh.vertices.shape == (8, 3)
    frames = _wave(mesh, frames=3)
    paths = write_obj_frames(tmp_path / "seq.obj", frames, mesh.faces)
    assert [p.name for p in paths] == ["seq_0000.obj", "seq_0001.obj", "seq_0002.obj"]
    back = trimesh.load(paths[2], process=False)
    np.testing.assert_allclose(back.vertices, frames[2], atol=1e-5)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    g = pygltflib.GLTF2().load(str(write_animated_scene_glb(tmp_path / "b.glb", mesh, frames)))
    assert g.materials[0].name == "plain"


def test_bad_inputs_are_one_line_errors(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "points.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    (tmp_path / "junk.glb").write_text("hello world")
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 1 2\n")
    (tmp_path / "mesh.txt").write_text("v 0 0 0\n")
    cases = {"nan.obj": "NaN", "points.ply": "no triangle", "junk.glb": "not a readable mesh",
             "flat.obj": "degenerate", "mesh.txt": "unsupported", "missing.obj": "no such file"}
    for name, needle in cases.items():
        with pytest.raises(MeshInputError) as e:
            load_static_mesh(tmp_path / name)
        msg = str(e.value)
        assert needle in msg and name in msg and "\n" not in msg, msg


def test_unreferenced_vertices_follow_their_nearest_neighbour():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1.01, 0, 0]], float)
    mesh = static_mesh_from_arrays(v, np.array([[0, 1, 2]]))
    assert len(mesh.vertices) == 3 and mesh.raw_to_welded.tolist() == [0, 1, 2, 1]
    frames = mesh.vertices[None] + np.array([[[0, 0, 0], [0, 0, 1], [0, 0, 0]]])
    np.testing.assert_allclose(mesh.raw_frames(frames)[0, 3], [1.01, 0, 1])


def test_real_textured_file_keeps_its_texture(tmp_path, real_data_dir):
    src = real_data_dir / "static" / "dragon.glb"  # textured, root node with a matrix
    mesh = load_static_mesh(src)
    assert mesh.info["raw_vertices"] == 9639 and len(mesh.faces) == 16074
    frames = _wave(mesh, frames=2, amp=0.5)
    out = write_animated_scene_glb(tmp_path / "dragon_anim.glb", mesh, frames, morph_normals=False)
    g, ref = pygltflib.GLTF2().load(str(out)), pygltflib.GLTF2().load(str(src))
    (prim,) = g.meshes[0].primitives
    mat = g.materials[prim.material]
    assert mat.pbrMetallicRoughness.baseColorTexture is not None and len(g.images) >= 1
    uv_in = GltfFile(src).accessor(ref.meshes[0].primitives[0].attributes.TEXCOORD_0)
    uv_out = GltfFile(out).accessor(prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(uv_out, uv_in, atol=1e-6)
    (played,) = read_gltf(out)
    (rest,) = read_gltf(src)  # data_prep applies the root matrix the same way
    np.testing.assert_allclose(played.vertices[0], rest.vertices[0], atol=1e-4)
