"""Named shape-key transfer (issue 13) and several setups per .blend, headless through bpy."""
import os

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import _blender_scene as S  # noqa: E402
from _panel_draw import draw_panel  # noqa: E402

import deformation_transfer  # noqa: E402
from deformation_transfer.blender import jobs, setups, shapekey_transfer, storage  # noqa: E402

LONG = "Ä" * 31 + "x"  # 63 bytes in UTF-8, the longest shape-key name Blender keeps
assert len(LONG.encode()) == 63


pytestmark = pytest.mark.usefixtures("registered")  # the add-on, for the whole module (conftest)


# ------------------------------------------------------------------------------ scene helpers
def _co(kb):
    """Key coordinates read independently of the add-on (n, 3) float64."""
    return np.array([d.co[:] for d in kb.data], dtype=np.float64)


def _pose(obj, name):
    """What ``obj`` shows with key ``name`` alone at 1: basis + key - relative key (local)."""
    key = obj.data.shape_keys
    kb = key.key_blocks[name]
    return _co(key.reference_key) + _co(kb) - _co(kb.relative_key)


def _add_key(obj, name, fn, relative=None, smin=0.0, smax=1.0, value=0.0, interp='KEY_LINEAR', mute=False):
    key = obj.data.shape_keys
    kb = obj.shape_key_add(name=name, from_mix=False)
    base = _co(key.reference_key if relative is None else key.key_blocks[relative])
    kb.data.foreach_set("co", fn(base).astype(np.float32).ravel())
    if relative is not None:
        kb.relative_key = key.key_blocks[relative]
    kb.slider_max = 10.0
    kb.slider_min, kb.slider_max = smin, smax
    kb.value, kb.interpolation, kb.mute = value, interp, mute
    return kb


def _source_with_keys(name="Src", location=(1, 0, 0)):
    V, faces = S.tube(8, 10)
    src = S.mesh_object(name, V, faces, location=location, rotation=(0.2, 0, 0))
    src.shape_key_add(name="Basis", from_mix=False)
    _add_key(src, "Smile", lambda B: B * [1.3, 1.3, 1.0], smin=-0.5, smax=2.0, value=0.25)
    _add_key(src, "Jaw.Open", lambda B: B + np.c_[0.3 * np.sin(B[:, 2]), 0 * B[:, 2], 0 * B[:, 2]],
             interp='KEY_CARDINAL', mute=True)
    _add_key(src, "Brow Up ü", lambda B: B + [0.0, 0.0, 0.2] * (B[:, 2:3] > 2), value=0.5)
    _add_key(src, LONG, lambda B: B * [1.0, 0.8, 1.1])
    _add_key(src, "Smile Corrective", lambda B: B + [0.05, -0.1, 0.0] * (B[:, 2:3] / 4), relative="Smile")
    return src


def _identity_scene():
    S.reset()
    src = _source_with_keys()
    V, faces = S.tube(8, 10)
    tgt = S.mesh_object("Tgt", V, faces, location=(1, 3, 0.5), rotation=(0.2, 0, 0))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target, s.source_kind = src, tgt, 'SHAPE_KEYS'
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    return bpy.context.scene, src, tgt


def _fitted_scene():
    S.reset()
    src = _source_with_keys()
    V, _ = S.tube(8, 10)
    V2, f2 = S.tube(12, 15)
    tgt = S.mesh_object("Tgt", V2, f2, location=(4, 0, 0), rotation=(0, 0, 0.7), scale=(1.5, 1.5, 1.5))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target, s.source_kind = src, tgt, 'SHAPE_KEYS'
    for p in S.MARKER_POINTS:
        item = s.markers.add()
        item.source_vertex, item.target_vertex = S.near(V, p), S.near(V2, p)
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    return bpy.context.scene, src, tgt


def _transfer():
    return bpy.ops.deformation_transfer.transfer()


def _transfer_fails(match):
    """The operator reports one error line (bpy.ops raises it as RuntimeError headless)."""
    with pytest.raises(RuntimeError, match=match) as info:
        bpy.ops.deformation_transfer.transfer()
    assert "\n" not in str(info.value).strip()


def _state(obj):
    """Everything about the object's shape keys: {name: (data, relative, min, max, interp, mute, value)}."""
    key = obj.data.shape_keys
    if key is None:
        return {}
    return {kb.name: (_co(kb), kb.relative_key.name, kb.slider_min, kb.slider_max, kb.interpolation,
                      kb.mute, kb.value) for kb in key.key_blocks}


def _same_state(a, b):
    assert list(a) == list(b)
    for n in a:
        assert np.array_equal(a[n][0], b[n][0]), n
        assert a[n][1:] == b[n][1:], n


