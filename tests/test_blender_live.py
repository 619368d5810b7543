"""Live preview (issue 15), headless through the bpy module: the live target equals the baked
result on every frame (random order, after a bone change), solve counts (no feedback loops),
byte-for-byte restore (off, save/reload, undo), two live pairs, bad input, rendering."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import _blender_scene as S  # noqa: E402

import deformation_transfer  # noqa: E402
from deformation_transfer.blender import live, storage  # noqa: E402

FRAMES = (1, 8)


pytestmark = pytest.mark.usefixtures("registered")  # the add-on, for the whole module (conftest)


def _pair(name, offset, own_keys=True, angle=1.2, fit=True):
    """Source tube bent by a keyframed 2-bone armature, target tube of another resolution and
    placement (optionally with an animated shape key of its own); markers; fitted."""
    V, faces = S.tube(8, 10)
    src = S.mesh_object(name + "Src", V, faces, location=(1, offset, 0), rotation=(0.2, 0, 0))
    arm = S.bend_rig(src, frames=FRAMES, angle=angle)
    V2, f2 = S.tube(12, 15)
    tgt = S.mesh_object(name + "Tgt", V2, f2, location=(4, offset, 0), rotation=(0, 0, 0.7),
                        scale=(1.5, 1.5, 1.5))
    if own_keys:
        S.animated_shape_key(tgt, "Bulge", V2 * [1.2, 1.2, 1], keys=((1, 0.0), (8, 0.5)))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    s.markers.clear()
    for p in S.MARKER_POINTS:
        m = s.markers.add()
        m.source_vertex, m.target_vertex = S.near(V, p), S.near(V2, p)
    if fit:
        assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    bpy.context.scene.frame_set(FRAMES[0])  # animated values evaluated
    return src, arm, tgt


@pytest.fixture
def scene():
    S.reset()
    live.messages.clear()
    src, arm, tgt = _pair("A", 0.0)
    yield bpy.context.scene, src, arm, tgt
    S.reset()


# ----------------------------------------------------------------------------- helpers
def _evaluated(obj):
    """World-space evaluated vertices of ``obj`` in the current state (no frame change)."""
    dg = bpy.context.evaluated_depsgraph_get()
    ob = obj.evaluated_get(dg)
    me = ob.to_mesh()
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    M = np.array(ob.matrix_world)
    ob.to_mesh_clear()
    return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]


def _diag(obj):
    V = _evaluated(obj)
    return float(np.linalg.norm(V.max(0) - V.min(0)))


def _expected_solver(scene, src, tgt):
    """A solver built here from independently read arrays (the scene's stored correspondence)."""
    from deformation_transfer.correspondence import Correspondence
    from deformation_transfer.solver import TransferSolver
    data, _ = storage.load(scene)
    corr = Correspondence.from_dict(data)
    M = np.array(src.matrix_world)
    Vs = np.array([v.co[:] for v in src.data.vertices]) @ M[:3, :3].T + M[:3, 3]
    Mt = np.array(tgt.matrix_world)
    key = tgt.data.shape_keys
    Vt0 = np.array([v.co[:] for v in (key.reference_key.data if key else tgt.data.vertices)])
    Vt = Vt0 @ Mt[:3, :3].T + Mt[:3, 3]
    src.data.calc_loop_triangles()
    tgt.data.calc_loop_triangles()
    Fs = np.array([t.vertices[:] for t in src.data.loop_triangles])
    Ft = np.array([t.vertices[:] for t in tgt.data.loop_triangles])
    return TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                          source_map=corr.source_map(Vs, Vt))  # issue 12: oriented by the markers


def _own_offsets(tgt):
    """World-space displacement the target's own shape keys add at the current frame."""
    key = tgt.data.shape_keys
    if key is None:
        return 0.0
    basis = np.array([d.co[:] for d in key.reference_key.data])
    off = np.zeros_like(basis)
    for kb in key.key_blocks:
        if kb == key.reference_key or kb.name.startswith("DT ") or kb.mute:
            continue
        off += kb.value * (np.array([d.co[:] for d in kb.data]) - basis)
    return off @ np.array(tgt.matrix_world)[:3, :3].T


