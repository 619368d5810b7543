"""Operators of the add-on, headless through the bpy module (registered from the source tree)."""
import os
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
sys.path.insert(0, os.path.dirname(__file__))
import _blender_scene as S  # noqa: E402

import deformation_transfer  # noqa: E402
from deformation_transfer.blender import jobs, pipeline, shapekeys, storage  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def registered():
    deformation_transfer.register()
    yield
    deformation_transfer.unregister()


def _near(V, p):
    return int(np.argmin(((V - np.asarray(p)) ** 2).sum(1)))


MARKER_POINTS = [(0.5, 0, 0), (0, 0.5, 0), (-0.5, 0, 0), (0, -0.5, 0), (0.5, 0, 4), (0, 0.5, 4),
                 (-0.5, 0, 4), (0, -0.5, 4), (0.5, 0, 2), (-0.5, 0, 2), (0, 0, 0), (0, 0, 4)]


@pytest.fixture
def rig_scene():
    """Source tube bent by a keyframed 2-bone armature; different-resolution target tube with a
    different object transform and a shape key of its own (animated)."""
    S.reset()
    V, faces = S.tube(8, 10)
    src = S.mesh_object("Src", V, faces, location=(1, 0, 0), rotation=(0.2, 0, 0))
    S.bend_rig(src, frames=(1, 6), angle=1.2)
    V2, f2 = S.tube(12, 15)
    tgt = S.mesh_object("Tgt", V2, f2, location=(4, 0, 0), rotation=(0, 0, 0.7), scale=(1.5, 1.5, 1.5))
    tgt.shape_key_add(name="Basis", from_mix=False)
    own = tgt.shape_key_add(name="Bulge", from_mix=False)
    own.data.foreach_set("co", (V2 * [1.2, 1.2, 1]).astype(np.float32).ravel())
    own.value = 0.0
    own.keyframe_insert("value", frame=50)
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    for p in MARKER_POINTS:
        r = bpy.ops.deformation_transfer.marker_add_pair(source_vertex=_near(V, p), target_vertex=_near(V2, p))
        assert r == {'FINISHED'}
    yield bpy.context.scene, src, tgt
    S.reset()


def _expected(scene, src, tgt, frames):
    """Solver output computed here from independently read arrays."""
    from deformation_transfer.correspondence import Correspondence
    from deformation_transfer.solver import TransferSolver
    data, _ = storage.load(scene)
    corr = Correspondence.from_dict(data)
    M = np.array(src.matrix_world)
    Vs = np.array([v.co[:] for v in src.data.vertices]) @ M[:3, :3].T + M[:3, 3]
    Mt = np.array(tgt.matrix_world)
    basis = tgt.data.shape_keys.reference_key if tgt.data.shape_keys else None
    Vt0 = np.array([v.co[:] for v in (basis.data if basis else tgt.data.vertices)])
    Vt = Vt0 @ Mt[:3, :3].T + Mt[:3, 3]
    Fs = np.array([t.vertices[:] for t in src.data.loop_triangles])
    Ft = np.array([t.vertices[:] for t in tgt.data.loop_triangles])
    posed = np.stack([S.evaluated_world(src, f) for f in frames])
    # issue 12: the source's motion turned and scaled into the target's frame by the markers
    # (on the objects as they stand now)
    solver = TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                            source_map=corr.source_map(Vs, Vt))
    return solver.transfer(posed), np.linalg.norm(Vt.max(0) - Vt.min(0))


def _fcurve_paths(obj):
    from deformation_transfer.blender import animation
    key = obj.data.shape_keys
    c = animation.fcurve_collection(key, 'KEY', create=False) if key else None
    return sorted(fc.data_path for fc in c.fcurves) if c else []


