"""STEP and CUBICSPLINE samplers, skins with JOINTS_1, non-indexed geometry and
strips on small hand-built glTF files (no real file has them)."""

import numpy as np
import pygltflib
from scipy.spatial.transform import Rotation

from data_prep.readers.gltf import read_gltf
from data_prep.readers.gltf_scene import sample_sampler

TRIANGLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)


def build(path, times, values, interpolation, target="translation", positions=TRIANGLE,
          indices=(0, 1, 2), mode=4, extra_attrs=None, skin=None, node_extra=None):
    """One mesh node whose `target` is animated by one sampler; saved as GLB."""
    blob = bytearray()
    views, accessors = [], []

    def add(array, comp, typ, target_=None):
        array = np.ascontiguousarray(array)
        while len(blob) % 4:
            blob.append(0)
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=array.nbytes))
        blob.extend(array.tobytes())
        acc = pygltflib.Accessor(bufferView=len(views) - 1, componentType=comp,
                                 count=len(array), type=typ)
        if array.dtype == np.float32 and typ == "SCALAR":
            acc.min, acc.max = [float(array.min())], [float(array.max())]
        accessors.append(acc)
        return len(accessors) - 1

    attrs = {"POSITION": add(np.asarray(positions, np.float32), 5126, "VEC3")}
    for name, (arr, comp, typ) in (extra_attrs or {}).items():
        attrs[name] = add(arr, comp, typ)
    prim = pygltflib.Primitive(attributes=pygltflib.Attributes(**attrs), mode=mode)
    if indices is not None:
        prim.indices = add(np.asarray(indices, np.uint16), 5123, "SCALAR")
    nodes = [pygltflib.Node(mesh=0, **(node_extra or {}))]
    skins = []
    if skin is not None:  # skin = (joint TRS list, inverse bind matrices)
        joint_nodes = []
        for trs in skin[0]:
            nodes.append(pygltflib.Node(**trs))
            joint_nodes.append(len(nodes) - 1)
        ibm = add(np.asarray(skin[1], np.float32).transpose(0, 2, 1).reshape(-1, 16), 5126, "MAT4")
        skins.append(pygltflib.Skin(joints=joint_nodes, inverseBindMatrices=ibm))
        nodes[0].skin = 0
    t_acc = add(np.asarray(times, np.float32), 5126, "SCALAR")
    v = np.asarray(values, np.float32)
    v_acc = add(v.reshape(-1) if target == "weights" else v, 5126,
                "SCALAR" if target == "weights" else ("VEC4" if target == "rotation" else "VEC3"))
    anim_node = 1 if skin is not None and target != "weights" else 0
    g = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0] + list(range(1, len(nodes))))],
        nodes=nodes, meshes=[pygltflib.Mesh(primitives=[prim])], skins=skins,
        accessors=accessors, bufferViews=views,
        buffers=[pygltflib.Buffer(byteLength=len(blob))],
        animations=[pygltflib.Animation(
            channels=[pygltflib.AnimationChannel(sampler=0, target=pygltflib.AnimationChannelTarget(
                node=anim_node, path=target))],
            samplers=[pygltflib.AnimationSampler(input=t_acc, output=v_acc,
                                                 interpolation=interpolation)])])
    g.set_binary_blob(bytes(blob))
    g.save_binary(str(path))
    return path


def test_step_sampler(tmp_path):
    times = [0.0, 1.0, 2.0]
    values = [[0, 0, 0], [5, 0, 0], [9, 0, 0]]
    p = build(tmp_path / "step.glb", times, values, "STEP")
    t = np.array([0.0, 0.5, 0.999, 1.0, 1.5, 2.0, 3.0])
    clip = read_gltf(p, times=t)[0]
    np.testing.assert_allclose(clip.vertices[:, 0, 0], [0, 0, 0, 5, 5, 9, 9], atol=1e-6)
    # default frame times: 0 .. 2 s at 30 fps, inclusive of the end
    assert read_gltf(p)[0].num_frames == 61


def hermite(p0, m0, p1, m1, s, td):
    s2, s3 = s * s, s * s * s
    return ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * td * m0
            + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * td * m1)


def test_cubicspline_translation(tmp_path):
    times = np.array([0.0, 0.5, 2.0])
    # per key: in-tangent, value, out-tangent
    keys = [([0, 0, 0], [0, 0, 0], [4, 1, 0]),
            ([1, -2, 0], [1, 1, 1], [-3, 0, 2]),
            ([0, 0, 5], [2, 0, -1], [0, 0, 0])]
    values = np.array([row for k in keys for row in k], np.float32)
    p = build(tmp_path / "cubic.glb", times, values, "CUBICSPLINE")
    t = np.array([0.0, 0.2, 0.5, 1.1, 1.7, 2.0])
    clip = read_gltf(p, times=t)[0]
    expected = []
    for x in t:
        i = 0 if x < 0.5 else 1
        if x >= 2.0:
            expected.append(keys[2][1])
            continue
        td = times[i + 1] - times[i]
        s = (x - times[i]) / td
        expected.append(hermite(np.array(keys[i][1]), np.array(keys[i][2]),
                                np.array(keys[i + 1][1]), np.array(keys[i + 1][0]), s, td))
    np.testing.assert_allclose(clip.vertices[:, 0], np.array(expected), atol=1e-5)