# ------------------------------------------------------------------------------ self-check
def test_identity_reproduces_every_key_with_names_ranges_and_relative_keys():
    scene, src, tgt = _identity_scene()
    assert _transfer() == {'FINISHED'}
    skey, tkey = src.data.shape_keys, tgt.data.shape_keys
    names = [kb.name for kb in skey.key_blocks][1:]
    assert [kb.name for kb in tkey.key_blocks][1:] == names
    diag = np.linalg.norm(np.ptp(_co(skey.reference_key), axis=0))
    for n in names:
        a, b = skey.key_blocks[n], tkey.key_blocks[n]
        assert (b.slider_min, b.slider_max, b.interpolation, b.mute) == \
               (a.slider_min, a.slider_max, a.interpolation, a.mute), n
        assert b.value == pytest.approx(a.value)
        assert b.relative_key.name == a.relative_key.name
        assert np.abs(_pose(tgt, n) - _pose(src, n)).max() < 2e-6 * diag, n
    assert tkey.key_blocks["Smile Corrective"].relative_key == tkey.key_blocks["Smile"]
    assert tkey.key_blocks["Smile"].slider_min == pytest.approx(-0.5)
    assert tkey.key_blocks[LONG].name == LONG
    # the mark names exactly the keys the add-on wrote
    assert sorted(shapekey_transfer.owned_keys(tgt)) == sorted(names)


def test_different_topology_equals_transferring_the_same_poses_as_frames():
    from deformation_transfer.correspondence import Correspondence
    from deformation_transfer.solver import TransferSolver
    scene, src, tgt = _fitted_scene()
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene, bpy.context.view_layer))
    order = res["order"]
    Ms, Mt = np.array(src.matrix_world), np.array(tgt.matrix_world)
    Vs = _co(src.data.shape_keys.reference_key) @ Ms[:3, :3].T + Ms[:3, 3]
    Vt = np.array([v.co[:] for v in tgt.data.vertices]) @ Mt[:3, :3].T + Mt[:3, 3]
    Fs = np.array([t.vertices[:] for t in src.data.loop_triangles])
    Ft = np.array([t.vertices[:] for t in tgt.data.loop_triangles])
    poses = np.stack([_pose(src, n) @ Ms[:3, :3].T + Ms[:3, 3] for n in order])
    corr = Correspondence.from_dict(storage.load(scene)[0])
    expected = TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                              source_map=corr.source_map(Vs, Vt)).transfer(poses)  # issue 12
    diag = np.linalg.norm(np.ptp(Vt, axis=0))
    assert np.abs(res["result_world"] - expected).max() <= 1e-9 * diag
    for i, n in enumerate(order):  # and the stored keys show it (float32)
        world = _pose(tgt, n) @ Mt[:3, :3].T + Mt[:3, 3]
        assert np.abs(world - expected[i]).max() <= 1e-5 * diag, n
        assert world.shape == (len(tgt.data.vertices), 3)


# ------------------------------------------------------------------------------ drivers
def _drive(src):
    ctrl = bpy.data.objects.new("Ctrl", None)
    bpy.context.scene.collection.objects.link(ctrl)
    key = src.data.shape_keys
    fc = key.key_blocks["Smile"].driver_add("value")
    v = fc.driver.variables.new()
    v.name, v.type = "x", 'TRANSFORMS'
    v.targets[0].id, v.targets[0].transform_type = ctrl, 'LOC_X'
    v.targets[0].transform_space = 'WORLD_SPACE'
    fc.driver.type, fc.driver.expression = 'SCRIPTED', "x * 0.5"
    fc2 = key.key_blocks["Smile Corrective"].driver_add("value")
    v = fc2.driver.variables.new()
    v.name, v.type = "s", 'SINGLE_PROP'
    v.targets[0].id_type, v.targets[0].id = 'KEY', key
    v.targets[0].data_path = 'key_blocks["Smile"].value'
    fc2.driver.type, fc2.driver.expression = 'SCRIPTED', "s * s"
    return ctrl


def test_drivers_are_copied_and_repointed_and_others_untouched():
    scene, src, tgt = _identity_scene()
    ctrl = _drive(src)
    # an unrelated driver of the user's on the target object
    other = bpy.data.objects.new("Other", None)
    scene.collection.objects.link(other)
    ufc = tgt.driver_add("location", 2)
    uv = ufc.driver.variables.new()
    uv.type, uv.targets[0].id, uv.targets[0].transform_type = 'TRANSFORMS', other, 'LOC_Y'
    ufc.driver.expression = "var + 1"
    assert _transfer() == {'FINISHED'}
    tkey, skey = tgt.data.shape_keys, src.data.shape_keys
    tfc = tkey.animation_data.drivers.find('key_blocks["Smile Corrective"].value')
    assert tfc.driver.variables["s"].targets[0].id == tkey  # re-pointed at the target's Key
    sm = tkey.animation_data.drivers.find('key_blocks["Smile"].value')
    assert sm.driver.variables["x"].targets[0].id == ctrl  # points elsewhere: kept
    assert sm.driver.expression == "x * 0.5"
    for x in (0.0, 0.4, 1.3, -0.6):
        ctrl.location.x = x
        bpy.context.view_layer.update()
        for n in ("Smile", "Smile Corrective"):
            assert tkey.key_blocks[n].value == pytest.approx(skey.key_blocks[n].value, abs=1e-6), (x, n)
        assert skey.key_blocks["Smile Corrective"].value == pytest.approx(
            min(max(x * 0.5, -0.5), 2.0) ** 2, abs=1e-5)
    # the user's own driver stays as it was
    ufc = tgt.animation_data.drivers.find("location", index=2)
    assert ufc.driver.expression == "var + 1" and ufc.driver.variables[0].targets[0].id == other
    # the source's drivers too
    assert skey.animation_data.drivers.find('key_blocks["Smile Corrective"].value'
                                            ).driver.variables["s"].targets[0].id == skey