def test_fit_then_transfer_shape_keys(rig_scene):
    scene, src, tgt = rig_scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert storage.has_correspondence(scene)
    assert "target covered" in scene.deformation_transfer.fit_stats
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    keys = shapekeys.transfer_keys(tgt)
    assert [k.name for k in keys] == [f"DT {f:04d}" for f in frames]
    expected, diag = _expected(scene, src, tgt, frames)
    moved = 0.0
    for i, f in enumerate(frames):
        got = S.evaluated_world(tgt, f)
        assert np.abs(got - expected[i]).max() <= 1e-5 * diag
        moved = max(moved, np.abs(got - expected[0]).max())
    assert moved > 0.1 * diag  # the bend really came across
    # the artist's own key and its animation are untouched
    bulge = tgt.data.shape_keys.key_blocks["Bulge"]
    V2 = np.array([v.co[:] for v in tgt.data.vertices])
    np.testing.assert_allclose(np.array([p.co[:] for p in bulge.data]), V2 * [1.2, 1.2, 1], atol=1e-6)
    assert 'key_blocks["Bulge"].value' in _fcurve_paths(tgt)
    # second run: same number of keys and F-curves
    n_blocks, n_curves = len(tgt.data.shape_keys.key_blocks), len(_fcurve_paths(tgt))
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert len(tgt.data.shape_keys.key_blocks) == n_blocks == len(frames) + 2
    assert len(_fcurve_paths(tgt)) == n_curves == len(frames) + 1
    assert "frames" in scene.deformation_transfer.transfer_timings


def test_point_cache_output_plays_back(rig_scene, tmp_path):
    scene, src, tgt = rig_scene
    s = scene.deformation_transfer
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    s.output = 'POINT_CACHE'
    s.cache_path = str(tmp_path / "tgt.pc2")
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert os.path.isfile(s.cache_path)
    assert shapekeys.transfer_keys(tgt) == []
    mod = tgt.modifiers["DT Point Cache"]
    assert mod.type == 'MESH_CACHE' and mod.cache_format == 'PC2'
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    expected, diag = _expected(scene, src, tgt, frames)
    for i, f in enumerate(frames):
        assert np.abs(S.evaluated_world(tgt, f) - expected[i]).max() <= 1e-5 * diag


