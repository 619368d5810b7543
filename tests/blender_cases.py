"""Issue 10's Blender cases ("never lose the artist's work"), driven through the operators'
``bl_idname``s and checked with a snapshot of the user's data (tests/_blender_snapshot.py).

Each ``case_*`` takes an :class:`Env` that names the add-on package to test, so the same cases run

* in-process from the source tree (tests/test_blender_data_safety.py, one pytest test per case), and
* against the *installed zip* in a child process (this file as a script, run by the same test file):

      python -P tests/blender_cases.py -- EXTENSION.zip     (BLENDER_USER_RESOURCES=<temp dir>)

  which installs the zip with Blender's installer, runs every case, prints ``CASE <name> PASS`` or
  ``CASE <name> FAIL: <why>`` per case and ``BLENDER CASES <passed>/<total>`` at the end.
"""
from __future__ import annotations

import importlib
import io
import os
import shutil
import sys
import tempfile
import traceback

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _blender_scene as S  # noqa: E402
import _blender_snapshot as snap  # noqa: E402


class Env:
    """What a case needs: the add-on package (``pkg``), a fresh temporary folder, a scene reset."""

    def __init__(self, pkg, tmp, reset=None):
        self.pkg, self.tmp = pkg, str(tmp)
        self._reset = reset or S.reset

    def mod(self, name):
        return importlib.import_module(f"{self.pkg}.{name}")

    def reset(self):
        self._reset()


# ------------------------------------------------------------------------------------------ helpers
def run_op(name, **kw):
    """Run ``bpy.ops.deformation_transfer.<name>(**kw)``; returns ``(result, error line or None,
    everything it printed)`` (reports are printed by Blender's C code: captured at the fd level)."""
    import ctypes

    import bpy
    op = getattr(bpy.ops.deformation_transfer, name)
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    libc.fflush(None)
    with tempfile.TemporaryFile() as tf:
        saved = os.dup(1), os.dup(2)
        os.dup2(tf.fileno(), 1)
        os.dup2(tf.fileno(), 2)
        err = None
        py_out, old_streams = io.StringIO(), (sys.stdout, sys.stderr)
        sys.stdout = sys.stderr = py_out  # reports are written through Python's sys.stdout too
        try:
            try:
                res = op(**kw)
            except RuntimeError as exc:
                res, err = {'CANCELLED'}, str(exc).strip()
        finally:
            sys.stdout, sys.stderr = old_streams
            sys.stdout.flush()
            sys.stderr.flush()
            libc.fflush(None)
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
        tf.seek(0)
        text = tf.read().decode(errors="replace") + py_out.getvalue()
    return res, err, text + (err or "")


def refused(name, must_contain, folders=(), **kw):
    """The operator refuses with ONE error line containing ``must_contain`` (no traceback) and
    changes nothing (snapshot, files of ``folders`` included). Returns the message."""
    before = snap.snapshot(folders)
    res, err, text = run_op(name, **kw)
    assert res == {'CANCELLED'} and err is not None, f"{name} did not refuse: {res} {text[-500:]}"
    assert err.startswith("Error: "), err
    msg = err[len("Error: "):]
    assert "\n" not in msg and "Traceback" not in text, text
    for word in ([must_contain] if isinstance(must_contain, str) else must_contain):
        assert word in msg, f"'{word}' not in: {msg}"
    changed = snap.diff(before, snap.snapshot(folders))
    assert changed == [], f"{name} changed {changed}"
    return msg


def ok(name, **kw):
    res, err, text = run_op(name, **kw)
    assert res == {'FINISHED'}, f"{name}: {res} {text[-800:]}"
    return text


def rig_pair(env, frames=(1, 6), tgt_location=(3, 0, 0), tgt_scale=(1, 1, 1), around=8, along=10):
    """Source tube bent by a keyframed armature; a target tube of the same topology (other shape and
    placement); identity correspondence stored. Returns ``(scene, src, tgt)``."""
    import bpy
    env.reset()
    V, faces = S.tube(around, along)
    src = S.mesh_object("Src", V, faces, location=(1, 0, 0))
    S.bend_rig(src, frames=frames, angle=1.2)
    tgt = S.mesh_object("Tgt", V * [1.3, 0.8, 1.1], faces, location=tgt_location, scale=tgt_scale)
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    ok("identity_correspondence")
    return bpy.context.scene, src, tgt


