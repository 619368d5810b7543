"""Animation editing in Blender (through bpy): editable copy, propagation by the operator onto a
new object, the original untouched, errors, cancel, undo flags, and transfer with an edit."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import _blender_scene as S  # noqa: E402
from _panel_draw import draw_panel  # noqa: E402

import deformation_transfer  # noqa: E402
from deformation_transfer.blender import editing as bed, jobs, shapekeys  # noqa: E402
from deformation_transfer.editing import EditPropagator, transfer_with_edit  # noqa: E402


pytestmark = pytest.mark.usefixtures("registered")  # the add-on, for the whole module (conftest)


def _world_rest(obj):
    M = np.array(obj.matrix_world)
    return np.array([v.co[:] for v in obj.data.vertices]) @ M[:3, :3].T + M[:3, 3]


def _tris(obj):
    obj.data.calc_loop_triangles()
    return np.array([t.vertices[:] for t in obj.data.loop_triangles])


def _sculpt(copy, top_z=3.0, amount=0.3):
    """Push the copy's vertices above top_z (local) outward: an edit the artist might make."""
    co = np.array([v.co[:] for v in copy.data.vertices])
    r = np.array([v.co[:] for v in copy.data.vertices])
    w = np.clip((co[:, 2] - top_z) / 1.0, 0, 1)
    r[:, :2] += amount * w[:, None] * co[:, :2]
    copy.data.vertices.foreach_set("co", r.astype(np.float32).ravel())
    copy.data.update()
    bpy.context.view_layer.update()


def _state(obj):
    key = obj.data.shape_keys
    ad = obj.animation_data
    return (obj.name, [m.name for m in obj.modifiers], obj.parent, np.array([v.co[:] for v in obj.data.vertices]).tobytes(),
            [k.name for k in key.key_blocks] if key else [], ad.action.name if ad and ad.action else None,
            tuple(map(tuple, obj.matrix_world)))


@pytest.fixture
def anim_scene():
    S.reset()
    V, faces = S.tube(8, 12)
    obj = S.mesh_object("Src", V, faces, location=(1, 0, 0), rotation=(0.2, 0, 0))
    S.bend_rig(obj, frames=(1, 6), angle=1.2)
    s = bpy.context.scene.deformation_editing
    s.obj = obj
    yield bpy.context.scene, obj
    S.reset()


def test_make_copy_propagate_onto_new_object(anim_scene):
    scene, obj = anim_scene
    s = scene.deformation_editing
    scene.frame_set(6)
    before = _state(obj)
    assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
    copy = bpy.context.view_layer.objects.active
    assert copy != obj and len(copy.modifiers) == 0 and copy.parent is None
    assert copy.data.shape_keys is None and len(copy.data.vertices) == len(obj.data.vertices)
    assert len(s.edits) == 1 and s.edits[0].frame == 6 and s.edits[0].edited == copy
    np.testing.assert_allclose(_world_rest(copy), S.evaluated_world(obj, 6), atol=1e-5)
    _sculpt(copy)
    Xe = _world_rest(copy)
    scene.frame_set(3)
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    assert scene.frame_current == 3
    res = s.result
    assert res is not None and res != obj and res.name == "Src edited"
    assert len(res.modifiers) == 0 and res.parent is None
    assert len(shapekeys.transfer_keys(res)) == 6
    assert _state(obj) == before  # the original and its animation untouched
    # independent expectation from arrays read here
    F = _tris(obj)
    X = np.stack([S.evaluated_world(obj, f) for f in range(1, 7)])
    want = EditPropagator(_world_rest(obj), F, X, {5: Xe}, tolerance=bed.FLOAT32_TOLERANCE).propagate()
    got = np.stack([S.evaluated_world(res, f) for f in range(1, 7)])
    d = np.linalg.norm(X[0].max(0) - X[0].min(0))
    assert np.abs(got - want).max() / d < 1e-5
    assert np.abs(got[5] - Xe).max() / d < 1e-5  # posed mode reproduces the edited frame
    assert np.abs(got[0] - X[0]).max() / d > 1e-3  # and every frame carries the edit
    # propagating again reuses the result object
    n_obj = len(bpy.data.objects)
    s.mode = 'REFERENCE'
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    assert len(bpy.data.objects) == n_obj and s.result == res
    assert _state(obj) == before