def test_save_reload_transfer_again_without_refit(rig_scene, tmp_path):
    scene, src, tgt = rig_scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    before = np.stack([S.evaluated_world(tgt, f) for f in frames])
    pairs_before = storage.load(scene)[0]["pairs"]
    path = str(tmp_path / "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    scene = bpy.context.scene
    s = scene.deformation_transfer
    assert s.source.name == "Src" and s.target.name == "Tgt" and len(s.markers) == len(MARKER_POINTS)
    np.testing.assert_array_equal(storage.load(scene)[0]["pairs"], pairs_before)
    assert pipeline.correspondence_status(scene)[0] == 'OK'
    import deformation_transfer.correspondence as corr_mod
    real_fit = corr_mod.fit_correspondence
    corr_mod.fit_correspondence = None  # would crash if anything refitted
    try:
        assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    finally:
        corr_mod.fit_correspondence = real_fit
    tgt = bpy.data.objects["Tgt"]
    after = np.stack([S.evaluated_world(tgt, f) for f in frames])
    np.testing.assert_allclose(after, before, atol=1e-6)
    assert len(shapekeys.transfer_keys(tgt)) == len(frames)


def _snapshot():
    """Objects, meshes, shape keys (names + coordinates), actions + F-curves, modifiers, stored
    correspondence, current frame and markers."""
    snap = {"frame": bpy.context.scene.frame_current, "objects": {}, "actions": {}}
    for ob in bpy.data.objects:
        entry = {"type": ob.type, "mods": [m.name for m in ob.modifiers]}
        if ob.type == 'MESH':
            entry["nverts"] = len(ob.data.vertices)
            entry["colors"] = [a.name for a in ob.data.color_attributes]
            key = ob.data.shape_keys
            entry["keys"] = [(kb.name, np.array([p.co[:] for p in kb.data]).round(6).tobytes())
                             for kb in key.key_blocks] if key else []
            entry["fcurves"] = _fcurve_paths(ob)
        snap["objects"][ob.name] = entry
    for act in bpy.data.actions:
        snap["actions"][act.name] = act.users
    snap["corr"] = repr(storage.load(bpy.context.scene))
    s = bpy.context.scene.deformation_transfer
    snap["markers"] = [(m.source_vertex, m.target_vertex) for m in s.markers]
    snap["stats"] = (s.fit_stats, s.transfer_timings)
    return snap


def _assert_error(op, what, **kw):
    """The operator reports an error (headless Blender raises it as RuntimeError 'Error: ...')
    and changes nothing."""
    before = _snapshot()
    with pytest.raises(RuntimeError, match="Error: "):
        op(**kw)
    assert _snapshot() == before, what


def _error_of(job_fn, scene):
    with pytest.raises(ValueError) as info:
        jobs.run_sync(job_fn(scene))
    return str(info.value)


def test_bad_inputs_report_and_change_nothing(rig_scene):
    scene, src, tgt = rig_scene
    s = scene.deformation_transfer
    ops = bpy.ops.deformation_transfer
    # transfer before any correspondence
    assert "No correspondence" in _error_of(pipeline.transfer_job, scene)
    _assert_error(ops.transfer, "no correspondence")
    # no source / no target / same object / non-mesh / empty mesh
    s.source = None
    assert "source" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "no source")
    _assert_error(ops.transfer, "no source")
    s.source, s.target = src, None
    assert "target" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "no target")
    s.target = src
    assert "both source and target" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "same")
    s.source, s.target = bpy.data.objects["SrcRig"], tgt
    assert "not a mesh" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "non-mesh")
    _assert_error(ops.transfer, "non-mesh")
    empty = S.mesh_object("Empty", np.zeros((0, 3)), [])
    s.source = empty
    assert "empty" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "empty mesh")
    s.source = src
    # markers out of range
    m = s.markers.add()
    m.source_vertex, m.target_vertex = 10_000, 0
    assert "does not exist" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "marker out of range")
    _assert_error(ops.marker_add_pair, "marker out of range", source_vertex=10_000, target_vertex=1)
    _assert_error(ops.marker_add_pair, "no edit mode")
    s.markers.remove(len(s.markers) - 1)
    # a good fit, then a stale correspondence: the target's reference shape changes
    assert ops.fit() == {'FINISHED'}
    basis = tgt.data.shape_keys.reference_key
    co = np.array([p.co[:] for p in basis.data], dtype=np.float32)
    co[0] += 0.3
    basis.data.foreach_set("co", co.ravel())
    tgt.data.update()
    assert pipeline.correspondence_status(scene)[0] == 'STALE'
    assert "Stale" in _error_of(pipeline.transfer_job, scene)
    _assert_error(ops.transfer, "stale shape")
    co[0] -= 0.3
    basis.data.foreach_set("co", co.ravel())
    tgt.data.update()
    assert pipeline.correspondence_status(scene)[0] == 'OK'
    # a source whose vertex count changes under a modifier
    src.modifiers.new("Remesh", 'REMESH')
    assert "vertex count" in _error_of(pipeline.transfer_job, scene)
    _assert_error(ops.transfer, "remesh")
    src.modifiers.remove(src.modifiers["Remesh"])
    # a marker on a vertex that no longer exists (source lost vertices): fit and transfer refuse
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(src.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[i] for i in range(70, len(bm.verts))], context='VERTS')
    bm.to_mesh(src.data)
    bm.free()
    src.data.update()
    assert "does not exist" in _error_of(pipeline.fit_job, scene)
    _assert_error(ops.fit, "marker on deleted vertex")
    assert "Stale" in _error_of(pipeline.transfer_job, scene)
    _assert_error(ops.transfer, "stale counts")


