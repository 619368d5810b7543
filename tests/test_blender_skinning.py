"""Frames of an armature-deformed source read through the pose (blender/skinned.py, issue 14):
equal to Blender's own evaluated mesh, the excluded set-ups read by Blender's evaluation, the
user's scene untouched."""
import os
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
sys.path.insert(0, os.path.dirname(__file__))
import _blender_scene as S  # noqa: E402

from deformation_transfer.blender import geometry, reading, skinned  # noqa: E402

FRAMES = (1, 4, 7, 10)
LENGTH = 4.5


@pytest.fixture
def scene(monkeypatch):
    """The default scene, empty; the pose path taken at any mesh size (the rig is small)."""
    monkeypatch.setattr(geometry, "SKIN_MIN_VERTICES", 0)
    S.reset()
    yield bpy.context.scene
    S.reset()


def rig(parented=True):
    """A tube (local +z) skinned to a three-bone chain plus a non-deforming bone, with unnormalised
    weights of up to four groups a vertex, a group that names no bone and a group of the
    non-deforming bone; bones posed and keyframed (rotation, location, scale) and the armature
    object turned, scaled, moved and animated at object level. ``parented``: the mesh is the
    armature's child ('OBJECT' parent), else it has a transform of its own."""
    V, faces = S.tube(n_around=12, n_along=19, length=LENGTH)
    obj = S.mesh_object("Src", V, faces, location=(0.5, -1, 2), rotation=(0.2, -0.4, 0.9), scale=(1, 1.5, 0.8))
    arm = bpy.data.objects.new("Rig", bpy.data.armatures.new("Rig"))
    bpy.context.scene.collection.objects.link(arm)
    arm.location, arm.rotation_euler, arm.scale = (1, 2, -1), (0.3, 0.1, -0.5), (1.2, 0.9, 1.4)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode='EDIT')
    prev = None
    for i in range(3):
        eb = arm.data.edit_bones.new(f"b{i}")
        eb.head, eb.tail, eb.roll = (0, 0, 1.5 * i), (0.1 * i, 0, 1.5 * (i + 1)), 0.3 * i
        if prev is not None:
            eb.parent = prev
        prev = eb
    ctrl = arm.data.edit_bones.new("ctrl")
    ctrl.head, ctrl.tail = (1, 0, 0), (1, 0, 1)
    bpy.ops.object.mode_set(mode='OBJECT')
    arm.data.bones["ctrl"].use_deform = False
    z = V[:, 2]
    for i in range(3):
        g = obj.vertex_groups.new(name=f"b{i}")
        w = np.clip(1.2 - np.abs(z - 1.5 * i - 0.75) / 1.5, 0, 1) * (0.6 + 0.2 * i)
        for j in np.flatnonzero(w > 0):
            g.add([int(j)], float(w[j]), 'REPLACE')
    for name, w in (("free", 0.9), ("ctrl", 0.5)):  # a group of no bone, a non-deforming bone's
        g = obj.vertex_groups.new(name=name)
        g.add([int(j) for j in range(0, len(V), 3)], w, 'REPLACE')
    mod = obj.modifiers.new("Armature", 'ARMATURE')
    mod.object = arm
    if parented:
        obj.parent = arm
        obj.matrix_parent_inverse = arm.matrix_world.inverted()
    for f, a in ((1, 0.0), (10, 1.0)):
        pb = arm.pose.bones["b1"]
        pb.rotation_quaternion = (np.cos(0.4 * a), np.sin(0.4 * a), 0.2 * a, 0)
        pb.keyframe_insert("rotation_quaternion", frame=f)
        pb = arm.pose.bones["b2"]
        pb.location, pb.scale = (0.3 * a, 0, 0.2 * a), (1 + 0.3 * a, 1, 1 - 0.2 * a)
        pb.keyframe_insert("location", frame=f)
        pb.keyframe_insert("scale", frame=f)
        pb = arm.pose.bones["b0"]
        pb.rotation_mode = 'XYZ'
        pb.rotation_euler = (0, 0.5 * a, 0.2 * a)
        pb.keyframe_insert("rotation_euler", frame=f)
        arm.location = (1 + a, 2, -1 + 0.5 * a)
        arm.rotation_euler = (0.3, 0.1 + 0.6 * a, -0.5)
        arm.keyframe_insert("location", frame=f)
        arm.keyframe_insert("rotation_euler", frame=f)
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = 1, 10
    bpy.context.view_layer.update()
    return obj, arm