def world(obj, frame):
    return S.evaluated_world(obj, frame)


def key_names(obj):
    key = obj.data.shape_keys
    return [kb.name for kb in key.key_blocks] if key is not None else []


def save_blend(env, name="shot.blend"):
    import bpy
    path = os.path.join(env.tmp, name)
    bpy.ops.wm.save_as_mainfile(filepath=path)
    return path


# ---------------------------------------------------------------------------- case 1: owned keys
def case_01_user_keys_never_touched(env):
    """A user key "DT 0500" outside the range and a user key "DT 0003" with its own F-curve survive
    two transfers; the clash is reported and the add-on's key for frame 3 gets another name."""
    import bpy
    scene, src, tgt = rig_pair(env)
    tgt.shape_key_add(name="Basis", from_mix=False)
    V = np.array([v.co[:] for v in tgt.data.vertices])
    for name, off in (("DT 0500", 0.3), ("DT 0003", 0.2)):
        kb = tgt.shape_key_add(name=name, from_mix=False)
        kb.data.foreach_set("co", (V + off).astype(np.float32).ravel())
        kb.value = 0.0
    k3 = tgt.data.shape_keys.key_blocks["DT 0003"]
    k3.value = 0.25
    k3.keyframe_insert("value", frame=40)
    users = {p: v for p, v in snap.snapshot().items()}
    text = ok("transfer")
    assert "did not make" in text and "DT 0003" in text, text[-600:]
    names = key_names(tgt)
    assert "DT 0500" in names and "DT 0003" in names
    owned = [kb.name for kb in env.mod("blender.shapekeys").transfer_keys(tgt)]
    assert len(owned) == 6 and "DT 0500" not in owned and "DT 0003" not in owned, owned
    assert "DT 0001" in owned and "DT 0006" in owned and any(n.startswith("DT 0003.") for n in owned)
    ok("transfer")  # the rerun replaces only its own keys
    key = tgt.data.shape_keys
    after = snap.snapshot()
    for name, off in (("DT 0500", 0.3), ("DT 0003", 0.2)):
        co = np.empty(len(V) * 3, np.float32)
        key.key_blocks[name].data.foreach_get("co", co)
        np.testing.assert_allclose(co.reshape(-1, 3), V + off, atol=1e-6)
    curves = snap.action_curves(key.animation_data.action)
    user_curve = [c['key_blocks["DT 0003"].value[0]'] for c in curves.values() if 'key_blocks["DT 0003"].value[0]' in c]
    assert user_curve and user_curve[0][0] == [40.0, 0.25], user_curve
    assert len(env.mod("blender.shapekeys").transfer_keys(tgt)) == 6
    assert after[f"objects/{src.name}/modifiers"] == users[f"objects/{src.name}/modifiers"]
    # the user sculpts one of the add-on's keys: it becomes the user's and is kept
    kb = env.mod("blender.shapekeys").transfer_keys(tgt)[0]
    co = np.empty(len(V) * 3, np.float32)
    kb.data.foreach_get("co", co)
    kb.data.foreach_set("co", co + np.float32(0.01))
    sculpted = kb.name
    ok("transfer")
    assert sculpted in key_names(tgt) and sculpted not in [k.name for k in
                                                           env.mod("blender.shapekeys").transfer_keys(tgt)]
    assert bpy.context.scene == scene