def test_cancel_leaves_scene_unchanged(rig_scene):
    scene, src, tgt = rig_scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    scene.frame_set(3)
    before = _snapshot()
    runner = jobs.ModalRunner(pipeline.transfer_job(scene, bpy.context.view_layer))
    assert runner.tick(budget_s=0.0) is None  # read one frame, then Esc
    runner.cancel()
    res = None
    while res is None:
        res = runner.tick()
    assert res == ('CANCELLED', None)
    assert _snapshot() == before and scene.frame_current == 3
    # cancel while the solver runs in its worker thread: the worker is held at its start until
    # the cancel was requested, so it cannot finish first (deterministic, no race)
    import threading
    runner = jobs.ModalRunner(pipeline.transfer_job(scene, bpy.context.view_layer))
    gate, started = threading.Event(), []
    real_run_work = runner._run_work

    def gated(fn):
        started.append(fn)
        gate.wait(timeout=60)
        real_run_work(fn)
    runner._run_work = gated
    while not started:
        assert runner.tick(budget_s=0.0) is None
    assert runner.busy_in_thread
    runner.cancel()
    gate.set()
    res = None
    while res is None:
        res = runner.tick()
    assert res == ('CANCELLED', None)
    assert _snapshot() == before
    # uncancelled modal run finishes and writes
    runner = jobs.ModalRunner(pipeline.transfer_job(scene, bpy.context.view_layer))
    res = None
    while res is None:
        res = runner.tick()
    assert res[0] == 'FINISHED' and len(shapekeys.transfer_keys(tgt)) == scene.frame_end - scene.frame_start + 1


def test_markers_from_edit_selection_and_files(rig_scene, tmp_path):
    import bmesh
    scene, src, tgt = rig_scene
    s = scene.deformation_transfer
    bpy.ops.deformation_transfer.marker_clear()
    assert len(s.markers) == 0
    for ob in bpy.context.view_layer.objects:
        ob.select_set(ob in (src, tgt))
    bpy.context.view_layer.objects.active = src
    bpy.ops.object.mode_set(mode='EDIT')
    assert src.mode == 'EDIT' and tgt.mode == 'EDIT'
    for ob, idx in ((src, 5), (tgt, 17)):
        bm = bmesh.from_edit_mesh(ob.data)
        for v in bm.verts:
            v.select = v.index == idx
        bmesh.update_edit_mesh(ob.data)
    assert bpy.ops.deformation_transfer.marker_add_pair() == {'FINISHED'}
    assert [(m.source_vertex, m.target_vertex) for m in s.markers] == [(5, 17)]
    bm = bmesh.from_edit_mesh(tgt.data)
    bm.verts.ensure_lookup_table()
    bm.verts[3].select = True
    with pytest.raises(RuntimeError, match="exactly one vertex"):  # two selected
        bpy.ops.deformation_transfer.marker_add_pair()
    assert len(s.markers) == 1
    bpy.ops.object.mode_set(mode='OBJECT')
    bpy.ops.deformation_transfer.marker_add_pair(source_vertex=1, target_vertex=2)
    assert bpy.ops.deformation_transfer.marker_select(index=0) == {'FINISHED'} and s.active_marker == 0
    path = str(tmp_path / "m.txt")
    assert bpy.ops.deformation_transfer.markers_export(filepath=path) == {'FINISHED'}
    assert bpy.ops.deformation_transfer.marker_remove() == {'FINISHED'}
    assert [(m.source_vertex, m.target_vertex) for m in s.markers] == [(1, 2)]
    assert bpy.ops.deformation_transfer.markers_import(filepath=path) == {'FINISHED'}
    assert [(m.source_vertex, m.target_vertex) for m in s.markers] == [(5, 17), (1, 2)]
    with open(path, "w") as fh:
        fh.write("# comment\n2\n3, 4\n999999 1\n")
    with pytest.raises(RuntimeError, match="out of range"):
        bpy.ops.deformation_transfer.markers_import(filepath=path)
    assert len(s.markers) == 2