def blender_frames(obj, frames):
    """Blender's evaluated world-space vertices at ``frames`` (the user's scene; independent of
    blender/geometry), then the scene back at frame 1."""
    got = [S.evaluated_world(obj, f) for f in frames]
    bpy.context.scene.frame_set(1)
    return got


def read_with_reader(scene, obj, frames, shift=None):
    """``(path, note, frames read)`` through one ``geometry.frame_reader``."""
    n = len(obj.data.vertices)
    with geometry.frame_reader(scene, bpy.context.view_layer, obj) as reader:
        got = [reader.read(f, np.empty((n, 3)), shift).copy() for f in frames]
        return reader.path, reader.note, got


def _tol(V):
    return 2e-6 * np.linalg.norm(np.ptp(V, axis=0))  # float32 round-off of Blender's own result


def _user_state(scene):
    return (scene.frame_current, sorted(o.name for o in scene.objects), sorted(s.name for s in bpy.data.scenes),
            sorted(o.name for o in bpy.data.objects), len(bpy.data.node_groups),
            sorted(m.name for m in bpy.data.meshes),
            {m.name: sorted(a.name for a in m.attributes) for m in bpy.data.meshes},
            {o.name: [g.name for g in o.vertex_groups] for o in scene.objects if o.type == 'MESH'},
            {o.name: np.array(o.matrix_world).round(9).tolist() for o in scene.objects})


@pytest.mark.parametrize("parented", [True, False])
def test_skinning_path_equals_blenders_armature(scene, parented):
    """Parented to the armature or not, the frames read through the pose are Blender's evaluated
    mesh to float32 round-off at several frames (an origin shift too); the reader scene holds only
    the armature; the user's scene, its frame and its data are as before, no temporary left."""
    obj, arm = rig(parented)
    assert skinned.skinning_armature(obj) == arm
    want = blender_frames(obj, FRAMES)
    scene.frame_set(3)
    before = _user_state(scene)
    n = len(obj.data.vertices)
    with geometry.frame_reader(scene, bpy.context.view_layer, obj) as reader:
        assert reader.path == "skinning"
        assert [o.name for o in reader._tmp.collection.objects] == ["Rig"]  # the mesh is not evaluated
        for f, w in zip(FRAMES, want):
            np.testing.assert_allclose(reader.read(f, np.empty((n, 3))), w, rtol=0, atol=_tol(w))
        shift = np.array([0.5, -2.0, 3.0])
        np.testing.assert_allclose(reader.read(FRAMES[-1], np.empty((n, 3)), shift), want[-1] - shift,
                                   rtol=0, atol=_tol(want[-1]))
        assert reader.path == "skinning"
    assert _user_state(scene) == before
    assert np.abs(want[-1] - want[0]).max() > 0.5  # (it really moves)
    # read_frames (a reader of its own: skinning from SKIN_MIN_FRAMES frames on) gives the same
    frames = list(range(1, 11))
    assert len(frames) >= geometry.SKIN_MIN_FRAMES
    got = geometry.read_frames(scene, obj, frames)
    for f, w in zip(FRAMES, want):
        np.testing.assert_allclose(got[f - 1], w, rtol=0, atol=_tol(w))
    assert _user_state(scene) == before


def test_pose_matrices_and_weights_are_read_as_blender_has_them(scene):
    """The weights read in bulk are the vertex groups' (every group, the non-zero weights), and
    the temporary object, node group and scene of that read are gone."""
    obj, _arm = rig()
    before = _user_state(scene)
    groups = [g.name for g in obj.vertex_groups]
    v, g, w = skinned.vertex_group_weights(scene, obj, groups)
    assert _user_state(scene) == before  # (no attribute stored on the user's mesh)
    dense = np.zeros((len(obj.data.vertices), len(groups)))
    dense[v, g] = w
    want = np.zeros_like(dense)
    for vert in obj.data.vertices:
        for e in vert.groups:
            want[vert.index, e.group] = e.weight
    np.testing.assert_array_equal(dense, want)
    assert skinned.WEIGHTS_NAME not in bpy.data.objects and skinned.WEIGHTS_NAME not in bpy.data.node_groups
    assert [s.name for s in bpy.data.scenes] == [scene.name]