def case_01b_keys_of_older_versions_are_adopted_exactly(env):
    """A file from before the mark: its DT keys (value curve in group "DT", keyed 0/1/0 constant)
    are replaced; user keys named like them, without that curve, are kept."""
    import bpy
    scene, src, tgt = rig_pair(env)
    tgt.shape_key_add(name="Basis", from_mix=False)
    animation = env.mod("blender.animation")
    old = []
    for i, f in enumerate((1, 2, 3)):  # what the old writer made: "DT 0001".. keyed around frame f
        kb = tgt.shape_key_add(name=f"DT {i + 1:04d}", from_mix=False)
        old.append(kb.name)
    container = animation.fcurve_collection(tgt.data.shape_keys, 'KEY', create=True)
    for name, f in zip(old, (1, 2, 3)):
        fc = animation.new_fcurve(container, f'key_blocks["{name}"].value', 0, "DT")
        animation.set_keyframes(fc, [f - 1, f, f + 1], [0.0, 1.0, 0.0], 'CONSTANT')
    user = tgt.shape_key_add(name="DT 0500", from_mix=False)
    mine = tgt.shape_key_add(name="DT 0007", from_mix=False)
    mine.value = 0.5
    mine.keyframe_insert("value", frame=7)
    text = ok("transfer")
    assert "did not make" not in text, text[-500:]
    names = key_names(tgt)
    assert names[:1] == ["Basis"] and "DT 0500" in names and "DT 0007" in names, names
    owned = sorted(kb.name for kb in env.mod("blender.shapekeys").transfer_keys(tgt))
    assert owned == [f"DT {f:04d}" for f in range(1, 7)], owned
    assert len(names) == 1 + 6 + 2, names
    assert user.name == "DT 0500" and mine.name == "DT 0007"
    assert bpy.context.scene == scene


# ------------------------------------------------------------------------- case 2: owned modifier
def case_02_user_modifier_named_like_ours(env):
    """A user modifier "DT Point Cache" (not a Mesh Cache) survives both outputs; the add-on's own
    Mesh Cache is found by its mark (also after a rename) and the warning names it."""
    scene, src, tgt = rig_pair(env)
    s = scene.deformation_transfer
    user = tgt.modifiers.new("DT Point Cache", 'WEIGHTED_NORMAL')
    ok("transfer")
    assert "DT Point Cache" in tgt.modifiers and tgt.modifiers["DT Point Cache"].type == 'WEIGHTED_NORMAL'
    s.output, s.cache_path = 'POINT_CACHE', os.path.join(env.tmp, "t.pc2")
    text = ok("transfer")
    pc = env.mod("blender.safety").owned_modifier(tgt)
    assert pc is not None and pc.type == 'MESH_CACHE' and pc != user and pc.name != "DT Point Cache"
    assert f"'{pc.name}'" in text, text[-600:]
    n_mods = len(tgt.modifiers)
    pc.name = "My cache"  # the artist renames ours: still ours, reused
    ok("transfer")
    assert len(tgt.modifiers) == n_mods and env.mod("blender.safety").owned_modifier(tgt).name == "My cache"
    for f in (1, 4, 6):  # and it plays the transfer
        assert np.isfinite(world(tgt, f)).all()
    s.output = 'SHAPE_KEYS'
    ok("transfer")
    assert [m.name for m in tgt.modifiers] == ["DT Point Cache"] and tgt.modifiers[0].type == 'WEIGHTED_NORMAL'
    # a user Mesh Cache of the same name is not ours either
    tgt.modifiers.remove(tgt.modifiers[0])
    tgt.modifiers.new("DT Point Cache", 'MESH_CACHE')
    ok("transfer")
    assert [m.name for m in tgt.modifiers] == ["DT Point Cache"]
    assert "deforming modifiers (DT Point Cache)" in run_op("transfer")[2]


# --------------------------------------------------------------------------- case 3: linked data
def _write_library(env):
    """A library .blend holding a tube object "LibTgt" (its mesh "LibMesh") in collection "LibColl"."""
    import bpy
    env.reset()
    V, faces = S.tube(8, 10)
    ob = S.mesh_object("LibTgt", V * [1.3, 0.8, 1.1], faces, location=(3, 0, 0))
    ob.data.name = "LibMesh"
    coll = bpy.data.collections.new("LibColl")
    coll.objects.link(ob)
    path = os.path.join(env.tmp, "library.blend")
    bpy.data.libraries.write(path, {coll, ob, ob.data}, fake_user=True)
    return path


def _scene_with_linked(env, path, override):
    import bpy
    env.reset()
    with bpy.data.libraries.load(path, link=True) as (_src, dst):
        dst.collections = ["LibColl"]
    coll = bpy.data.collections["LibColl"]
    scene = bpy.context.scene
    if override:
        scene.collection.children.link(coll)
        coll.override_hierarchy_create(scene, bpy.context.view_layer)
        scene.collection.children.unlink(coll)
        tgt = next(o for o in bpy.data.objects if o.override_library is not None)
    else:
        tgt = coll.objects["LibTgt"]
        scene.collection.objects.link(tgt)
    V, faces = S.tube(8, 10)
    src = S.mesh_object("Src", V, faces, location=(1, 0, 0))
    S.bend_rig(src, frames=(1, 6), angle=1.2)
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    return scene, src, tgt