def test_fitted_preview_and_colors(rig_scene):
    scene, src, tgt = rig_scene
    before = _snapshot()
    for op in ("show_fitted", "color_correspondence", "remove_fitted", "clear_correspondence"):
        assert not getattr(bpy.ops.deformation_transfer, op).poll(), op  # nothing fitted yet
    with pytest.raises(RuntimeError, match=r"poll\(\) No correspondence"):
        bpy.ops.deformation_transfer.show_fitted()
    assert _snapshot() == before
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert bpy.ops.deformation_transfer.show_fitted() == {'FINISHED'}
    from deformation_transfer.blender import colors
    prev = colors.find_preview()
    corr = storage.load(scene)[0]
    np.testing.assert_allclose(np.array([v.co[:] for v in prev.data.vertices]), corr["fitted_vertices"], atol=1e-5)
    assert colors.find_preview(scene) is prev and bpy.ops.deformation_transfer.remove_fitted.poll()
    # an unrelated object holds the preview's name: the preview is found by its recorded name
    prev.name = "renamed"
    blocker = bpy.data.objects.new(colors.PREVIEW_NAME, None)
    assert bpy.ops.deformation_transfer.show_fitted() == {'FINISHED'}
    prev = colors.find_preview(scene)
    assert prev is not None and prev.name != colors.PREVIEW_NAME and colors.find_preview() is None
    assert "renamed" not in bpy.data.objects  # the old preview was replaced
    assert bpy.ops.deformation_transfer.remove_fitted() == {'FINISHED'}
    assert colors.find_preview() is None and colors.find_preview(scene) is None
    assert not bpy.ops.deformation_transfer.remove_fitted.poll()
    bpy.data.objects.remove(blocker)
    assert bpy.ops.deformation_transfer.color_correspondence() == {'FINISHED'}
    attr_s = src.data.color_attributes["DT Correspondence"]
    attr_t = tgt.data.color_attributes["DT Correspondence"]
    cs = np.array([c.color[:3] for c in attr_s.data])
    ct = np.array([c.color[:3] for c in attr_t.data])
    assert cs.min() >= 0 and cs.max() <= 1 and cs.std(0).min() > 0.05
    # tubes of the same shape: a target polygon's colour is close to that of the source
    # polygon nearest to it in the (shared) reference placement
    assert ct.std(0).min() > 0.05
    # the colours can still be removed once the correspondence is gone
    assert bpy.ops.deformation_transfer.clear_correspondence() == {'FINISHED'}
    assert not bpy.ops.deformation_transfer.clear_correspondence.poll()
    assert bpy.ops.deformation_transfer.color_correspondence(remove=True) == {'FINISHED'}
    assert not bpy.ops.deformation_transfer.color_correspondence.poll()
    assert "DT Correspondence" not in tgt.data.color_attributes


def test_operators_poll_false_when_they_cannot_act(rig_scene):
    """Every operator has a poll(); in a state where it can do nothing it refuses (poll failure,
    with a message) and the scene is unchanged."""
    import inspect
    from deformation_transfer import operators
    for cls in operators.classes:
        assert "poll" in {n for k in inspect.getmro(cls) for n in vars(k)}, cls.__name__
    scene, src, tgt = rig_scene
    s = scene.deformation_transfer
    ops = bpy.ops.deformation_transfer
    assert all(getattr(ops, n).poll() for n in ("marker_remove", "marker_clear", "marker_select",
                                                "markers_export", "marker_add_pair", "markers_import"))
    s.markers.clear()
    before = _snapshot()
    for name in ("marker_remove", "marker_clear", "marker_select", "markers_export"):
        assert not getattr(ops, name).poll(), name
        with pytest.raises(RuntimeError, match=r"poll\(\) No marker pairs"):
            getattr(ops, name)()
    s.source = None
    for name in ("marker_add_pair", "markers_import"):
        with pytest.raises(RuntimeError, match=r"poll\(\) Choose a source"):
            getattr(ops, name)(source_vertex=0, target_vertex=0) if name == "marker_add_pair" else getattr(ops, name)()
    s.source = src
    assert _snapshot() == before
    assert not ops.edit_remove.poll() and ops.edit_add.poll()