# ------------------------------------------------------------------------------ re-run
def test_rerun_updates_own_keys_in_place_and_leaves_user_keys():
    from deformation_transfer.blender import animation
    scene, src, tgt = _identity_scene()
    tgt.shape_key_add(name="Basis", from_mix=False)
    user = _add_key(tgt, "Brow Up ü", lambda B: B * 2.0)          # the user's key of a chosen name
    mine = _add_key(tgt, "Bulge", lambda B: B * [1.2, 1.2, 1.0])  # an unrelated user key, animated
    mine.keyframe_insert("value", frame=20)
    user_co, mine_co = _co(user), _co(mine)
    assert _transfer() == {'FINISHED'}
    tkey = tgt.data.shape_keys
    assert np.array_equal(_co(tkey.key_blocks["Brow Up ü"]), user_co)
    res1 = jobs.run_sync(shapekey_transfer.transfer_job(scene))
    assert res1["skipped"] == ["Brow Up ü"]  # listed in the report
    assert any("Brow Up ü" in w for w in shapekey_transfer.warnings(res1))
    # the artist sets values and adds a driver on a transferred key
    tkey.key_blocks["Jaw.Open"].value = 0.7
    tkey.key_blocks["Jaw.Open"].keyframe_insert("value", frame=5)
    names_before = [kb.name for kb in tkey.key_blocks]
    # the source key changes shape; re-run updates it in place
    jaw = src.data.shape_keys.key_blocks["Jaw.Open"]
    jaw.data.foreach_set("co", (_co(jaw) * 1.1).astype(np.float32).ravel())
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
    assert "Brow Up ü" in res["skipped"] and res["created"] == []
    assert [kb.name for kb in tkey.key_blocks] == names_before
    assert tkey.key_blocks["Jaw.Open"].value == pytest.approx(0.7)
    paths = [fc.data_path for fc in animation.fcurve_collection(tkey, 'KEY', create=False).fcurves]
    assert 'key_blocks["Jaw.Open"].value' in paths and 'key_blocks["Bulge"].value' in paths
    diag = np.linalg.norm(np.ptp(_co(tkey.reference_key), axis=0))
    assert np.abs(_pose(tgt, "Jaw.Open") - _pose(src, "Jaw.Open")).max() < 2e-6 * diag
    assert np.array_equal(_co(tkey.key_blocks["Bulge"]), mine_co)
    assert np.array_equal(_co(tkey.key_blocks["Brow Up ü"]), user_co)
    # a renamed source key: a new target key, the old one left and reported
    jaw.name = "Jaw Open"
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
    assert res["created"] == ["Jaw Open"] and res["orphaned"] == ["Jaw.Open"]
    assert "Jaw.Open" in tkey.key_blocks and "Jaw Open" in tkey.key_blocks
    assert len(tkey.key_blocks) == len(names_before) + 1
    assert any("Jaw.Open" in w for w in shapekey_transfer.warnings(res))
    # Overwrite user keys replaces the user's key of that name (and then owns it)
    scene.deformation_transfer.shape_keys.overwrite_user_keys = True
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
    assert "Brow Up ü" in res["updated"] and not res["skipped"]
    assert np.abs(_pose(tgt, "Brow Up ü") - _pose(src, "Brow Up ü")).max() < 2e-6 * diag
    assert np.array_equal(_co(tkey.key_blocks["Bulge"]), mine_co)


def test_a_user_sculpt_on_an_owned_key_makes_it_the_users():
    scene, src, tgt = _identity_scene()
    assert _transfer() == {'FINISHED'}
    kb = tgt.data.shape_keys.key_blocks["Smile"]
    sculpt = (_co(kb) + 0.01).astype(np.float32)
    kb.data.foreach_set("co", sculpt.ravel())
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
    assert "Smile" in res["skipped"]
    assert np.array_equal(_co(kb), sculpt.astype(np.float64))