def _expect_error(match):
    before = [(o.name, len(o.data.vertices) if o.type == 'MESH' else 0) for o in bpy.data.objects]
    with pytest.raises(RuntimeError, match="Error: .*" + match):
        bpy.ops.deformation_transfer.edit_propagate()
    assert [(o.name, len(o.data.vertices) if o.type == 'MESH' else 0) for o in bpy.data.objects] == before


def test_errors_change_nothing(anim_scene):
    scene, obj = anim_scene
    s = scene.deformation_editing
    _expect_error("No edited frame")
    scene.frame_set(4)
    assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
    V, faces = S.tube(6, 5)
    other = S.mesh_object("Other", V, faces)
    s.edits[0].edited = other
    _expect_error("vertices")
    s.edits[0].edited = bpy.data.objects["Src edit 4"]
    s.edits[0].frame = 40
    _expect_error("outside the frame range")
    s.edits[0].frame = 4
    # a mesh with no animation
    still = S.mesh_object("Still", *S.tube(8, 12))
    s.obj = still
    bpy.context.scene.frame_set(2)
    assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
    s.edits.remove(0)
    _expect_error("no animation")
    assert s.result is None


def test_cancel_and_undo_flags(anim_scene):
    scene, obj = anim_scene
    s = scene.deformation_editing
    scene.frame_set(6)
    assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
    _sculpt(bpy.context.view_layer.objects.active)
    n = len(bpy.data.objects)
    runner = jobs.ModalRunner(bed.propagate_job(scene, bpy.context.view_layer))
    _busy, res = S.cancel_in_worker(runner)
    assert res == ('CANCELLED', None)
    assert len(bpy.data.objects) == n and s.result is None and scene.frame_current == 6
    for name in ("edit_make_copy", "edit_propagate", "edit_add", "edit_remove"):
        op = getattr(bpy.ops.deformation_transfer, name).get_rna_type()
        assert {'REGISTER', 'UNDO'} <= set(getattr(bpy.types, f"DEFORMATION_TRANSFER_OT_{name}",
                                                   op).bl_options), name


def test_transfer_with_edit_through_the_transfer_job(anim_scene):
    scene, src = anim_scene
    V, faces = S.tube(8, 12)
    # the add-on's identity correspondence needs the same reference shape and placement
    tgt = S.mesh_object("Tgt", V, faces, location=(1, 0, 0), rotation=(0.2, 0, 0))
    t = scene.deformation_transfer
    t.source, t.target = src, tgt
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    scene.frame_set(6)
    assert bpy.ops.deformation_transfer.edit_make_copy(for_transfer=True) == {'FINISHED'}
    e = scene.deformation_editing
    copy = e.transfer_edit_object
    assert e.transfer_use_edit and e.transfer_edit_frame == 6 and copy is not None and len(e.edits) == 0
    # identity edit first: equals the plain transfer
    e.transfer_use_edit = False
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    plain = np.stack([S.evaluated_world(tgt, f) for f in range(1, 7)])
    e.transfer_use_edit = True
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    same = np.stack([S.evaluated_world(tgt, f) for f in range(1, 7)])
    assert np.array_equal(same, plain)
    _sculpt(copy)
    Xe = _world_rest(copy)
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    got = np.stack([S.evaluated_world(tgt, f) for f in range(1, 7)])
    F = _tris(src)
    X = np.stack([S.evaluated_world(src, f) for f in range(1, 7)])
    want = transfer_with_edit(_world_rest(src), F, _world_rest(tgt), _tris(tgt), None, X, 5, Xe,
                              tolerance=bed.FLOAT32_TOLERANCE)
    d = np.linalg.norm(plain[0].max(0) - plain[0].min(0))
    assert np.abs(got - want).max() / d < 1e-5
    assert np.abs(got - plain).max(axis=(1, 2)).min() / d > 1e-3  # the edit shows in every frame
    e.transfer_edit_frame = 99
    with pytest.raises(RuntimeError, match="outside the frame range"):
        bpy.ops.deformation_transfer.transfer()


def test_undo_removes_the_propagated_result(anim_scene):
    scene, obj = anim_scene
    scene.frame_set(6)
    assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
    _sculpt(bpy.context.view_layer.objects.active)
    bpy.ops.ed.undo_push(message="sculpted")
    before = _state(bpy.data.objects["Src"])
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    assert "Src edited" in bpy.data.objects
    # headless, bpy.ops does not push undo steps itself; the UI pushes one after every operator
    # with the UNDO flag (checked in test_cancel_and_undo_flags): do what it does
    bpy.ops.ed.undo_push(message="Propagate")
    assert bpy.ops.ed.undo() == {'FINISHED'}
    assert "Src edited" not in bpy.data.objects          # references are stale after undo: by name
    assert _state(bpy.data.objects["Src"]) == before
    assert bpy.context.scene.deformation_editing.result is None
    assert "Src edit 6" in bpy.data.objects and len(bpy.context.scene.deformation_editing.edits) == 1