def _snapshot(obj):
    """Everything of the target's data Live may touch, as bytes/values."""
    me = obj.data
    co = np.empty(3 * len(me.vertices), dtype=np.float32)
    me.vertices.foreach_get("co", co)
    snap = {"frame": bpy.context.scene.frame_current, "mesh": me.name, "co": co.tobytes(), "n_vertices": len(me.vertices),
            "active_shape_key_index": obj.active_shape_key_index, "props": sorted(obj.keys()),
            "modifiers": [(m.name, m.type, m.show_viewport, m.show_render) for m in obj.modifiers],
            "keys": None}
    key = me.shape_keys
    if key is not None:
        blocks = []
        for kb in key.key_blocks:
            d = np.empty(3 * len(kb.data), dtype=np.float32)
            kb.data.foreach_get("co", d)
            blocks.append((kb.name, d.tobytes(), kb.value, kb.relative_key.name, kb.mute, kb.slider_min,
                           kb.slider_max, kb.vertex_group, kb.interpolation))
        snap["keys"] = (key.use_relative, key.reference_key.name, blocks)
    return snap


def _restored(before, obj):
    bpy.context.scene.frame_set(before["frame"])  # the target's own keys are animated
    after = _snapshot(obj)
    assert after == before
    assert live.MARK not in obj.keys()
    assert live.entry_for(obj) is None


def _live_on():
    assert bpy.ops.deformation_transfer.live(enable=True) == {'FINISHED'}


# ------------------------------------------------------------------------------- the pose
def test_live_equals_baked_result_in_random_order(scene):
    sc, src, arm, tgt = scene
    solver = _expected_solver(sc, src, tgt)
    diag = _diag(tgt)
    _live_on()
    entry = live.entry_for(tgt)
    assert entry is not None and tgt.data.shape_keys.key_blocks.get(live.KEY_NAME) is not None
    assert not any(kb.name.startswith("DT 0") for kb in tgt.data.shape_keys.key_blocks)  # no per-frame keys
    order = np.random.default_rng(7).permutation(np.arange(FRAMES[0], FRAMES[1] + 1))
    shown = {}
    for f in list(order) + [int(order[0])]:
        sc.frame_set(int(f))
        shown[int(f)] = _evaluated(tgt)
        expected = solver.transfer(_evaluated(src)) + _own_offsets(tgt)
        assert np.abs(shown[int(f)] - expected).max() <= 1e-6 * diag
    # the poses differ from frame to frame (the test would pass trivially otherwise)
    assert np.abs(shown[FRAMES[0]] - shown[FRAMES[1]]).max() > 0.05 * diag
    # Bake = Transfer with shape keys: Live off, the same poses on every frame
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert not live.is_live(tgt) and tgt.data.shape_keys.key_blocks.get(live.KEY_NAME) is None
    for f in order:
        sc.frame_set(int(f))
        assert np.abs(_evaluated(tgt) - shown[int(f)]).max() <= 1e-6 * diag


def test_bone_change_at_the_same_frame_and_solve_counts(scene):
    sc, src, arm, tgt = scene
    solver = _expected_solver(sc, src, tgt)
    diag = _diag(tgt)
    sc.frame_set(4)
    _live_on()
    entry = live.entry_for(tgt)
    assert entry.solves == 1                               # turning Live on shows the current frame
    sc.frame_set(5)
    assert entry.solves == 2                               # one solve per frame change
    bpy.context.view_layer.update()
    assert entry.solves == 2                               # nothing changed: no solve
    before = _evaluated(tgt)
    pb = arm.pose.bones["upper"]
    pb.rotation_euler = (0.3, 0.4, -0.2)
    bpy.context.view_layer.update()
    assert entry.solves == 3                               # the source changed at the same frame
    after = _evaluated(tgt)
    expected = solver.transfer(_evaluated(src)) + _own_offsets(tgt)
    assert np.abs(after - expected).max() <= 1e-6 * diag
    assert np.abs(after - before).max() > 0.01 * diag
    bpy.context.view_layer.update()
    _evaluated(tgt)
    assert entry.solves == 3                               # writing the target triggered nothing
    # the target's own data changing (its own key, its transform-free data) triggers no solve
    tgt.data.shape_keys.key_blocks["Bulge"].slider_max = 2.0
    tgt.data.update()
    bpy.context.view_layer.update()
    # an unrelated object changing triggers no solve
    other = S.mesh_object("Other", *S.tube(4, 3))
    other.location.x = 9.0
    bpy.context.view_layer.update()
    assert entry.solves == 3
    # moving the target: solved again (world-space reference), once
    tgt.location.z += 0.5
    bpy.context.view_layer.update()
    assert entry.solves == 4
    solver = _expected_solver(sc, src, tgt)
    expected = solver.transfer(_evaluated(src)) + _own_offsets(tgt)
    assert np.abs(_evaluated(tgt) - expected).max() <= 1e-6 * diag