def _shape_keys(obj, arm):
    V = np.array([v.co[:] for v in obj.data.vertices])
    S.animated_shape_key(obj, "Puff", V * [1.2, 1.2, 1], keys=((1, 0.0), (10, 1.0)))


def _preserve_volume(obj, arm):
    obj.modifiers[0].use_deform_preserve_volume = True


def _envelopes(obj, arm):
    obj.modifiers[0].use_bone_envelopes = True


def _second_modifier(obj, arm):
    obj.modifiers.new("Displace", 'DISPLACE').strength = 0.2


def _bbones(obj, arm):
    arm.data.bones["b1"].bbone_segments = 4


def _mask(obj, arm):
    obj.modifiers[0].vertex_group = "b0"


def _constraint(obj, arm):
    c = obj.constraints.new('LIMIT_LOCATION')
    c.use_max_x, c.max_x = True, 0.5


def _mesh_animated(obj, arm):
    obj.keyframe_insert("location", frame=1)
    obj.location = (0, 0, 1)
    obj.keyframe_insert("location", frame=10)


def _bone_parent(obj, arm):
    obj.parent_type = 'BONE'
    obj.parent_bone = "b1"


def _envelope_multiply(obj, arm):
    arm.data.bones["b2"].use_envelope_multiply = True


def _bbones_keyed_later(obj, arm):
    """Plain skinning on the first frame, B-bones from frame 7 on (the armature's data animated):
    the first frame's check alone would not see it."""
    bone = arm.data.bones["b1"]
    bone.bbone_segments = 1
    bone.keyframe_insert("bbone_segments", frame=1)
    bone.bbone_segments = 6
    bone.keyframe_insert("bbone_segments", frame=7)
    pb = arm.pose.bones["b1"]
    pb.bbone_curveinx, pb.bbone_curveoutx = 0.8, -0.8


def _deform_flag_keyed_later(obj, arm):
    bone = arm.data.bones["b2"]
    bone.keyframe_insert("use_deform", frame=1)
    bone.use_deform = False
    bone.keyframe_insert("use_deform", frame=7)


def _mesh_data_animated(obj, arm):
    obj.data["dt_test"] = 0.0
    obj.data.keyframe_insert('["dt_test"]', frame=1)


EXCLUDED = [_shape_keys, _preserve_volume, _envelopes, _second_modifier, _bbones, _mask, _constraint,
            _mesh_animated, _bone_parent, _envelope_multiply, _bbones_keyed_later,
            _deform_flag_keyed_later, _mesh_data_animated]


@pytest.mark.parametrize("change", EXCLUDED, ids=[f.__name__.strip("_") for f in EXCLUDED])
def test_excluded_setups_take_the_full_path_and_read_blenders_result(scene, change):
    obj, arm = rig()
    change(obj, arm)
    bpy.context.view_layer.update()
    assert skinned.skinning_armature(obj) is None
    want = blender_frames(obj, FRAMES)
    before = _user_state(scene)
    path, _note, got = read_with_reader(scene, obj, FRAMES)
    assert path == "evaluation"
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    assert _user_state(scene) == before


def test_a_failed_check_falls_back_to_blender_for_the_whole_job(scene, monkeypatch):
    """A skinning result that differs from Blender's on the first frame: the reader reads
    Blender's evaluation from then on (that frame included), nothing raised, nothing left."""
    from deformation_transfer.solver import skinning
    obj, _arm = rig()
    want = blender_frames(obj, FRAMES)
    before = _user_state(scene)
    real = skinning.skin

    def off(rest, weights, B, out, rest_matrix=None):
        real(rest, weights, B, out, rest_matrix)
        out[5] += 1e-3
        return out
    monkeypatch.setattr(skinning, "skin", off)
    path, note, got = read_with_reader(scene, obj, FRAMES)
    assert path == "evaluation" and "differed" in note
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    assert _user_state(scene) == before