def test_key_list_choice_and_filter():
    scene, src, tgt = _identity_scene()
    s = scene.deformation_transfer
    assert bpy.ops.deformation_transfer.shape_keys_refresh() == {'FINISHED'}
    assert [k.name for k in s.shape_keys.choices] == [kb.name for kb in src.data.shape_keys.key_blocks][1:]
    assert bpy.ops.deformation_transfer.shape_keys_select(use=False) == {'FINISHED'}
    s.shape_keys.choices["Smile"].use = True
    s.shape_keys.key_filter = "smile"   # both Smile keys match; only Smile is checked
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
    assert res["order"] == ["Smile"]
    s.shape_keys.key_filter = ""
    bpy.ops.deformation_transfer.shape_keys_select(use=True)
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene, pattern="Jaw*, *ü"))
    assert res["order"] == ["Jaw.Open", "Brow Up ü"]


# ------------------------------------------------------------------------------ bad input
def test_no_shape_keys_is_a_clear_error_and_changes_nothing():
    S.reset()
    V, faces = S.tube(8, 10)
    src = S.mesh_object("Src", V, faces)
    tgt = S.mesh_object("Tgt", V, faces, location=(2, 0, 0))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target, s.source_kind = src, tgt, 'SHAPE_KEYS'
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    _transfer_fails("has no shape keys")
    with pytest.raises(ValueError, match="has no shape keys"):
        jobs.run_sync(shapekey_transfer.transfer_job(bpy.context.scene))
    assert tgt.data.shape_keys is None


@pytest.mark.parametrize("kind", ["self", "cycle"])
def test_self_relative_or_cycle_is_a_clear_error_and_changes_nothing(kind):
    scene, src, tgt = _identity_scene()
    assert _transfer() == {'FINISHED'}
    before = _state(tgt)
    key = src.data.shape_keys
    a, b = key.key_blocks["Smile"], key.key_blocks["Smile Corrective"]
    if kind == "self":
        a.relative_key = a
        match = "relative to itself"
    else:
        a.relative_key = b  # Smile -> Smile Corrective -> Smile
        match = "cycle"
    a.data.foreach_set("co", (_co(a) * 1.5).astype(np.float32).ravel())
    _transfer_fails(match)
    with pytest.raises(ValueError, match=match):
        jobs.run_sync(shapekey_transfer.transfer_job(scene))
    _same_state(before, _state(tgt))


def test_stale_correspondence_vertex_count_is_a_clear_error():
    import bmesh
    scene, src, tgt = _identity_scene()
    bm = bmesh.new()
    bm.from_mesh(src.data)
    bm.verts.new((9.0, 9.0, 9.0))
    bm.to_mesh(src.data)
    bm.free()
    assert len(src.data.shape_keys.key_blocks["Smile"].data) == len(src.data.vertices) == 83
    with pytest.raises(ValueError, match="(?i)stale correspondence.*vertex count"):
        jobs.run_sync(shapekey_transfer.transfer_job(scene))
    _transfer_fails("(?i)stale correspondence")
    assert tgt.data.shape_keys is None


def test_core_rejects_mismatched_vertex_counts():
    from deformation_transfer.solver.blendshapes import ShapeKeyError, key_poses
    with pytest.raises(ShapeKeyError, match="vertices"):
        key_poses(np.zeros((5, 3)), np.zeros((2, 4, 3)), np.zeros((2, 4, 3)))
    B = np.arange(15.0).reshape(5, 3)
    K = B[None] + 1.0
    assert np.array_equal(key_poses(B, K, K - 0.5), B[None] + 0.5)


# ------------------------------------------------------------------------------ setups
def test_transfer_all_three_setups_one_invalid():
    scene, src, tgt1 = _identity_scene()
    V, faces = S.tube(8, 10)
    tgt2 = S.mesh_object("Tgt2", V, faces, location=(1, -3, 0), rotation=(0.2, 0, 0))
    tgt3 = S.mesh_object("Tgt3", V, faces, location=(1, 6, 0), rotation=(0.2, 0, 0))
    setups.ensure_list(scene)
    col = setups.items(scene)
    col[0].name = "Hero"
    assert bpy.ops.deformation_transfer.setup_add(duplicate=True) == {'FINISHED'}
    s = scene.deformation_transfer
    s.target = tgt2
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    col[1].name = "Sidekick"
    assert bpy.ops.deformation_transfer.setup_add(duplicate=True) == {'FINISHED'}
    s.target = tgt3
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    col[2].name = "Gone"
    setups.activate(scene, 0)
    assert s.target == tgt1 and col[1].state.target == tgt2
    bpy.data.objects.remove(tgt3)
    res = jobs.run_sync(setups.transfer_all_job(scene, bpy.context.view_layer))
    assert [n for n, _ in res["done"]] == ["Hero", "Sidekick"]
    assert [n for n, _ in res["failed"]] == ["Gone"] and "target" in res["failed"][0][1]
    for t in (tgt1, tgt2):
        for n in ("Smile", LONG, "Smile Corrective"):
            assert np.abs(_pose(t, n) - _pose(src, n)).max() < 1e-5
    assert scene.deformation_transfer_setup_index == 0 and s.target == tgt1  # active restored
    # the operator: one call (one undo step) for all of them
    assert bpy.ops.deformation_transfer.transfer_all() == {'FINISHED'}
    from deformation_transfer.operators.setups import DT_OT_transfer_all
    assert DT_OT_transfer_all.bl_options == {'REGISTER', 'UNDO'}