def test_cubicspline_rotation_is_normalised(tmp_path):
    q0 = Rotation.from_euler("z", 0).as_quat()
    q1 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    zero = np.zeros(4)
    values = np.array([zero, q0, zero, zero, q1, zero])
    p = build(tmp_path / "cubic_rot.glb", [0.0, 1.0], values, "CUBICSPLINE", target="rotation")
    clip = read_gltf(p, times=np.array([0.0, 0.5, 1.0]))[0]
    # zero tangents: s=0.5 -> h00 = h01 = 0.5 -> normalised mean of q0, q1 = 45 degrees
    expected = Rotation.from_euler("z", 45, degrees=True).apply(TRIANGLE)
    np.testing.assert_allclose(clip.vertices[1], expected, atol=1e-5)
    np.testing.assert_allclose(clip.vertices[2], Rotation.from_quat(q1).apply(TRIANGLE), atol=1e-5)


def test_linear_rotation_takes_the_short_way(tmp_path):
    q0 = Rotation.from_euler("z", 10, degrees=True).as_quat()
    q1 = -Rotation.from_euler("z", 50, degrees=True).as_quat()  # same rotation, other sign
    p = build(tmp_path / "slerp.glb", [0.0, 1.0], [q0, q1], "LINEAR", target="rotation")
    clip = read_gltf(p, times=np.array([0.5]))[0]
    expected = Rotation.from_euler("z", 30, degrees=True).apply(TRIANGLE)
    np.testing.assert_allclose(clip.vertices[0], expected, atol=1e-5)


def test_morph_weights_step(tmp_path):
    target = np.array([[0, 0, 1], [0, 0, 2], [0, 0, 3]], np.float32)
    p = build(tmp_path / "morph.glb", [0.0, 1.0], [[0.0], [0.5]], "STEP", target="weights",
              extra_attrs={})
    g = pygltflib.GLTF2().load(str(p))  # add the morph target to the built file
    blob = bytearray(g.binary_blob())
    g.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=target.nbytes))
    blob.extend(target.tobytes())
    g.accessors.append(pygltflib.Accessor(bufferView=len(g.bufferViews) - 1, componentType=5126,
                                          count=3, type="VEC3"))
    g.meshes[0].primitives[0].targets = [{"POSITION": len(g.accessors) - 1}]
    g.buffers[0].byteLength = len(blob)
    g.set_binary_blob(bytes(blob))
    g.save_binary(str(p))
    clip = read_gltf(p, times=np.array([0.0, 0.9, 1.0]))[0]
    np.testing.assert_allclose(clip.vertices[1], TRIANGLE, atol=1e-6)
    np.testing.assert_allclose(clip.vertices[2], TRIANGLE + 0.5 * target, atol=1e-6)


def test_skin_with_two_weight_sets_u8_joints_and_renormalised_weights(tmp_path):
    # two joints; vertex 0 fully on joint 0, vertex 1 split over JOINTS_0 / JOINTS_1
    joints0 = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]], np.uint8)
    weights0 = np.array([[2, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]], np.float32)  # unnormalised
    joints1 = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], np.uint8)
    weights1 = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], np.float32)
    ibm = np.stack([np.eye(4), np.eye(4)])
    ibm[1, :3, 3] = [-1, 0, 0]  # joint 1 sits at x = 1 in bind pose
    p = build(tmp_path / "skin.glb", [0.0, 1.0], [[0, 0, 0], [0, 3, 0]], "LINEAR",
              target="translation", skin=([{}, {"translation": [1, 0, 0]}], ibm),
              extra_attrs={"JOINTS_0": (joints0, 5121, "VEC4"), "WEIGHTS_0": (weights0, 5126, "VEC4"),
                           "JOINTS_1": (joints1, 5121, "VEC4"), "WEIGHTS_1": (weights1, 5126, "VEC4")},
              node_extra={"translation": [100, 100, 100]})  # ignored: skinned mesh node
    clip = read_gltf(p, times=np.array([0.0, 1.0]))[0]
    # t=0: bind pose; joint 0 at the origin, joint 1 at x=1 -> rest positions
    np.testing.assert_allclose(clip.vertices[0], TRIANGLE, atol=1e-6)
    # t=1: node 1 (the first joint) moved up by 3; joint 1 is a separate root node at x=1
    expected = TRIANGLE.copy()
    expected[0] += [0, 3, 0]
    expected[1] += [0, 1.5, 0]  # half on each joint
    np.testing.assert_allclose(clip.vertices[1], expected, atol=1e-6)


def test_non_indexed_and_strip_geometry(tmp_path):
    quad = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32)
    p = build(tmp_path / "strip.glb", [0, 1], [[0, 0, 0], [1, 0, 0]], "LINEAR",
              positions=quad, indices=None, mode=5)
    clip = read_gltf(p)[0]
    np.testing.assert_array_equal(clip.faces, [[0, 1, 2], [1, 3, 2]])
    p = build(tmp_path / "soup.glb", [0, 1], [[0, 0, 0], [1, 0, 0]], "LINEAR",
              positions=np.concatenate([TRIANGLE, TRIANGLE + 2]), indices=None)
    np.testing.assert_array_equal(read_gltf(p)[0].faces, [[0, 1, 2], [3, 4, 5]])


def test_sample_sampler_clamps_outside_range():
    times = np.array([1.0, 2.0])
    values = np.array([[1.0], [3.0]])
    out = sample_sampler(times, values, "LINEAR", np.array([0.0, 1.5, 5.0]), False)
    np.testing.assert_allclose(out[:, 0], [1.0, 2.0, 3.0])