def test_unregister_leaves_no_editing_class_or_property():
    from deformation_transfer.blender import properties as props_mod
    from deformation_transfer.operators import editing as ops_mod
    from deformation_transfer.panels import editing as pan_mod
    deformation_transfer.unregister()
    try:
        assert not hasattr(bpy.types.Scene, "deformation_editing")
        assert not any(c.is_registered for c in props_mod.classes + ops_mod.classes + pan_mod.classes)
    finally:
        deformation_transfer.register()
    assert hasattr(bpy.types.Scene, "deformation_editing")
    assert all(c.is_registered for c in props_mod.classes + ops_mod.classes + pan_mod.classes)


def test_panels_draw_real_properties_and_operators(anim_scene):
    from deformation_transfer.panels import editing as pan
    scene, obj = anim_scene
    s = scene.deformation_editing
    scene.frame_set(6)
    bpy.ops.deformation_transfer.edit_make_copy()
    bpy.ops.deformation_transfer.edit_propagate()
    seen = set()
    for state in ("default", "frame+cache"):
        if state == "frame+cache":
            s.reference, s.output, s.transfer_use_edit = 'FRAME', 'POINT_CACHE', True
        for cls in pan.classes:
            if not issubclass(cls, bpy.types.Panel):
                continue
            methods = ("draw", "draw_header") if hasattr(cls, "draw_header") else ("draw",)
            for kind, args, kw in draw_panel(cls, bpy.context, methods):
                if kind == "prop":
                    seen.add(args[1])
                elif kind == "operator":
                    seen.add(args[0])
    assert {"obj", "mode", "reference_frame", "cache_path", "transfer_use_edit", "transfer_edit_object",
            "deformation_transfer.edit_make_copy", "deformation_transfer.edit_propagate"} <= seen
    assert pan.DT_PT_transfer_edit.bl_parent_id == "DT_PT_transfer"


def test_point_cache_output(anim_scene, tmp_path):
    scene, obj = anim_scene
    s = scene.deformation_editing
    scene.frame_set(6)
    bpy.ops.deformation_transfer.edit_make_copy()
    copy = bpy.context.view_layer.objects.active
    _sculpt(copy)
    Xe = _world_rest(copy)
    s.output, s.cache_path = 'POINT_CACHE', str(tmp_path / "edit.pc2")
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    res = s.result
    assert (tmp_path / "edit.pc2").exists()
    assert [m.type for m in res.modifiers] == ['MESH_CACHE'] and not shapekeys.transfer_keys(res)
    d = np.linalg.norm(Xe.max(0) - Xe.min(0))
    assert np.abs(S.evaluated_world(res, 6) - Xe).max() / d < 1e-5
    # switching back to shape keys removes the cache modifier
    s.output = 'SHAPE_KEYS'
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    assert len(res.modifiers) == 0 and len(shapekeys.transfer_keys(res)) == 6


def test_propagation_in_batches_reads_through_one_reader(anim_scene, monkeypatch, frame_readers):
    """Batches of 2 frames give the frames of one batch, through one frame reader for the
    whole job (a large skinned object would redo its weights read and check per reader)."""
    scene, obj = anim_scene
    s = scene.deformation_editing
    scene.frame_set(6)
    assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
    _sculpt(bpy.context.view_layer.objects.active)
    readers = frame_readers
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    whole = np.stack([S.evaluated_world(s.result, f) for f in range(1, 7)])
    n_whole, readers[:] = len(readers), []
    monkeypatch.setattr(bed, "BATCH_FRAMES", 2)
    assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
    batched = np.stack([S.evaluated_world(s.result, f) for f in range(1, 7)])
    assert n_whole >= 1 and len(readers) == n_whole, (n_whole, readers)
    d = np.linalg.norm(whole[0].max(0) - whole[0].min(0))
    assert np.abs(batched - whole).max() / d < 1e-6
    assert np.abs(batched[0] - S.evaluated_world(obj, 1)).max() / d > 1e-3  # the edit is there