def test_operators_are_undo_steps():
    for name in ("fit", "transfer", "marker_add_pair", "marker_remove", "marker_clear",
                 "show_fitted", "remove_fitted", "color_correspondence", "markers_import"):
        op = getattr(bpy.types, f"DEFORMATION_TRANSFER_OT_{name}", None) or \
            bpy.ops.deformation_transfer.__getattr__(name).get_rna_type()
        flags = op.bl_options if hasattr(op, "bl_options") else set()
        assert {'REGISTER', 'UNDO'} <= set(flags), name


def test_register_unregister_register():
    from deformation_transfer.blender import overlay
    deformation_transfer.unregister()
    assert not hasattr(bpy.types.Scene, "deformation_transfer")
    assert not hasattr(bpy.types, "DT_PT_transfer") and not hasattr(bpy.types, "DT_Settings")
    assert not overlay.is_registered()
    from deformation_transfer.blender import addon as blender_addon
    from deformation_transfer.blender import properties
    all_classes = blender_addon._classes + properties.classes
    assert len(all_classes) > 10 and not any(c.is_registered for c in all_classes)
    with pytest.raises((AttributeError, RuntimeError, KeyError)):
        bpy.ops.deformation_transfer.fit.get_rna_type()
    deformation_transfer.register()
    assert all(c.is_registered for c in all_classes)
    assert hasattr(bpy.types.Scene, "deformation_transfer")
    assert bpy.ops.deformation_transfer.fit.get_rna_type() is not None
    assert not overlay.is_registered()  # background mode: never a draw handler


def test_procedural_creatures_armature_auto_weights(tmp_path):
    """The issue's scene: a horse skinned to its armature with automatic weights and a
    keyframed walk; a camel of another resolution, triangulation and object transform with a
    shape key of its own; markers through the same operator the UI button calls."""
    from deformation_transfer.tooling import procedural as P
    from deformation_transfer.blender import build
    S.reset()
    cs = P.make_creature("horse", target_triangles=1400)
    ct = P.make_creature("camel", target_triangles=2400, seed=1, triangulation="random")
    anim = P.walk_cycle(cs, n_frames=8)
    src = build.creature_object(cs, "Horse", location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, "Camel", polygons="triangles", location=(-3, 0, 1), rotation=(0.1, 0, -0.8), scale=(2, 2, 2))
    bpy.context.view_layer.update()
    arm, used = build.rig_creature(src, cs, anim, frame_start=1, weights='AUTO')
    print("weights used:", used)
    tgt.shape_key_add(name="Basis", from_mix=False)
    hump = tgt.shape_key_add(name="Hump", from_mix=False)
    hump_co = ct.vertices + [0, 0, 0.05]
    hump.data.foreach_set("co", hump_co.astype(np.float32).ravel())
    hump.value = 0.0  # (a key at value 1 would add on top of the transferred poses)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 8
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    s.use_scene_range = False
    s.frame_start, s.frame_end = 2, 7
    for a, b in P.marker_pairs(cs, ct, 30):
        assert bpy.ops.deformation_transfer.marker_add_pair(source_vertex=int(a), target_vertex=int(b)) == {'FINISHED'}
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    frames = list(range(2, 8))
    assert len(shapekeys.transfer_keys(tgt)) == len(frames)
    expected, diag = _expected(scene, src, tgt, frames)
    for i, f in enumerate(frames):
        assert np.abs(S.evaluated_world(tgt, f) - expected[i]).max() <= 1e-5 * diag
    assert np.abs(expected[3] - expected[0]).max() > 0.02 * diag  # it walks
    np.testing.assert_allclose(np.array([p.co[:] for p in tgt.data.shape_keys.key_blocks["Hump"].data]),
                               hump_co, atol=1e-6)
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert len(shapekeys.transfer_keys(tgt)) == len(frames)
    assert len(tgt.data.shape_keys.key_blocks) == len(frames) + 2