def test_an_armature_the_reader_does_not_evaluate_falls_back(scene):
    """An armature disabled in viewports is not evaluated in a reader scene of its own (only as
    the mesh's dependency): the reader reads Blender's evaluation instead, no error."""
    obj, arm = rig()
    arm.hide_viewport = True
    bpy.context.view_layer.update()
    want = blender_frames(obj, FRAMES)
    before = _user_state(scene)
    path, note, got = read_with_reader(scene, obj, FRAMES)
    assert path == "evaluation" and "not evaluated" in note
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    assert _user_state(scene) == before


def test_small_meshes_and_few_frames_take_blenders_path(scene, monkeypatch):
    """Below SKIN_MIN_VERTICES vertices, or for a read of fewer than SKIN_MIN_FRAMES frames, the
    reader is Blender's full evaluation (cheaper there: the skinning's one-offs)."""
    obj, _arm = rig()
    with geometry.frame_reader(scene, bpy.context.view_layer, obj, frames=geometry.SKIN_MIN_FRAMES - 1) as r:
        assert r.path == "evaluation"
    monkeypatch.setattr(geometry, "SKIN_MIN_VERTICES", len(obj.data.vertices) + 1)
    with geometry.frame_reader(scene, bpy.context.view_layer, obj) as r:
        assert r.path == "evaluation"
    monkeypatch.setattr(geometry, "SKIN_MIN_VERTICES", len(obj.data.vertices))
    with geometry.frame_reader(scene, bpy.context.view_layer, obj) as r:
        assert r.path == "skinning"


def test_reader_scenes_go_on_error_and_on_close(scene):
    """A generator closed after its first frame and an error inside the reader leave no
    temporary scene, object or node group, and the user's frame unchanged."""
    obj, _arm = rig()
    scene.frame_set(2)
    before = _user_state(scene)
    gen = geometry.iter_frames(scene, bpy.context.view_layer, obj, list(range(1, 11)))
    next(gen)
    assert reading.READER_SCENE in bpy.data.scenes
    gen.close()
    assert _user_state(scene) == before
    with pytest.raises(RuntimeError, match="boom"):
        with geometry.frame_reader(scene, bpy.context.view_layer, obj) as reader:
            reader.read(1, np.empty((len(obj.data.vertices), 3)))
            raise RuntimeError("boom")
    assert _user_state(scene) == before


@pytest.mark.usefixtures("registered")  # the add-on (conftest)
def test_transfer_job_reads_the_source_through_the_pose(scene, monkeypatch):
    """A shape-key transfer of the rig's 10 frames (identity correspondence) reads its source
    through the pose and writes the keys a full-evaluation read gives."""
    from deformation_transfer.blender import jobs, pipeline
    obj, _arm = rig()
    V, faces = S.tube(n_around=12, n_along=19, length=LENGTH)
    tgt = S.mesh_object("Tgt", V, faces, location=(-3, 0, 1), rotation=(0, 0, 0.7), scale=(2, 2, 2))
    s = scene.deformation_transfer
    s.source, s.target, s.output = obj, tgt, 'SHAPE_KEYS'
    s.use_scene_range, s.frame_start, s.frame_end = False, 1, 10
    jobs.run_sync(pipeline.identity_job(scene))
    paths = []
    real = skinned.skinned_reader

    def spy(*a, **k):
        r = real(*a, **k)
        paths.append(None if r is None else r.path)
        return r
    monkeypatch.setattr(skinned, "skinned_reader", spy)
    fast = pipeline.local_frames(jobs.run_sync(pipeline.transfer_job(scene)), tgt)
    assert paths == ["skinning"]
    monkeypatch.setattr(skinned, "skinned_reader", lambda *a, **k: None)
    full = pipeline.local_frames(jobs.run_sync(pipeline.transfer_job(scene)), tgt)
    np.testing.assert_allclose(fast, full, rtol=0, atol=1e-4)