def test_switching_setups_swaps_state_and_correspondence():
    scene, src, tgt = _fitted_scene()
    s = scene.deformation_transfer
    n_markers = len(s.markers)
    corr_before = storage.load(scene)[0]["pairs"].copy()
    assert bpy.ops.deformation_transfer.setup_add() == {'FINISHED'}   # a new, empty setup
    assert s.source is None and len(s.markers) == 0 and not storage.has_correspondence(scene)
    scene.deformation_transfer_setup_index = 0                        # as the list's click does
    assert s.source == src and s.target == tgt and len(s.markers) == n_markers
    assert s.source_kind == 'SHAPE_KEYS'
    assert np.array_equal(storage.load(scene)[0]["pairs"], corr_before)
    assert bpy.ops.deformation_transfer.setup_remove() == {'FINISHED'}
    assert len(setups.items(scene)) == 1 and s.source is None
    assert bpy.ops.deformation_transfer.setup_remove.poll() is False


def test_old_layout_file_opens_with_its_setup_and_save_reload_rerun_is_identical(tmp_path):
    scene, src, tgt = _fitted_scene()
    assert _transfer() == {'FINISHED'}
    path = str(tmp_path / "old.blend")
    # the layout of a file made before the setup list existed: save without its properties
    from deformation_transfer.blender import properties
    listed = [(name, prop) for name, prop in properties.scene_properties()
              if name in (setups.SETUPS, setups.INDEX, setups.LOADED)]
    for name, _prop in listed:
        delattr(bpy.types.Scene, name)
    try:
        bpy.ops.wm.save_as_mainfile(filepath=path)
    finally:
        for name, prop in listed:
            setattr(bpy.types.Scene, name, prop)
    before = _state(tgt)
    bpy.ops.wm.open_mainfile(filepath=path)
    scene = bpy.context.scene
    s = scene.deformation_transfer
    assert s.source.name == "Src" and s.target.name == "Tgt" and s.source_kind == 'SHAPE_KEYS'
    assert len(s.markers) == len(S.MARKER_POINTS) and len(setups.items(scene)) == 0
    tgt = bpy.data.objects["Tgt"]
    _same_state(before, _state(tgt))
    assert _transfer() == {'FINISHED'}                 # re-run after reload: identical
    _same_state(before, _state(tgt))
    setups.ensure_list(scene)                          # the first Add keeps it as setup 1
    assert setups.items(scene)[0].state.target == tgt
    assert setups.items(scene)[0].name == "Src -> Tgt"
    path2 = str(tmp_path / "new.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path2)
    bpy.ops.wm.open_mainfile(filepath=path2)
    scene = bpy.context.scene
    assert len(setups.items(scene)) == 1 and storage.has_correspondence(setups.items(scene)[0])
    assert _transfer() == {'FINISHED'}
    _same_state(before, _state(bpy.data.objects["Tgt"]))


# ------------------------------------------------------------------------------ headless
def _cli(argv):
    import io

    from deformation_transfer.frontends.headless import commands as blender_cli
    out, err = io.StringIO(), io.StringIO()
    code = blender_cli.main(argv, stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def test_headless_shape_keys_setup_and_all(tmp_path):
    import json
    scene, src, tgt = _identity_scene()
    path = str(tmp_path / "f.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    code, out, err = _cli(["transfer", "--blend", path, "--source", "Src", "--target", "Tgt",
                           "--shape-keys", "--keys", "Smile*", "--save", "--json", "-q"])
    assert code == 0, err
    res = json.loads(out)
    assert res["created"] == ["Smile", "Smile Corrective"]
    bpy.ops.wm.open_mainfile(filepath=path)
    tgt = bpy.data.objects["Tgt"]
    assert [kb.name for kb in tgt.data.shape_keys.key_blocks] == ["Basis", "Smile", "Smile Corrective"]
    assert np.abs(_pose(tgt, "Smile Corrective") - _pose(bpy.data.objects["Src"], "Smile Corrective")).max() < 1e-5
    # stored setups: a second one onto a copy, a third whose target is then deleted
    scene = bpy.context.scene
    V, faces = S.tube(8, 10)
    t2 = S.mesh_object("Tgt2", V, faces, location=(1, -3, 0), rotation=(0.2, 0, 0))
    t3 = S.mesh_object("Tgt3", V, faces, location=(1, -6, 0), rotation=(0.2, 0, 0))
    setups.ensure_list(scene)
    for name, t in (("Second", t2), ("Third", t3)):
        setups.add(scene, duplicate=True)
        scene.deformation_transfer.target = t
        bpy.ops.deformation_transfer.identity_correspondence()
        setups.items(scene)[len(setups.items(scene)) - 1].name = name
    setups.activate(scene, 0)
    bpy.data.objects.remove(t3)
    bpy.ops.wm.save_as_mainfile(filepath=path)
    code, out, err = _cli(["transfer", "--blend", path, "--setup", "Second", "--keys", "Jaw", "--save", "-q"])
    assert code == 0, err
    bpy.ops.wm.open_mainfile(filepath=path)
    assert [kb.name for kb in bpy.data.objects["Tgt2"].data.shape_keys.key_blocks] == ["Basis", "Jaw.Open"]
    assert bpy.context.scene.deformation_transfer.target.name == "Tgt"  # the file's active setup kept
    code, out, err = _cli(["transfer", "--blend", path, "--all", "--save", "--json", "-q"])
    assert code == 0, err
    res = json.loads(out)
    assert res["setups_done"] == ["Src -> Tgt", "Second"] and res["failed"][0]["setup"] == "Third"
    assert "setup 'Third' not done" in err
    bpy.ops.wm.open_mainfile(filepath=path)
    assert len(bpy.data.objects["Tgt2"].data.shape_keys.key_blocks) == 6
    # bad input: one line, exit 2, file unchanged
    mtime = os.path.getmtime(path)
    for argv, match in ((["--setup", "Nope", "--save"], "no such setup"),
                        (["--source", "Src", "--target", "Tgt", "--shape-keys", "--keys", "zzz", "--save"],
                         "No shape key"),
                        (["--source", "Tgt2", "--target", "Tgt", "--shape-keys", "--save"],  # a new pair
                         "No correspondence yet")):
        code, out, err = _cli(["transfer", "--blend", path] + argv + ["-q"])
        assert code == 2 and err.count("\n") == 1 and match in err and "error:" in err, (argv, err)
    assert os.path.getmtime(path) == mtime


# ------------------------------------------------------------------------------ panels
def _draw(cls):
    return draw_panel(cls, bpy.context)


def test_panels_show_the_key_list_and_the_setups():
    from deformation_transfer import panels
    from deformation_transfer.panels import setups as psetups
    scene, src, tgt = _identity_scene()
    names = lambda log, kind: [a[0] if kind == "operator" else a[1] for k, a, _ in log if k == kind]  # noqa: E731
    log = _draw(panels.DT_PT_objects)
    assert "source_kind" in names(log, "prop") and "frame_start" not in names(log, "prop")
    assert "deformation_transfer.shape_keys_refresh" in names(log, "operator")
    bpy.ops.deformation_transfer.shape_keys_refresh()
    log = _draw(panels.DT_PT_objects)
    assert any(k == "template_list" and a[0] == "DT_UL_shape_keys" for k, a, _ in log)
    assert {"key_filter", "overwrite_user_keys"} <= set(names(log, "prop"))
    assert "output" not in names(_draw(panels.DT_PT_transfer), "prop")
    scene.deformation_transfer.source_kind = 'ANIMATION'
    assert "frame_start" in names(_draw(panels.DT_PT_objects), "prop")
    log = _draw(psetups.DT_PT_setups)
    assert {"deformation_transfer.setup_add", "deformation_transfer.transfer_all"} <= set(names(log, "operator"))
    setups.ensure_list(scene)
    assert any(k == "template_list" and a[0] == "DT_UL_setups" for k, a, _ in _draw(psetups.DT_PT_setups))
    # the list's filter uses the same matching as the job
    ul = type("U", (), {"bitflag_filter_item": 1 << 30})()  # UIList cannot be made outside a window
    opts = scene.deformation_transfer.shape_keys
    opts.key_filter = "jaw, ü"
    flags, _ = psetups.DT_UL_shape_keys.filter_items(ul, bpy.context, opts, "choices")
    shown = [c.name for c, f in zip(opts.choices, flags) if f]
    assert shown == ["Jaw.Open", "Brow Up ü"]


def test_keys_equal_the_animation_path_showing_one_key_per_frame():
    """The same poses through the frame transfer: frame i shows key i alone at 1 (evaluated by
    Blender itself, float32); the DT keys equal the named keys to float32 round-off."""
    from deformation_transfer.blender import pipeline
    scene, src, tgt = _fitted_scene()
    key = src.data.shape_keys
    for kb in key.key_blocks:
        kb.mute = False
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene, bpy.context.view_layer))
    order = res["order"]
    for kb in key.key_blocks[1:]:
        for f in range(1, len(order) + 1):
            kb.value = 1.0 if order[f - 1] == kb.name else 0.0
            kb.keyframe_insert("value", frame=f)
    s = scene.deformation_transfer
    s.source_kind, s.use_scene_range, s.frame_start, s.frame_end = 'ANIMATION', False, 1, len(order)
    anim = jobs.run_sync(pipeline.transfer_job(scene, bpy.context.view_layer))
    diag = np.linalg.norm(np.ptp(res["result_world"][0], axis=0))
    assert np.abs(pipeline.world_frames(anim, tgt) - res["result_world"]).max() <= 1e-5 * diag