def test_handler_error_turns_live_off_with_a_report(scene, monkeypatch):
    sc, src, arm, tgt = scene
    before = _snapshot(tgt)
    _live_on()
    calls = []

    def broken(entry, X):
        calls.append(1)
        raise RuntimeError("boom")
    monkeypatch.setattr(live, "_solve_pose", broken)
    sc.frame_set(3)                                        # does not raise
    assert len(calls) == 1
    _restored(before, tgt)
    assert live.messages and live.messages[-1][0] == 'ERROR'
    assert "turned off" in live.messages[-1][1] and "boom" in live.messages[-1][1]
    n = len(live.messages)
    for f in (4, 5, 6):
        sc.frame_set(f)
    assert len(calls) == 1 and len(live.messages) == n     # no error on every frame


# --------------------------------------------------------------------- byte-for-byte restore
@pytest.mark.parametrize("own_keys,reload", [(True, False), (False, False), (False, True)])
def test_live_off_restores_the_target_byte_for_byte(own_keys, reload, tmp_path):
    S.reset()
    src, arm, tgt = _pair("B", 0.0, own_keys=own_keys)
    arm_mod = tgt.modifiers.new("Smooth", 'SMOOTH')      # a deforming modifier of its own
    arm_mod.iterations = 2
    tgt.active_shape_key_index = 1 if own_keys else 0
    sc = bpy.context.scene
    sc.frame_set(2)
    before = _snapshot(tgt)
    _live_on()
    assert _snapshot(tgt) != before
    # the target's own modifier applies on top of the live pose, in stack order
    assert [m.name for m in tgt.modifiers] == ["Smooth"]
    for f in (5, 3, 8):
        sc.frame_set(f)
    if reload:  # a target without shape keys of its own, saved live: the Basis Live made goes too
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "k.blend"))
        bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "k.blend"))
        tgt = bpy.data.objects["BTgt"]
        bpy.context.scene.frame_set(6)
        assert live.entry_for(tgt).solves == 1
    assert bpy.ops.deformation_transfer.live(enable=False) == {'FINISHED'}
    _restored(before, tgt)
    if not own_keys:
        assert tgt.data.shape_keys is None
    S.reset()