def case_03_linked_target_refused_override_supported(env):
    """Fit and Transfer refuse a linked target (make local / library override); a linked source is
    read; on a library override shape keys are refused (its mesh stays linked), a point cache works
    and survives save and reload."""
    import bpy
    path = _write_library(env)
    scene, src, tgt = _scene_with_linked(env, path, override=False)
    assert tgt.library is not None
    for op in ("identity_correspondence", "fit", "transfer"):
        refused(op, ["linked", "make it local", "library override"])
    # a linked SOURCE is fine (only read): local target, linked source
    env.reset()
    with bpy.data.libraries.load(path, link=True) as (_src, dst):
        dst.objects = ["LibTgt"]
    lsrc = bpy.data.objects["LibTgt"]
    bpy.context.scene.collection.objects.link(lsrc)
    V, faces = S.tube(8, 10)
    ltgt = S.mesh_object("LocalTgt", V, faces, location=(-3, 0, 0))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = lsrc, ltgt
    ok("identity_correspondence")
    ok("transfer")
    assert len(key_names(ltgt)) == 1 + (bpy.context.scene.frame_end - bpy.context.scene.frame_start + 1)
    refused("color_correspondence", ["source", "linked", "make"])  # colours on a linked mesh are lost
    # a library override: shape keys refused before any work, point cache supported
    scene, src, tgt = _scene_with_linked(env, path, override=True)
    assert tgt.override_library is not None and tgt.data.library is not None
    ok("identity_correspondence")
    refused("transfer", ["library override", "Point cache"])
    s = scene.deformation_transfer
    blend = save_blend(env, "override.blend")
    s.output = 'POINT_CACHE'
    ok("transfer")
    expect = [world(tgt, f) for f in (1, 6)]
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=blend)
    tgt = next(o for o in bpy.data.objects if o.override_library is not None)
    mod = env.mod("blender.safety").owned_modifier(tgt)
    assert mod is not None and mod.type == 'MESH_CACHE', ([(m.name, m.persistent_uid) for m in tgt.modifiers],
                                                          list(tgt.keys()), tgt.users_scene,
                                                          [dict(sc.items()).get("deformation_transfer_modifiers") for sc in bpy.data.scenes],
                                                          [m.filepath for m in tgt.modifiers])
    for f, e in zip((1, 6), expect):
        np.testing.assert_allclose(world(tgt, f), e, atol=1e-5)


# ---------------------------------------------------------------------- case 5: size and memory
def _editable_copy(scene, src, frame):
    """Animation editing on ``src`` and an editable copy of its ``frame`` (made by the operator):
    ``(editing settings, copy, its coordinates (3 n,) float32)``."""
    import bpy
    e = scene.deformation_editing
    e.obj = src
    scene.frame_set(frame)
    ok("edit_make_copy")
    copy = bpy.context.view_layer.objects.active
    co = np.empty(len(copy.data.vertices) * 3, np.float32)
    copy.data.vertices.foreach_get("co", co)
    return e, copy, co


def _cache_peaks(settings, operator, n, counts=(200, 2000)):
    """Peak traced memory of the point-cache job ``operator`` over frames 1..k, for each k of
    ``counts`` (``settings``: its PropertyGroup, output set to a point cache); checks each file's size."""
    import tracemalloc
    peaks = {}
    for k in counts:
        settings.frame_start, settings.frame_end = 1, k
        tracemalloc.start()
        try:
            ok(operator)
            peaks[k] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert os.path.getsize(settings.cache_path) == 32 + 12 * n * k
    return peaks