def _three_setups():
    scene, src, tgt1 = _identity_scene()
    V, faces = S.tube(8, 10)
    targets = [tgt1]
    setups.ensure_list(scene)
    for i in (2, 3):
        t = S.mesh_object(f"Tgt{i}", V, faces, location=(1, -3 * i, 0), rotation=(0.2, 0, 0))
        setups.add(scene, duplicate=True)
        scene.deformation_transfer.target = t
        assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
        targets.append(t)
    setups.activate(scene, 1)
    return scene, src, targets


def test_transfer_all_one_progress_bar_and_modal_cancel_keeps_the_active_setup():
    from deformation_transfer.operators.setups import DT_OT_transfer_all
    scene, src, targets = _three_setups()
    seen = []
    res = jobs.run_sync(setups.transfer_all_job(scene), report=lambda f, m: seen.append(f))
    assert len(res["done"]) == 3 and not res["failed"]
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0) and seen[0] < 0.34
    assert scene.deformation_transfer.target == targets[1]
    # modal: Esc right after the first setup is done (deterministic: pressed by the done hook);
    # the first stays done, nothing else is written, the active setup is back
    for t in targets:
        t.shape_key_clear()

    class Done(list):
        def append(self, name):
            super().append(name)
            runner.cancel()
    done = Done()
    runner = jobs.ModalRunner(setups.transfer_all_job(scene, bpy.context.view_layer, done=done))
    out = None
    while out is None:
        out = runner.tick(budget_s=0.0)
    assert out == ('CANCELLED', None)
    assert done == [setups.items(scene)[0].name]
    assert targets[0].data.shape_keys is not None and targets[1].data.shape_keys is None
    assert scene.deformation_transfer.target == targets[1] and scene.deformation_transfer_setup_index == 1
    # the operator's report names every setup that failed
    msgs = DT_OT_transfer_all.warnings(None, None, {"done": [], "failed": [("Gone", "No target object is set")]})
    assert msgs == ["Setup 'Gone' not done: No target object is set"]