def test_live_state_survives_save_and_reload(scene, tmp_path):
    sc, src, arm, tgt = scene
    sc.frame_set(3)
    before = _snapshot(tgt)
    solver = _expected_solver(sc, src, tgt)
    diag = _diag(tgt)
    _live_on()
    sc.frame_set(5)
    path = str(tmp_path / "live.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    sc = bpy.context.scene
    tgt, src = bpy.data.objects["ATgt"], bpy.data.objects["ASrc"]
    assert live.is_live(tgt)
    entry = live.entry_for(tgt)
    assert entry is not None and entry.solver is None     # re-armed; factorized lazily
    live.messages.clear()
    sc.frame_set(6)
    assert entry.solver is not None and entry.solves == 1
    assert any("preparing" in m for _, m in live.messages)
    expected = solver.transfer(_evaluated(src)) + _own_offsets(tgt)
    assert np.abs(_evaluated(tgt) - expected).max() <= 1e-6 * diag
    # off after the reload: what it was before Live was turned on
    assert bpy.ops.deformation_transfer.live(enable=False) == {'FINISHED'}
    _restored(before, tgt)
    # and saved/reloaded once more, still the same
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    _restored(before, bpy.data.objects["ATgt"])


def test_undo_and_redo_of_the_toggle(scene):
    sc, src, arm, tgt = scene
    sc.frame_set(3)
    before = _snapshot(tgt)
    diag = _diag(tgt)
    bpy.ops.ed.undo_push(message="before")
    _live_on()
    # headless, bpy.ops pushes no undo step itself; the UI pushes one after an UNDO operator
    bpy.ops.ed.undo_push(message="Live")
    sc.frame_set(6)
    bpy.ops.ed.undo_push(message="frame 6")
    assert bpy.ops.ed.undo() == {'FINISHED'}
    assert bpy.ops.ed.undo() == {'FINISHED'}
    tgt = bpy.data.objects["ATgt"]
    _restored(before, tgt)
    assert not live.entries()
    assert bpy.ops.ed.redo() == {'FINISHED'}
    tgt, src = bpy.data.objects["ATgt"], bpy.data.objects["ASrc"]
    assert live.is_live(tgt) and live.entry_for(tgt) is not None
    # after redo the target shows the pose of the current frame
    sc = bpy.context.scene
    solver = _expected_solver(sc, src, tgt)
    expected = solver.transfer(_evaluated(src)) + _own_offsets(tgt)
    assert np.abs(_evaluated(tgt) - expected).max() <= 1e-6 * diag
    assert bpy.ops.deformation_transfer.live(enable=False) == {'FINISHED'}
    _restored(before, tgt)


# ---------------------------------------------------------------------------- two setups
def test_two_live_pairs_follow_their_own_sources():
    S.reset()
    srcA, armA, tgtA = _pair("A", 0.0, angle=1.2)
    solverA = _expected_solver(bpy.context.scene, srcA, tgtA)
    _live_on()
    srcB, armB, tgtB = _pair("B", 10.0, angle=-0.8, own_keys=False)   # fitted: the scene's slot is B's now
    solverB = _expected_solver(bpy.context.scene, srcB, tgtB)
    _live_on()
    eA, eB = live.entry_for(tgtA), live.entry_for(tgtB)
    assert eA is not None and eB is not None and eA is not eB
    nA, nB = eA.solves, eB.solves
    diag = max(_diag(tgtA), _diag(tgtB))
    sc = bpy.context.scene
    for f in (7, 2, 5):
        sc.frame_set(f)
        assert np.abs(_evaluated(tgtA) - solverA.transfer(_evaluated(srcA)) - _own_offsets(tgtA)).max() <= 1e-6 * diag
        assert np.abs(_evaluated(tgtB) - solverB.transfer(_evaluated(srcB))).max() <= 1e-6 * diag
    assert (eA.solves, eB.solves) == (nA + 3, nB + 3)
    # posing A's source solves A only
    armA.pose.bones["upper"].rotation_euler = (0.2, 0.5, 0.0)
    bpy.context.view_layer.update()
    assert (eA.solves, eB.solves) == (nA + 4, nB + 3)
    assert np.abs(_evaluated(tgtA) - solverA.transfer(_evaluated(srcA)) - _own_offsets(tgtA)).max() <= 1e-6 * diag
    assert bpy.ops.deformation_transfer.live(enable=False, target="ATgt") == {'FINISHED'}
    assert not live.is_live(tgtA) and live.is_live(tgtB)
    sc.frame_set(3)
    assert eB.solves == nB + 4 and live.entry_for(tgtA) is None
    S.reset()


# ------------------------------------------------------------------------------ bad input
def test_source_vertex_count_change_turns_live_off(scene):
    sc, src, arm, tgt = scene
    before = _snapshot(tgt)
    _live_on()
    src_before = _snapshot(src)
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(src.data)
    bm.verts.new((0.0, 0.0, 9.0))
    bm.to_mesh(src.data)
    bm.free()
    src.data.update()
    src_changed = _snapshot(src)
    sc.frame_set(4)
    _restored(before, tgt)
    assert live.messages[-1][0] == 'ERROR' and "vertex count" in live.messages[-1][1]
    assert _snapshot(src) == src_changed != src_before      # the source is left as the user made it


def test_stale_correspondence_turns_live_off(scene):
    sc, src, arm, tgt = scene
    before = _snapshot(tgt)
    _live_on()
    # the target's reference shape changes (one Basis vertex moved far)
    basis = tgt.data.shape_keys.reference_key
    co = np.empty(3 * len(basis.data), dtype=np.float32)
    basis.data.foreach_get("co", co)
    co[:3] += 1.0
    basis.data.foreach_set("co", co)
    tgt.data.update()
    bpy.context.view_layer.update()
    sc.frame_set(5)
    assert not live.is_live(tgt)
    assert live.messages[-1][0] == 'ERROR' and "Stale correspondence" in live.messages[-1][1]
    expected = dict(before)
    sc.frame_set(before["frame"])
    after = _snapshot(tgt)
    # only the user's own change remains: the Basis vertex they moved
    name, data, *rest = before["keys"][2][0]
    moved = np.frombuffer(data, dtype=np.float32).copy()
    moved[:3] += 1.0
    expected["keys"] = (before["keys"][0], before["keys"][1],
                        [(name, moved.tobytes(), *rest)] + before["keys"][2][1:])
    assert after["keys"] == expected["keys"]
    assert live.MARK not in tgt.keys()


def test_deleted_source_or_target_turns_live_off(scene):
    sc, src, arm, tgt = scene
    before = _snapshot(tgt)
    _live_on()
    bpy.data.objects.remove(src)
    sc.frame_set(5)
    _restored(before, tgt)
    assert live.messages[-1][0] == 'ERROR' and "turned off" in live.messages[-1][1]
    # a deleted target: Live is dropped with a report, nothing raises on the next frames
    S.reset()
    src, arm, tgt = _pair("C", 0.0)
    _live_on()
    name = tgt.name
    bpy.data.objects.remove(tgt)
    n = len(live.messages)
    sc = bpy.context.scene
    sc.frame_set(3)
    sc.frame_set(4)
    assert not live.entries()
    assert len(live.messages) == n + 1 and name in live.messages[-1][1]


def test_live_refuses_bad_input_before_changing_anything(scene):
    sc, src, arm, tgt = scene
    before = _snapshot(tgt)
    storage.clear(sc)
    with pytest.raises(RuntimeError, match="No correspondence yet"):
        bpy.ops.deformation_transfer.live(enable=True)
    _restored(before, tgt)
    # a shared target mesh would change every user of it
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    twin = bpy.data.objects.new("Twin", tgt.data)
    sc.collection.objects.link(twin)
    with pytest.raises(RuntimeError, match="shared by 2 users"):
        bpy.ops.deformation_transfer.live(enable=True)
    _restored(before, tgt)
    bpy.data.objects.remove(twin)
    # the target in Edit Mode: refused
    bpy.context.view_layer.objects.active = tgt
    bpy.ops.object.mode_set(mode='EDIT')
    with pytest.raises(RuntimeError, match="Edit Mode"):
        bpy.ops.deformation_transfer.live(enable=True)
    bpy.ops.object.mode_set(mode='OBJECT')
    _restored(before, tgt)
    _live_on()
    with pytest.raises(RuntimeError, match="already on"):
        bpy.ops.deformation_transfer.live(enable=True)


def test_edit_is_included_live(scene):
    sc, src, arm, tgt = scene
    from deformation_transfer.blender import editing
    sc.frame_set(4)
    copy = editing.make_editable_copy(bpy.context, src, register=False)
    co = np.empty(3 * len(copy.data.vertices), dtype=np.float32)
    copy.data.vertices.foreach_get("co", co)
    V = co.reshape(-1, 3)
    V[V[:, 2] > 3.0] *= [1.6, 1.6, 1.0]  # a bulge at the top
    copy.data.vertices.foreach_set("co", V.ravel())
    copy.data.update()
    e = sc.deformation_editing
    e.transfer_use_edit, e.transfer_edit_frame, e.transfer_edit_object = True, 4, copy
    diag = _diag(tgt)
    _live_on()
    shown = {}
    for f in (6, 2, 4):
        sc.frame_set(f)
        shown[f] = _evaluated(tgt)
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    plain = _expected_solver(sc, src, tgt)
    for f in (6, 2, 4):
        sc.frame_set(f)
        baked = _evaluated(tgt)
        assert np.abs(baked - shown[f]).max() <= 1e-6 * diag
    # and the edit made a difference
    assert np.abs(shown[4] - plain.transfer(_evaluated(src)) - _own_offsets(tgt)).max() > 0.01 * diag


# -------------------------------------------------------------------------------- render
def _render_setup(sc, src, tmp_path):
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    sc.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (16, 0, 2.5), (np.pi / 2, 0, np.pi / 2)  # looking along -x
    cam.data.type, cam.data.ortho_scale = 'ORTHO', 12
    sc.camera = cam
    sc.render.engine = 'CYCLES'
    sc.cycles.samples = 1
    sc.cycles.device = 'CPU'
    sc.render.resolution_x = sc.render.resolution_y = 48
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = True
    sc.render.image_settings.file_format = 'PNG'
    sc.frame_start, sc.frame_end, sc.frame_step = 1, 8, 7


def _render(sc, prefix):
    """Render the animation (frames 1 and 8); returns {frame: RGBA pixels}."""
    sc.render.filepath = prefix
    bpy.ops.render.render(animation=True)
    out = {}
    for f in (1, 8):
        img = bpy.data.images.load(f"{prefix}{f:04d}.png")
        px = np.empty(len(img.pixels), dtype=np.float32)
        img.pixels.foreach_get(px)
        bpy.data.images.remove(img)
        out[f] = px
    return out


def test_render_of_an_animation_shows_the_live_pose_of_every_frame(tmp_path):
    """The animation render calls frame_change_post with the render depsgraph on every frame: the
    live pose is rendered, pixel for pixel what the baked shape keys render."""
    S.reset()
    src, arm, tgt = _pair("R", 0.0, own_keys=False)
    sc = bpy.context.scene
    _render_setup(sc, src, tmp_path)
    src.visible_camera = False             # the source stays in the render, unseen
    _live_on()
    live_px = _render(sc, str(tmp_path / "live_"))
    assert not any(level == 'ERROR' for level, _ in live.messages)
    assert np.abs(live_px[1] - live_px[8]).max() > 0.5      # the pose changed between the frames
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}   # Bake
    baked_px = _render(sc, str(tmp_path / "baked_"))
    for f in (1, 8):
        assert np.abs(live_px[f] - baked_px[f]).max() <= 1e-3
    S.reset()