def case_05_long_shape_key_output_refused_and_point_cache_streams(env):
    """Shape-key output of 100000 frames is refused up front (estimate + point cache) without
    reading a frame; a point-cache job's peak memory does not grow with the frame count."""
    import bpy
    scene, src, tgt = rig_pair(env, frames=(1, 100000), around=20, along=25)
    geometry = env.mod("blender.geometry")
    reads = []
    real = geometry.iter_frames

    def counting(*a, **k):  # (fails at once instead of reading 100000 frames)
        reads.append(1)
        raise AssertionError("a frame was read before the refusal")
    geometry.iter_frames = counting
    try:
        msg = refused("transfer", ["100000 frames", "GB", "Point cache"])
    finally:
        geometry.iter_frames = real
    assert reads == [], "frames were read before the refusal"
    s = scene.deformation_transfer
    s.output, s.cache_path = 'POINT_CACHE', os.path.join(env.tmp, "long.pc2")
    s.use_scene_range = False
    batch = env.mod("blender.pipeline").BATCH_FRAMES
    n = len(tgt.data.vertices)
    peaks = _cache_peaks(s, "transfer", n)
    one_batch = batch * n * 3 * 8
    grow = peaks[2000] - peaks[200]
    print(f"[blender_cases] point cache peak traced memory: 200 frames {peaks[200] / 1e6:.2f} MB, 2000 frames "
          f"{peaks[2000] / 1e6:.2f} MB (one batch of {batch} frames = {one_batch / 1e6:.2f} MB); {msg}")
    assert grow < one_batch, (peaks, one_batch)
    # the streamed cache plays the transfer (spot check against the shape-key output)
    pc = [world(tgt, f) for f in (1, 150)]
    s.output, s.frame_end = 'SHAPE_KEYS', 150
    ok("transfer")
    for f, e in zip((1, 150), pc):
        np.testing.assert_allclose(world(tgt, f), e, atol=1e-5 * 5)
    assert bpy.context.scene == scene


def case_05b_propagate_point_cache_streams(env):
    """Propagate to a point cache: peak memory for 2000 frames exceeds 200 frames' by less than one
    batch; shape-key output of a long range is refused up front."""
    import bpy
    scene, src, tgt = rig_pair(env, frames=(1, 10), around=20, along=25)
    e, copy, co = _editable_copy(scene, src, 5)
    co[2::3] += np.float32(0.05) * (co[2::3] > 3.0)
    copy.data.vertices.foreach_set("co", co)
    copy.data.update()
    e.use_scene_range = False
    e.frame_start, e.frame_end = 1, 100000
    refused("edit_propagate", ["100000 frames", "Point cache"])
    e.output, e.cache_path = 'POINT_CACHE', os.path.join(env.tmp, "prop.pc2")
    n = len(src.data.vertices)
    one_batch = env.mod("blender.editing").BATCH_FRAMES * n * 3 * 8
    peaks = _cache_peaks(e, "edit_propagate", n)
    print(f"[blender_cases] propagate point cache peak traced memory: 200 frames {peaks[200] / 1e6:.2f} MB, "
          f"2000 frames {peaks[2000] / 1e6:.2f} MB (one batch {one_batch / 1e6:.2f} MB)")
    assert peaks[2000] - peaks[200] < one_batch, (peaks, one_batch)
    # the edited frame is reproduced by the streamed cache
    res = e.result
    sculpt = S.evaluated_world(copy, 5)
    np.testing.assert_allclose(world(res, 5), sculpt, atol=1e-4)


# -------------------------------------------------------------------- case 8: output failures
def case_08_point_cache_write_failures_are_one_line(env):
    """A folder whose parent is a file, bad names and a full disk: one clear line, nothing changed,
    the first two checked before any frame is read."""
    scene, src, tgt = rig_pair(env)
    s = scene.deformation_transfer
    s.output = 'POINT_CACHE'
    blocker = os.path.join(env.tmp, "afile")
    with open(blocker, "w") as fh:
        fh.write("x")
    s.cache_path = os.path.join(blocker, "sub", "t.pc2")
    refused("transfer", ["is a file, not a folder"], folders=[env.tmp])
    s.cache_path = os.path.join(env.tmp, "x" * 300 + ".pc2")
    refused("transfer", ["longer than 255 bytes"], folders=[env.tmp])
    s.cache_path = env.tmp + os.sep
    refused("transfer", ["Cannot write the point cache"], folders=[env.tmp])
    # a full disk while the samples are written: the partial file and new folders are removed
    import errno
    pointcache = env.mod("blender.pointcache")
    s.cache_path = os.path.join(env.tmp, "new", "deeper", "t.pc2")
    real = pointcache.Pc2Stream.write

    def full_disk(self, batch):
        self._fail(OSError(errno.ENOSPC, "No space left on device"))
    pointcache.Pc2Stream.write = full_disk
    try:
        refused("transfer", ["disk is full", "nothing was changed"], folders=[env.tmp])
    finally:
        pointcache.Pc2Stream.write = real
    assert not os.path.exists(os.path.join(env.tmp, "new"))
    ok("transfer")
    assert os.path.isfile(s.cache_path)