def test_source_reference_frame_and_switching_outputs(rig_scene, tmp_path):
    scene, src, tgt = rig_scene
    s = scene.deformation_transfer
    s.source_reference, s.source_reference_frame = 'FRAME', 1  # the unbent pose
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    s.output, s.cache_path = 'POINT_CACHE', str(tmp_path / "a.pc2")
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert "DT Point Cache" in tgt.modifiers
    s.output = 'SHAPE_KEYS'
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert "DT Point Cache" not in tgt.modifiers
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    assert len(shapekeys.transfer_keys(tgt)) == len(frames)
    # at the reference frame the source is undeformed, so the target shows its own reference
    Mt = np.array(tgt.matrix_world)
    Vt = np.array([p.co[:] for p in tgt.data.shape_keys.reference_key.data]) @ Mt[:3, :3].T + Mt[:3, 3]
    diag = np.linalg.norm(Vt.max(0) - Vt.min(0))
    assert np.abs(S.evaluated_world(tgt, 1) - Vt).max() < 1e-4 * diag
    assert np.abs(S.evaluated_world(tgt, frames[-1]) - Vt).max() > 0.05 * diag
    # changing the reference frame makes the stored correspondence stale
    s.source_reference_frame = 4
    assert pipeline.correspondence_status(scene)[0] == 'STALE'
    with pytest.raises(RuntimeError, match="Stale"):
        bpy.ops.deformation_transfer.transfer()


def test_moving_objects_after_the_fit_keeps_the_correspondence(rig_scene):
    """The pairs depend on the shapes, not on where the objects stand: moving, rotating or scaling
    the target (or the source) after Fit must not make it stale, and Transfer follows the new
    placement (results equal an independent solve from the moved world-space meshes)."""
    scene, src, tgt = rig_scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    tgt.location = (7.0, -2.0, 1.0)
    tgt.rotation_euler = (0.0, 0.0, 1.1)
    tgt.scale = (2.0, 2.0, 2.0)
    src.location = (1.5, 0.5, 0.0)
    bpy.context.view_layer.update()
    assert pipeline.correspondence_status(scene) == ('OK', "")
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    expected, diag = _expected(scene, src, tgt, frames)
    for i, f in enumerate(frames):
        assert np.abs(S.evaluated_world(tgt, f) - expected[i]).max() <= 1e-5 * diag
    # a real shape change still is stale
    co = np.array([p.co[:] for p in tgt.data.shape_keys.reference_key.data], dtype=np.float32)
    co[3] += 0.5
    tgt.data.shape_keys.reference_key.data.foreach_set("co", co.ravel())
    tgt.data.update()
    assert pipeline.correspondence_status(scene)[0] == 'STALE'


def test_identity_correspondence_between_different_shapes_of_one_topology():
    S.reset()
    V, faces = S.tube(8, 10)
    src = S.mesh_object("Src", V, faces)
    S.bend_rig(src, frames=(1, 6), angle=1.0)
    tgt = S.mesh_object("Tgt", V * [1.5, 0.7, 1.2], faces, location=(3, 0, 0))  # same topology, other shape
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    assert pipeline.correspondence_status(bpy.context.scene)[0] == 'OK'
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert len(shapekeys.transfer_keys(tgt)) == bpy.context.scene.frame_end - bpy.context.scene.frame_start + 1
    S.reset()