def test_render_refuses_clearly_when_the_source_is_disabled_in_renders(tmp_path):
    S.reset()
    src, arm, tgt = _pair("R", 0.0, own_keys=False)
    sc = bpy.context.scene
    _render_setup(sc, src, tmp_path)
    src.hide_render = True                 # the render depsgraph would not deform the source
    sc.frame_set(4)
    _live_on()
    kb = tgt.data.shape_keys.key_blocks[live.KEY_NAME]
    shown = np.empty(3 * len(kb.data), dtype=np.float32)
    kb.data.foreach_get("co", shown)
    live.messages.clear()
    sc.render.filepath = str(tmp_path / "hidden_")
    bpy.ops.render.render(animation=True)
    errors = [m for level, m in live.messages if level == 'ERROR']
    assert len(errors) == 1 and "disabled in renders" in errors[0] and "Bake" in errors[0]
    assert live.is_live(tgt)               # the viewport preview goes on
    sc.frame_set(4)
    after = np.empty_like(shown)
    kb.data.foreach_get("co", after)
    assert np.array_equal(after, shown)
    S.reset()


def test_transfer_panel_shows_live_toggle_bake_and_status(scene):
    from deformation_transfer import panels
    sc, src, arm, tgt = scene
    log = []

    class Layout:
        def __getattr__(self, name):
            if name in ("prop", "operator", "label"):
                def call(*args, **kw):
                    log.append((name, args, kw))
                    return type("Props", (), {})()
                return call
            return lambda *a, **k: Layout()

    def draw():
        log.clear()
        panels.DT_PT_transfer.draw(type("P", (), {"layout": Layout()})(), bpy.context)
        return {(a[0] if a else "", kw.get("text", "")): kw for k, a, kw in log if k == "operator"}, \
            [kw.get("text", "") for k, a, kw in log if k == "label"]
    ops, labels = draw()
    assert ops[("deformation_transfer.live", "Live")]["depress"] is False
    assert ("deformation_transfer.transfer", "Transfer") in ops
    _live_on()
    sc.frame_set(3)
    ops, labels = draw()
    assert ops[("deformation_transfer.live", "Live")]["depress"] is True
    assert ("deformation_transfer.transfer", "Bake") in ops
    assert any(t.startswith("Live: ") and "ms per frame" in t for t in labels)