# ------------------------------------------------------------------------- case 11: messages
def case_11_messages_that_do_not_mislead(env):
    """Propagate names the scene frame; a flat object transform is named as such; the transfer's
    editable copy points to Transfer; renaming the objects keeps the fit."""
    import bpy
    scene, src, tgt = rig_pair(env, frames=(3, 8))
    e, copy, co = _editable_copy(scene, src, 5)
    co[4] = np.nan
    copy.data.vertices.foreach_set("co", co)
    copy.data.update()
    msg = refused("edit_propagate", ["frame 5"])
    assert "frame 2" not in msg, msg
    bpy.data.objects.remove(copy)
    e.edits.clear()
    # scale (1, 1, 0) on the target
    tgt.scale = (1, 1, 0)
    bpy.context.view_layer.update()
    msg = refused("transfer", ["degenerate object transform"])
    assert "Singular" not in msg
    tgt.scale = (1, 1, 1)
    bpy.context.view_layer.update()
    # the transfer's editable copy: the next step is Transfer
    text = ok("edit_make_copy", for_transfer=True)
    assert "then Transfer" in text and "Propagate" not in text, text[-300:]
    scene.deformation_editing.transfer_use_edit = False
    # renamed objects keep their correspondence (same meshes)
    src.name, tgt.name = "Horse renamed", "Camel renamed"
    pipeline = env.mod("blender.pipeline")
    assert pipeline.correspondence_status(scene)[0] == 'OK', pipeline.correspondence_status(scene)
    ok("transfer")


# ------------------------------------------------------------------- case 12: outside the range
def case_12_keys_named_by_frame_and_nearest_pose_held(env):
    """Keys are named by scene frame; outside the range shape keys and point cache both hold the
    nearest transferred pose."""
    scene, src, tgt = rig_pair(env, frames=(1, 10))
    s = scene.deformation_transfer
    s.use_scene_range = False
    s.frame_start, s.frame_end = 3, 6
    ok("transfer")
    assert key_names(tgt) == ["Basis", "DT 0003", "DT 0004", "DT 0005", "DT 0006"], key_names(tgt)
    keys = {f: world(tgt, f) for f in (1, 3, 6, 9)}
    np.testing.assert_allclose(keys[1], keys[3], atol=1e-6)
    np.testing.assert_allclose(keys[9], keys[6], atol=1e-6)
    assert np.abs(keys[6] - keys[3]).max() > 0.05
    s.output, s.cache_path = 'POINT_CACHE', os.path.join(env.tmp, "r.pc2")
    ok("transfer")
    for f, want in keys.items():
        np.testing.assert_allclose(world(tgt, f), want, atol=1e-5)


# ---------------------------------------------------------------------- case 13: unsaved file
def case_13_unsaved_file_point_cache_refused(env):
    """Point-cache output in an unsaved file without a path is refused (nothing in the temp folder);
    once saved it goes next to the .blend."""
    import bpy
    scene, src, tgt = rig_pair(env)
    s = scene.deformation_transfer
    s.output, s.cache_path = 'POINT_CACHE', ""
    assert bpy.data.filepath == ""
    stray = os.path.join(tempfile.gettempdir(), "untitled_Tgt.pc2")
    existed = os.path.exists(stray)
    refused("transfer", ["unsaved", "save the .blend"])
    assert os.path.exists(stray) == existed
    blend = save_blend(env, "saved.blend")
    ok("transfer")
    assert os.path.isfile(os.path.join(os.path.dirname(blend), "saved_Tgt.pc2"))