def test_modal_cancel_of_a_shape_key_transfer_changes_nothing():
    scene, src, tgt = _identity_scene()
    runner = jobs.ModalRunner(shapekey_transfer.transfer_job(scene, bpy.context.view_layer))
    assert runner.tick(budget_s=0.0) is None  # the keys are read
    assert runner.tick(budget_s=0.0) is None  # the solve started in its thread
    runner.cancel()                            # Esc (whether or not the thread has finished)
    out = None
    while out is None:
        out = runner.tick()
    assert out == ('CANCELLED', None) and tgt.data.shape_keys is None


def _evaluated_local(obj):
    dg = bpy.context.evaluated_depsgraph_get()
    me = obj.evaluated_get(dg).to_mesh()
    V = np.array([v.co[:] for v in me.vertices])
    obj.evaluated_get(dg).to_mesh_clear()
    return V


def test_vertex_group_of_a_key_is_baked_into_the_pose_and_frame_reference_is_refused():
    scene, src, tgt = _identity_scene()
    g = src.vertex_groups.new(name="L")
    V = _co(src.data.shape_keys.reference_key)
    g.add([i for i in range(len(V)) if V[i, 0] > 0], 1.0, 'REPLACE')
    g.add([i for i in range(len(V)) if V[i, 0] <= 0 and V[i, 2] > 2], 0.25, 'REPLACE')
    key = src.data.shape_keys
    key.key_blocks["Smile"].vertex_group = "L"
    assert _transfer() == {'FINISHED'}
    tkey = tgt.data.shape_keys
    assert tkey.key_blocks["Smile"].vertex_group == ""
    for obj in (src, tgt):  # what Blender shows with Smile alone at 1
        for kb in obj.data.shape_keys.key_blocks[1:]:
            kb.value = 1.0 if kb.name == "Smile" else 0.0
            kb.driver_remove("value")
    bpy.context.view_layer.update()
    shown_src, shown_tgt = _evaluated_local(src), _evaluated_local(tgt)
    assert np.abs(shown_src - V).max() > 0.1  # the key does something, only where weighted
    assert np.abs(shown_src - V)[(V[:, 0] <= 0) & (V[:, 2] <= 2)].max() == 0.0
    assert np.abs(shown_tgt - shown_src).max() < 2e-5
    # a frame reference cannot be the source reference of shape keys
    scene.deformation_transfer.source_reference = 'FRAME'
    _transfer_fails("Undeformed mesh")