def test_bake_to_a_point_cache_turns_live_off(scene, tmp_path):
    sc, src, arm, tgt = scene
    diag = _diag(tgt)
    _live_on()
    shown = {}
    for f in (2, 7):
        sc.frame_set(f)
        # the Mesh Cache modifier replaces the vertices: the target's own keys are not added on top
        shown[f] = _evaluated(tgt) - _own_offsets(tgt)
    s = sc.deformation_transfer
    s.output, s.cache_path = 'POINT_CACHE', str(tmp_path / "tgt.pc2")
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    assert not live.is_live(tgt) and live.entry_for(tgt) is None
    assert [kb.name for kb in tgt.data.shape_keys.key_blocks] == ["Basis", "Bulge"]
    assert tgt.modifiers[0].type == 'MESH_CACHE'
    for f in (2, 7):
        sc.frame_set(f)
        assert np.abs(_evaluated(tgt) - shown[f]).max() <= 1e-5 * diag


def test_renamed_target(scene):
    """The correspondence follows the objects, not their names (issue 10): renamed, named back or
    renamed for good, Live goes on showing the transferred pose; Live off then restores it."""
    sc, src, arm, tgt = scene
    solver = _expected_solver(sc, src, tgt)
    diag = _diag(tgt)
    before = _snapshot(tgt)
    _live_on()
    entry = live.entry_for(tgt)
    tgt.name = "Renamed"
    tgt.name = "ATgt"
    sc.frame_set(6)
    assert live.entry_for(tgt) is entry and entry.solves == 2
    assert np.abs(_evaluated(tgt) - solver.transfer(_evaluated(src)) - _own_offsets(tgt)).max() <= 1e-6 * diag
    n_messages = len(live.messages)
    tgt.name = "Renamed"
    sc.frame_set(7)
    assert live.is_live(tgt)
    assert not [m for m in live.messages[n_messages:] if m[0] == 'ERROR'], live.messages[n_messages:]
    assert np.abs(_evaluated(tgt) - solver.transfer(_evaluated(src)) - _own_offsets(tgt)).max() <= 1e-6 * diag
    tgt.name = "ATgt"
    live.stop(tgt)
    _restored(before, tgt)