# ----------------------------------------------------------------------- case 14: far offsets
def case_14_far_object_plays_back_exactly(env):
    """A target 1e6 units from the origin: the point cache plays the transfer to 1e-5 of its size
    (positions stored relative to the object) and equals the shape-key output."""
    scene, src, tgt = rig_pair(env, tgt_location=(1e6, -2e6, 5e5))
    s = scene.deformation_transfer
    ok("transfer")
    keys = [world(tgt, f) for f in range(1, 7)]
    s.output, s.cache_path = 'POINT_CACHE', os.path.join(env.tmp, "far.pc2")
    ok("transfer")
    pc2 = env.mod("fileio").read_pc2(s.cache_path)
    frames = np.asarray(pc2[0])
    size = float(np.ptp(keys[0], axis=0).max())
    assert np.abs(frames).max() < 10 * size  # relative to the object, not 1e6
    M = np.array(tgt.matrix_world)
    for i, f in enumerate(range(1, 7)):
        np.testing.assert_allclose(world(tgt, f), keys[i], atol=1e-5 * size)
        np.testing.assert_allclose(frames[i] @ M[:3, :3].T + M[:3, 3], keys[i], atol=1e-5 * size + 0.07)
    assert "precision is lost" not in run_op("transfer")[2]  # an object offset costs nothing
    # a mesh modelled 1e6 from its own origin: float32 cannot hold it, the user is told how much
    import bpy
    tgt.shape_key_clear()  # (the Basis would stay the reference)
    V = np.array([v.co[:] for v in tgt.data.vertices]) + [1e6, 0, 0]
    tgt.data.vertices.foreach_set("co", V.astype(np.float32).ravel())
    tgt.data.update()
    tgt.location = (-1e6, 0, 0)
    bpy.context.view_layer.update()
    ok("identity_correspondence")
    text = run_op("transfer")[2]
    assert "precision is lost" in text and "Origin to Geometry" in text, text[-500:]


# -------------------------------------------------------------- case 15: only the source is read
def case_15_reading_does_not_evaluate_the_target(env):
    """With a Subdivision Surface on an animated target (a previous transfer's keys), reading the
    source does not evaluate the target on every frame: a driver on the target's modifier counts
    the evaluations (once for the final update, not once per frame); the user's frame is kept."""
    import bpy
    scene, src, tgt = rig_pair(env, frames=(1, 12))
    ok("transfer")  # the target is now animated (time dependent)
    mod = tgt.modifiers.new("Subdivision", 'SUBSURF')
    calls = []

    def dt_count(frame):
        calls.append(frame)
        return 1
    bpy.app.driver_namespace["dt_count"] = dt_count
    try:
        fc = mod.driver_add("levels")
        fc.driver.type = 'SCRIPTED'
        fc.driver.expression = "dt_count(frame)"
        scene.frame_set(2)
        bpy.context.view_layer.update()
        scene.frame_set(3)
        assert calls, "the counting driver never ran"
        calls.clear()
        before = snap.snapshot()
        ok("transfer")
        n_frames = scene.frame_end - scene.frame_start + 1
        assert len(calls) <= 2, f"the target was evaluated {len(calls)} times for {n_frames} source frames"
        assert scene.frame_current == 3
        changed = snap.diff(before, snap.snapshot())
        assert snap.only_under(changed, "shape_keys/", "actions/", "scenes/"), changed
        assert "scenes/.DT frame reader/frame" not in snap.snapshot()
    finally:
        del bpy.app.driver_namespace["dt_count"]


CASES = [(name, fn) for name, fn in sorted(globals().items()) if name.startswith("case_")]


# ---------------------------------------------------------------------------- child process
def _reset_keep_addon():
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)


def main(argv):
    """Install ``argv[0]`` (the zip) and run every case against the installed add-on."""
    import blender_smoke
    zip_path = os.path.abspath(argv[0])
    mod = blender_smoke.install_and_enable(zip_path)
    import bpy
    passed = 0
    for name, fn in CASES:
        tmp = tempfile.mkdtemp(prefix="dt_case_")
        try:
            _reset_keep_addon()
            assert hasattr(bpy.context.scene, "deformation_transfer"), "add-on not registered after reset"
            fn(Env(mod.__name__, tmp, _reset_keep_addon))
        except BaseException as exc:  # report and go on with the next case
            why = "".join(traceback.format_exception_only(type(exc), exc)).strip().replace("\n", " | ")
            print(f"CASE {name} FAIL: {why[:1500]}", flush=True)
            traceback.print_exc()
        else:
            passed += 1
            print(f"CASE {name} PASS", flush=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"BLENDER CASES {passed}/{len(CASES)}", flush=True)
    _reset_keep_addon()
    blender_smoke.disable_and_check(mod.__name__)
    return 0 if passed == len(CASES) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []))