def test_panel_status_is_cheap_and_still_sees_shape_changes(rig_scene, monkeypatch):
    """The panel's status reads only the metadata (never the stored arrays) and reuses its shape
    check until a mesh changes; a changed reference shape still shows as stale."""
    from deformation_transfer.blender import geometry
    scene, src, tgt = rig_scene
    assert pipeline.correspondence_status(scene, cached=True)[0] == 'NONE'
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    monkeypatch.setattr(storage, "load", lambda *a: pytest.fail("panel status decoded the arrays"))
    reads = []
    real = geometry.rest_vertices
    monkeypatch.setattr(geometry, "rest_vertices", lambda ob: reads.append(ob.name) or real(ob))
    assert pipeline.correspondence_status(scene, cached=True) == ('OK', "")
    n = len(reads)
    assert n == 2
    for f in (2, 3, 4):  # playing the (armature) animation does not redo the shape check
        scene.frame_set(f)
        assert pipeline.correspondence_status(scene, cached=True) == ('OK', "")
    assert len(reads) == n
    basis = tgt.data.shape_keys.reference_key
    co = np.array([p.co[:] for p in basis.data], dtype=np.float32)
    co[0] += 0.3
    basis.data.foreach_set("co", co.ravel())
    tgt.data.update()
    assert pipeline.correspondence_status(scene, cached=True)[0] == "OK"  # cached until the depsgraph reports the mesh update
    bpy.context.view_layer.update()  # what the UI does before it redraws: the handler invalidates
    state, msg = pipeline.correspondence_status(scene, cached=True)
    assert state == 'STALE' and "target reference shape" in msg and len(reads) > n
    # counts are checked on every redraw, without the cache
    src.data.vertices.add(1)
    state, msg = pipeline.correspondence_status(scene, cached=True)
    assert state == 'STALE' and "vertex count" in msg


def test_modal_job_blocks_undo_and_reports_removed_ids(rig_scene):
    """While a job runs the modal handler swallows everything but navigation (Ctrl+Z could free the
    IDs it holds); an ID removed under the job anyway ends it with an error report, no traceback."""
    from types import SimpleNamespace
    from deformation_transfer.operators import jobs as job_ops
    scene, src, tgt = rig_scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    fake = SimpleNamespace(_runner=SimpleNamespace(cancel=lambda: None,
                                                   progress=SimpleNamespace(cancel_requested=False)))
    for etype, ctrl, want in (('Z', True, {'RUNNING_MODAL'}), ('Y', True, {'RUNNING_MODAL'}),
                              ('X', False, {'RUNNING_MODAL'}), ('DEL', False, {'RUNNING_MODAL'}),
                              ('MIDDLEMOUSE', False, {'PASS_THROUGH'}), ('MOUSEMOVE', False, {'PASS_THROUGH'}),
                              ('WHEELUPMOUSE', False, {'PASS_THROUGH'})):
        ev = SimpleNamespace(type=etype, value='PRESS', ctrl=ctrl, shift=False)
        assert job_ops.DT_OT_transfer.modal(fake, bpy.context, ev) == want, etype
    n_keys = len(shapekeys.transfer_keys(tgt))
    runner = jobs.ModalRunner(pipeline.transfer_job(scene, bpy.context.view_layer))
    assert runner.tick(budget_s=0.0) is None  # one frame is read, then the source is deleted
    assert not runner.busy_in_thread
    bpy.data.objects.remove(src)
    out = None
    while out is None:
        out = job_ops.tick_outcome(runner)
    assert out[:3] == ({'CANCELLED'}, 'ERROR', job_ops.REMOVED_MESSAGE)
    assert len(shapekeys.transfer_keys(tgt)) == n_keys  # the target was not written


def test_transfer_warns_about_other_deformers_on_the_target(rig_scene, capfd, tmp_path):
    from deformation_transfer.blender import pointcache
    scene, src, tgt = rig_scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert pointcache.other_deformers(tgt) == []
    mod = tgt.modifiers.new("Wobble", 'DISPLACE')
    tgt.modifiers.new("Bevel", 'BEVEL')  # not a deformer
    capfd.readouterr()
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    out = capfd.readouterr()
    assert "Warning: 'Tgt' has deforming modifiers (Wobble)" in out.out + out.err
    mod.show_viewport = mod.show_render = False
    assert pointcache.other_deformers(tgt) == []
    scene.deformation_transfer.output = 'POINT_CACHE'
    scene.deformation_transfer.cache_path = str(tmp_path / "t.pc2")
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert pointcache.MODIFIER_NAME in tgt.modifiers and pointcache.other_deformers(tgt) == []
    out = capfd.readouterr()
    assert "deforming modifiers" not in out.out + out.err