def test_undo_of_a_pose_change_shows_the_restored_pose(scene):
    sc, src, arm, tgt = scene
    diag = _diag(tgt)
    sc.frame_set(5)
    _live_on()
    bpy.ops.ed.undo_push(message="Live")
    shown = _evaluated(tgt)
    arm.pose.bones["upper"].rotation_euler = (0.1, 0.9, 0.3)
    bpy.context.view_layer.update()
    posed = _evaluated(tgt)
    assert np.abs(posed - shown).max() > 0.01 * diag
    bpy.ops.ed.undo_push(message="pose")
    assert bpy.ops.ed.undo() == {'FINISHED'}
    tgt, src = bpy.data.objects["ATgt"], bpy.data.objects["ASrc"]
    assert live.is_live(tgt)
    assert np.abs(_evaluated(tgt) - shown).max() <= 1e-6 * diag
    assert bpy.ops.ed.redo() == {'FINISHED'}
    tgt = bpy.data.objects["ATgt"]
    assert np.abs(_evaluated(tgt) - posed).max() <= 1e-6 * diag


def test_a_new_fit_for_the_pair_is_picked_up(scene):
    sc, src, arm, tgt = scene
    _live_on()
    entry = live.entry_for(tgt)
    old_solver = entry.solver
    sc.deformation_transfer.markers.remove(0)
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    sc.frame_set(4)
    assert live.is_live(tgt) and entry.solver is not old_solver      # factorized again, still live
    solver = _expected_solver(sc, src, tgt)
    diag = _diag(tgt)
    assert np.abs(_evaluated(tgt) - solver.transfer(_evaluated(src)) - _own_offsets(tgt)).max() <= 1e-6 * diag
    # the copy in the mark follows: a reload uses the new fit
    assert float(storage.decode(tgt[live.MARK]["corr"]["meta"])["time"]) == \
        float(storage.load_meta(sc)["time"])