def test_transfer_all_runs_each_setup_by_its_source_kind():
    from deformation_transfer.blender import shapekeys
    scene, src, targets = _three_setups()
    kb = src.data.shape_keys.key_blocks["Smile"]
    for f, v in ((1, 0.0), (3, 1.0)):
        kb.value = v
        kb.keyframe_insert("value", frame=f)
    setups.activate(scene, 1)
    s = scene.deformation_transfer
    s.source_kind, s.use_scene_range, s.frame_start, s.frame_end = 'ANIMATION', False, 1, 3
    setups.activate(scene, 0)
    res = jobs.run_sync(setups.transfer_all_job(scene))
    assert len(res["done"]) == 3
    assert [k.name for k in shapekeys.transfer_keys(targets[1])] == ["DT 0001", "DT 0002", "DT 0003"]
    assert "Smile" not in targets[1].data.shape_keys.key_blocks
    for t in (targets[0], targets[2]):
        assert "Smile" in t.data.shape_keys.key_blocks and not shapekeys.transfer_keys(t)
    assert setups.items(scene)[1].state.source_kind == 'ANIMATION' and s.source_kind == 'SHAPE_KEYS'
    # DT 0003 is the source as Blender shows it at frame 3 (same shape, identity correspondence)
    shown = S.evaluated_local(src, 3)
    dt3 = _co(targets[1].data.shape_keys.key_blocks["DT 0003"])
    assert np.abs(shown - _co(src.data.shape_keys.reference_key)).max() > 0.1
    assert np.abs(dt3 - shown).max() < 1e-5


def test_relative_key_not_chosen_must_exist_on_the_target():
    scene, src, tgt = _identity_scene()
    with pytest.raises(ValueError, match="relative to 'Smile'.*choose 'Smile' too"):
        jobs.run_sync(shapekey_transfer.transfer_job(scene, pattern="*Corrective"))
    assert tgt.data.shape_keys is None
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene, pattern="Smile"))  # both Smile keys
    assert res["order"] == ["Smile", "Smile Corrective"]
    res = jobs.run_sync(shapekey_transfer.transfer_job(scene, pattern="*Corrective"))
    assert res["updated"] == ["Smile Corrective"]
    tk = tgt.data.shape_keys.key_blocks
    assert tk["Smile Corrective"].relative_key == tk["Smile"]
    assert np.abs(_pose(tgt, "Smile Corrective") - _pose(src, "Smile Corrective")).max() < 1e-5


def test_driver_on_a_unicode_63_byte_key_driven_by_a_dotted_name():
    scene, src, tgt = _identity_scene()
    ctrl = bpy.data.objects.new("ctrl.face ü", None)
    scene.collection.objects.link(ctrl)
    ctrl["jaw.open"] = 0.0
    fc = src.data.shape_keys.key_blocks[LONG].driver_add("value")
    v = fc.driver.variables.new()
    v.name, v.type = "j", 'SINGLE_PROP'
    v.targets[0].id, v.targets[0].data_path = ctrl, '["jaw.open"]'
    fc.driver.type, fc.driver.expression = 'SCRIPTED', "j"
    assert _transfer() == {'FINISHED'}
    for x in (0.2, 0.9, 0.0):
        ctrl["jaw.open"] = x
        ctrl.update_tag()
        bpy.context.view_layer.update()
        assert tgt.data.shape_keys.key_blocks[LONG].value == pytest.approx(x, abs=1e-6)
        assert src.data.shape_keys.key_blocks[LONG].value == pytest.approx(x, abs=1e-6)


def test_headless_json_out(tmp_path):
    import json

    from deformation_transfer.frontends import cli
    if not hasattr(cli, "check_json_out"):
        pytest.skip("this cli has no --json-out")
    scene, src, tgt = _identity_scene()
    path = str(tmp_path / "f.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    out = tmp_path / "r.json"
    code, _, err = _cli(["transfer", "--blend", path, "--source", "Src", "--target", "Tgt",
                         "--shape-keys", "--save", "--json-out", str(out), "-q"])
    assert code == 0, err
    assert json.loads(out.read_text())["created"][0] == "Smile"


def test_headless_shape_keys_in_a_file_with_setups_adds_a_setup_for_a_new_pair(tmp_path):
    scene, src, tgt = _identity_scene()
    V, faces = S.tube(8, 10)
    S.mesh_object("Hero", V, faces, location=(1, 9, 0), rotation=(0.2, 0, 0))
    setups.ensure_list(scene)
    path = str(tmp_path / "f.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    code, out, err = _cli(["transfer", "--blend", path, "--source", "Src", "--target", "Hero",
                           "--shape-keys", "--correspondence", "identity", "--save", "-q"])
    assert code == 0, err
    bpy.ops.wm.open_mainfile(filepath=path)
    scene = bpy.context.scene
    col = setups.items(scene)
    assert [it.state.target.name for it in col] == ["Tgt", "Hero"]
    assert scene.deformation_transfer.target.name == "Tgt" and scene.deformation_transfer_setup_index == 0
    assert storage.load(scene)[1]["target"] == "Tgt"            # the active setup's correspondence
    assert len(bpy.data.objects["Hero"].data.shape_keys.key_blocks) == 6