def test_a_source_shape_key_value_change_is_followed(scene):
    sc, src, arm, tgt = scene
    V = np.empty(3 * len(src.data.vertices), dtype=np.float32)
    src.data.vertices.foreach_get("co", V)
    src.shape_key_add(name="Basis", from_mix=False)
    fat = src.shape_key_add(name="Fat", from_mix=False)
    fat.data.foreach_set("co", (V.reshape(-1, 3) * [1.5, 1.5, 1.0]).ravel())
    fat.value = 0.0
    bpy.context.view_layer.update()
    _live_on()
    entry = live.entry_for(tgt)
    n = entry.solves
    before = _evaluated(tgt)
    fat.value = 0.8
    bpy.context.view_layer.update()
    assert entry.solves == n + 1
    assert np.abs(_evaluated(tgt) - before).max() > 0.01 * _diag(tgt)


def test_unregister_removes_the_handlers():
    handlers = [(name, fn) for name, fn in live._handlers()]
    assert all(fn in getattr(bpy.app.handlers, name) for name, fn in handlers)
    deformation_transfer.unregister()
    try:
        assert not any(fn in getattr(bpy.app.handlers, name) for name, fn in handlers)
        assert not live.entries()
    finally:
        deformation_transfer.register()
    assert all(getattr(bpy.app.handlers, name).count(fn) == 1 for name, fn in handlers)


def test_moving_the_source_object_is_followed_like_a_bake(scene):
    sc, src, arm, tgt = scene
    sc.frame_set(5)
    _live_on()
    entry = live.entry_for(tgt)
    src.location.z += 1.0
    src.rotation_euler.z += 0.4
    bpy.context.view_layer.update()
    solver = _expected_solver(sc, src, tgt)         # the reference as placed now (what Bake reads)
    diag = _diag(tgt)
    assert np.abs(_evaluated(tgt) - solver.transfer(_evaluated(src)) - _own_offsets(tgt)).max() <= 1e-6 * diag
    n = entry.solves
    arm.pose.bones["upper"].rotation_euler = (0.4, 0.0, 0.1)     # posing does not factorize again
    old = entry.solver
    bpy.context.view_layer.update()
    assert entry.solves == n + 1 and entry.solver is old


def test_jobs_stepping_through_frames_do_not_solve(scene):
    from deformation_transfer.blender import jobs
    sc, src, arm, tgt = scene
    sc.frame_set(3)
    _live_on()
    entry = live.entry_for(tgt)
    n = entry.solves
    X = jobs.run_sync(jobs.read_frames_stepwise(sc, bpy.context.view_layer, src, [1, 2, 5, 8], "source"))
    assert X.shape == (4, len(src.data.vertices), 3) and np.abs(X[0] - X[3]).max() > 0.1
    assert entry.solves == n and sc.frame_current == 3
    sc.frame_set(4)
    assert entry.solves == n + 1


def test_a_render_from_the_interface_needs_lock_interface(scene):
    """From the UI, frame_change_post runs in the render thread beside the viewport (Blender's
    handler docs: lock the interface); the refusal is decided per render frame."""
    sc, src, arm, tgt = scene
    _live_on()
    entry = live.entry_for(tgt)
    dg = bpy.context.evaluated_depsgraph_get()
    sc.render.use_lock_interface = False
    assert "Lock Interface" in live.render_refusal(sc, entry, dg, background=False)
    assert live.render_refusal(sc, entry, dg, background=True) == ""
    sc.render.use_lock_interface = True
    assert live.render_refusal(sc, entry, dg, background=False) == ""
    src.hide_viewport = True                 # not evaluated in this depsgraph: refused
    bpy.context.view_layer.update()
    assert "disabled in renders" in live.render_refusal(sc, entry, bpy.context.evaluated_depsgraph_get())


def test_the_targets_own_deforming_modifiers_apply_on_top(scene):
    sc, src, arm, tgt = scene
    smooth = tgt.modifiers.new("Smooth", 'SMOOTH')
    smooth.factor, smooth.iterations = 0.8, 3
    diag = _diag(tgt)
    _live_on()
    shown = {}
    for f in (2, 6):
        sc.frame_set(f)
        shown[f] = _evaluated(tgt)
        smooth.show_viewport = False
        raw = _evaluated(tgt)
        smooth.show_viewport = True
        assert np.abs(shown[f] - raw).max() > 1e-4 * diag      # the smoothing is visible on top
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}   # Bake: shape keys, then the stack
    for f in (2, 6):
        sc.frame_set(f)
        assert np.abs(_evaluated(tgt) - shown[f]).max() <= 1e-6 * diag
