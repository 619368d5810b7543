"""Live preview (issue 15): the target follows the source while the animator scrubs, plays and poses.

Mechanism: one add-on-owned shape key on the target (``DT Live``, value 1, relative to the Basis)
whose data is rewritten with the transferred pose of the current frame. Shape keys are evaluated
before the modifier stack, so the target's own deforming modifiers (armature, smooth...) apply on
top, in the order of the stack, exactly as with the baked shape-key output; no per-frame keys are
made. The key is known by the mark the add-on sets on the target object (``MARK``, an ID property
holding the key's name, the source, and whether the Basis was created for it), never by its name
alone. Turning Live off removes what the mark names (the key, and the Basis if Live created it) and
restores the active shape-key index: the target's data is then what it was before.

Handlers (persistent, registered by :func:`register`):

* ``frame_change_post`` (scrubbing, playback, ``frame_set``, and each frame of an animation render,
  where Blender passes the render depsgraph): read the source's evaluated vertices from the
  handler's depsgraph with the ``position`` attribute into a preallocated buffer, solve with the cached
  :class:`~deformation_transfer.solver.TransferSolver` (factorized once), write with
  ``foreach_set``. Blender re-evaluates the scene once more after ``frame_change_post`` when a
  handler tagged data, so the evaluated target shows the pose of the new frame when ``frame_set``
  returns (checked on bpy 4.2 and 5.3).
* ``depsgraph_update_post``: the source (or the edited source copy, or the target's transform, or
  the scene's settings) changed at the same frame, e.g. a bone rotation: solve again. Writing the
  target's key here triggers no second call (Blender re-evaluates without calling handlers), and the
  target's own updates never trigger a solve, so there is no feedback loop (``LiveEntry.solves``
  counts the solves).
* ``load_pre`` / ``load_post``: the runtime registry is dropped and re-armed from the marks of the
  loaded file; the factorization is rebuilt lazily, on the first frame change.
* ``undo_post`` / ``redo_post``: re-armed from the marks of the restored state (so undoing the
  toggle leaves no live state) and every live target solved again for the current frame.

Any error while live (the source's vertex count changed, the correspondence became stale, an
object was deleted, or a bug) turns Live off for that target with one report, instead of raising
on every frame. Timers are not used (they never fire in background mode).

State per (source, target) pair: the registry is keyed by the target object's name and the mark
lives on the target, so any number of pairs can be live at once and a per-setup Live toggle only
has to call :func:`start` / :func:`stop` with that setup's objects.
"""
from __future__ import annotations

import contextlib
import sys
import threading
import time

import numpy as np

from . import geometry, live_guard, pipeline, storage
from .errors import BlenderInputError

import bpy

MARK = "deformation_transfer_live"
KEY_NAME = "DT Live"
_MAX_MESSAGES = 50

# ------------------------------------------------------------------------------- runtime state
_registry: dict = {}          # target object name -> LiveEntry
_state = {"guard": 0, "render_refused": set()}
messages: list = []           # (level, text) of the reports made from handlers (newest last)


class LiveEntry:
    """Runtime of one live (source, target) pair: the cached solver and preallocated buffers.

    ``solves`` counts the solves of this pair; ``timings`` holds the last frame's
    ``read_s``/``solve_s``/``write_s`` (seconds) and ``prepare_s`` the last factorization.
    """

    def __init__(self, scene_name, source_name, target_name):
        self.scene_name, self.source_name, self.target_name = scene_name, source_name, target_name
        self.solver = None
        self.signature = None
        self.geometry_generation = None
        self.src_buf = None      # (n_s * 3,) float32: the source's evaluated vertices
        self.out_buf = None      # (n_t * 3,) float32: the pose written to the key
        self.n_source = self.n_target = 0
        self.target_inv = None   # (4, 4) inverse of the target's matrix_world at build time
        self.source_matrix = None  # (4, 4) the source's matrix_world at build time
        self.solves = 0
        self.timings = {}
        self.prepare_s = 0.0
        self.status = "Live: prepared on the first frame change"
        self.last_frame = None


def report(level, text):
    """One report from the live machinery: kept in :data:`messages`, shown by the add-on's report
    operator (status bar / Info editor), and printed to stderr in background mode."""
    messages.append((level, text))
    del messages[:-_MAX_MESSAGES]
    shown = False
    if not bpy.app.background and threading.current_thread() is threading.main_thread():
        try:
            bpy.ops.deformation_transfer.live_report(level=level, message=text)
            shown = True
            for window in bpy.context.window_manager.windows:  # the panel shows the new state
                for area in window.screen.areas:
                    if area.type == 'VIEW_3D':
                        area.tag_redraw()
        except RuntimeError:  # no context for an operator here (a render job): printed below
            shown = False
    if not shown:
        print(f"deformation-transfer: {level.lower()}: {text}", file=sys.stderr)


@contextlib.contextmanager
def _guarded():
    _state["guard"] += 1
    try:
        yield
    finally:
        _state["guard"] -= 1


def entry_for(obj):
    """The runtime :class:`LiveEntry` of a live target (None when ``obj`` is not live)."""
    if obj is None:
        return None
    return _registry.get(obj.name) if is_live(obj) else None


def entries():
    return list(_registry.values())


# ------------------------------------------------------------------------------------ the mark
def is_live(obj) -> bool:
    """``obj`` carries the add-on's live mark (Live is on for it)."""
    try:
        return obj is not None and MARK in obj.keys()
    except (ReferenceError, TypeError):
        return False


def _mark(obj) -> dict:
    m = obj[MARK]
    return {k: m[k] for k in m.keys()}


def _source_of(mark):
    src = mark.get("source_object")
    if isinstance(src, bpy.types.Object) and src.type == 'MESH':
        return src
    return bpy.data.objects.get(str(mark.get("source", "")))


def _live_key(obj, mark=None):
    mark = mark if mark is not None else _mark(obj)
    key = obj.data.shape_keys if obj.type == 'MESH' else None
    if key is None:
        return None
    return key.key_blocks.get(str(mark.get("key", "")))


def live_targets(scene=None):
    """Objects carrying the live mark (those of ``scene`` only when given)."""
    objs = scene.objects if scene is not None else bpy.data.objects
    return [o for o in objs if is_live(o)]


def status_text(obj) -> str:
    """One line for the panel about a live target."""
    entry = entry_for(obj)
    if entry is None:
        return "Live: prepared on the first frame change" if is_live(obj) else ""
    if not entry.timings:
        return entry.status
    t = entry.timings
    ms = 1000.0 * (t["read_s"] + t["solve_s"] + t["write_s"])
    return f"Live: {ms:.1f} ms per frame (read {1000 * t['read_s']:.1f}, solve {1000 * t['solve_s']:.1f}, " \
           f"write {1000 * t['write_s']:.1f})"


# ------------------------------------------------------------------------------ checks, build
def _check_target_editable(tgt):
    if tgt.library is not None or tgt.data.library is not None:
        raise BlenderInputError(f"The target '{tgt.name}' is linked from a library: Live needs a local mesh")
    users = tgt.data.users - int(tgt.data.use_fake_user)
    if users > 1:
        raise BlenderInputError(f"The target mesh '{tgt.data.name}' is shared by {users} users: Live "
                                "would change all of them (make it single-user first)")
    key = tgt.data.shape_keys
    if key is not None and not key.use_relative:
        raise BlenderInputError(f"The target '{tgt.name}' has absolute shape keys: Live needs relative ones")


class PairSettings:
    """What one live pair is solved with: its reference-pose setting, the included edit and the
    correspondence (``meta`` + a loader of its data). Taken from the scene's settings while they
    name this pair (so changing them there updates the live preview), otherwise from the snapshot
    in the target's mark (written at every build, so a reloaded file re-arms with what was shown)."""

    __slots__ = ("source_reference", "source_reference_frame", "use_edit", "edit_frame", "edit_object",
                 "edit_mode", "meta", "_data", "from_scene")

    def correspondence_data(self):
        return self._data()


def pair_settings(scene, src, tgt):
    ps = PairSettings()
    s = pipeline.settings_of(scene)
    mark = _mark(tgt) if is_live(tgt) else {}
    scene_meta = storage.load_meta(scene)
    current = s.source == src and s.target == tgt
    scene_corr = scene_meta is not None and scene_meta.get("source") == src.name \
        and scene_meta.get("target") == tgt.name
    ps.from_scene = current
    if current:
        e = scene.deformation_editing
        ps.source_reference, ps.source_reference_frame = s.source_reference, int(s.source_reference_frame)
        ps.use_edit = bool(e.transfer_use_edit)
        ps.edit_frame = int(e.transfer_edit_frame)
        ps.edit_object = e.transfer_edit_object
        ps.edit_mode = e.transfer_edit_mode
    else:
        ps.source_reference = str(mark.get("source_reference", 'REST'))
        ps.source_reference_frame = int(mark.get("source_reference_frame", 1))
        ps.use_edit = bool(mark.get("use_edit", 0))
        ps.edit_frame = int(mark.get("edit_frame", 1))
        ps.edit_object = bpy.data.objects.get(str(mark.get("edit_object", ""))) if ps.use_edit else None
        ps.edit_mode = str(mark.get("edit_mode", 'POSED'))
    if scene_corr and (current or "corr" not in mark):
        ps.meta = scene_meta
        ps._data = lambda: storage.load(scene)[0]
    elif "corr" in mark:
        ps.meta = storage.decode(mark["corr"]["meta"])
        ps._data = lambda: storage.decode(tgt[MARK]["corr"]["data"])
    else:
        ps.meta = None
        ps._data = lambda: None
    return ps


def _signature(ps, tgt):
    """What the factorization depends on besides the meshes (a change means: build again)."""
    meta = ps.meta or {}
    sig = [float(meta.get("time", 0.0)), ps.source_reference, ps.source_reference_frame,
           tuple(round(float(v), 9) for row in tgt.matrix_world for v in row)]
    if ps.use_edit:
        sig += [ps.edit_frame, ps.edit_mode, ps.edit_object.name if ps.edit_object is not None else ""]
    return tuple(sig)


def _check_pair(scene, src, tgt):
    """Cheap checks made before every live solve (names, counts, correspondence metadata);
    returns the pair's :class:`PairSettings`."""
    for role, obj in (("source", src), ("target", tgt)):
        if obj is None:
            raise BlenderInputError(f"The live {role} was deleted")
        geometry.check_mesh_object(obj, role)
    ps = pair_settings(scene, src, tgt)
    if ps.meta is None:
        raise BlenderInputError("No correspondence yet: set markers and run Fit first")
    why = pipeline.stale_reason(ps.meta, src, tgt, ps, check_shapes=False, check_markers=False)
    if why:
        raise BlenderInputError("Stale correspondence: " + why)
    return ps


def _load_correspondence(ps, src, tgt, Vs, Fs, Ft):
    from ..correspondence import Correspondence
    Vs_check, Vt_check = pipeline.check_space_vertices(ps, src, tgt, Vs)
    why = pipeline.stale_reason(ps.meta, src, tgt, ps, Vs_check, Vt_check, check_markers=False)
    if why:
        raise BlenderInputError("Stale correspondence: " + why)
    corr = Correspondence.from_dict(ps.correspondence_data())
    try:
        corr.check(Vs_check, Fs, Vt_check, Ft)
    except ValueError as exc:
        raise BlenderInputError(f"Stale correspondence: {exc}") from None
    return corr


def _edit_frames(scene, ps, src, Vs, Fs, Vt, Ft, pairs, view_layer, source_map=None):
    """Target frames carrying the included edit (thesis 4.4.4), or None."""
    if not ps.use_edit:
        return None
    from ..editing import transfer_edit_frames
    from . import editing
    if ps.edit_object is None:
        raise BlenderInputError("Include an edit: choose the edited copy of the source frame")
    if ps.edit_object == src:
        raise BlenderInputError("The edited source copy is the source object itself")
    Xf = geometry.read_frames(scene, src, [ps.edit_frame], view_layer=view_layer, role="source")[0]
    Xe = editing.edited_world_vertices(ps.edit_object, len(src.data.vertices), "edited source copy",
                                       view_layer.depsgraph)
    return transfer_edit_frames(Vs, Fs, Vt, Ft, pairs, Xf, Xe, mode=editing.edit_space(ps.edit_mode),
                                tolerance=editing.FLOAT32_TOLERANCE, source_map=source_map)


def _snapshot(tgt, ps):
    """Keep what this build used in the target's mark (re-armed from it after a reload)."""
    m = tgt[MARK]
    m["source_reference"], m["source_reference_frame"] = ps.source_reference, ps.source_reference_frame
    m["use_edit"], m["edit_frame"], m["edit_mode"] = int(ps.use_edit), ps.edit_frame, ps.edit_mode
    m["edit_object"] = ps.edit_object.name if ps.edit_object is not None else ""
    old = storage.decode(m["corr"]["meta"]) if "corr" in m.keys() else None
    if old is None or float(old.get("time", -1)) != float(ps.meta.get("time", 0)):
        m["corr"] = {"data": storage.encode(ps.correspondence_data()), "meta": storage.encode(ps.meta)}


def _build(entry, scene, src, tgt, view_layer, ps):
    """Read the reference meshes, load and check the correspondence, factorize: the entry's solver."""
    from ..solver import TransferSolver
    t0 = time.perf_counter()
    with _guarded():  # a FRAME reference or the edit frame is read with frame_set
        Vs, Fs = pipeline.read_source_reference(scene, ps, src, view_layer)
        Vt, Ft = geometry.read_rest(tgt)
        corr = _load_correspondence(ps, src, tgt, Vs, Fs, Ft)
        # issue 12: the source turned and scaled into the target's frame, as the baked transfer does
        source_map = corr.source_map(Vs, Vt)
        target_frames = _edit_frames(scene, ps, src, Vs, Fs, Vt, Ft, corr.pairs, view_layer,
                                     source_map=source_map)
    solver = TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                            target_frames=target_frames, backend="auto", source_map=source_map)
    solver._prepare_source_rhs()  # the source right-hand-side operators, once
    entry.solver = solver
    entry.n_source, entry.n_target = len(Vs), len(Vt)
    entry.src_buf = np.empty(3 * len(Vs), dtype=np.float32)
    entry.out_buf = np.empty(3 * len(Vt), dtype=np.float32)
    entry.target_inv = np.linalg.inv(geometry.matrix_to_numpy(tgt.matrix_world))
    entry.source_matrix = geometry.matrix_to_numpy(src.matrix_world)
    entry.signature = _signature(ps, tgt)
    entry.geometry_generation = pipeline.geometry_generation()
    entry.prepare_s = time.perf_counter() - t0
    return entry


def _read_source(entry, src, depsgraph):
    ob_eval = src.evaluated_get(depsgraph)
    if not ob_eval.is_evaluated:
        raise BlenderInputError(f"The source '{src.name}' is not evaluated in this view layer")
    mesh = ob_eval.data
    if len(mesh.vertices) != entry.n_source:
        raise BlenderInputError(f"The evaluated source '{src.name}' has {len(mesh.vertices)} vertices, the live "
                                f"preview was prepared for {entry.n_source}")
    geometry.positions_into(mesh, entry.src_buf)   # the position attribute: one copy, not RNA per vertex
    return geometry.apply_matrix(geometry.matrix_to_numpy(ob_eval.matrix_world), entry.src_buf.reshape(-1, 3))


def _solve_pose(entry, X):
    """World-space source vertices (n_s, 3) -> the target key's data (n_t * 3,) float32 (local)."""
    world = entry.solver.transfer(X)
    if not np.all(np.isfinite(world)):
        raise BlenderInputError("The transfer produced non-finite positions")
    local = geometry.apply_matrix(entry.target_inv, world)
    entry.out_buf[...] = local.reshape(-1)
    return entry.out_buf


def _write(tgt, data):
    kb = _live_key(tgt)
    if kb is None:
        raise BlenderInputError(f"The live shape key of '{tgt.name}' was removed or renamed")
    kb.data.foreach_set("co", data)
    tgt.data.shape_keys.update_tag()


def _solve(entry, scene, depsgraph, view_layer=None):
    """Solve one live pair for the current state of ``depsgraph`` and write the target's key."""
    tgt = bpy.data.objects.get(entry.target_name)
    if tgt is None or not is_live(tgt):
        tgt = _renamed_target(entry)
    if tgt is None:
        raise BlenderInputError(f"The live target '{entry.target_name}' was deleted")
    src = _source_of(_mark(tgt))
    ps = _check_pair(scene, src, tgt)
    if entry.source_name != src.name:
        entry.source_name = tgt[MARK]["source"] = src.name
    if src.mode == 'EDIT' or tgt.mode == 'EDIT':
        return False  # their mesh data is stale in Edit Mode; solved again after leaving it
    if view_layer is None:
        view_layer = bpy.context.view_layer if bpy.context.scene == scene else scene.view_layers[0]
    if entry.solver is None or _signature(ps, tgt) != entry.signature:
        announce = entry.solver is None and entry.solves == 0
        entry.status = f"Live: preparing '{tgt.name}' (factorizing)"
        if announce:
            report('INFO', f"Live preview: preparing '{tgt.name}' (factorizing once)")
        _build(entry, scene, src, tgt, view_layer, ps)
        _snapshot(tgt, ps)
        if announce:
            report('INFO', f"Live preview of '{tgt.name}' ready ({entry.prepare_s:.2f} s)")
    elif entry.geometry_generation != pipeline.geometry_generation():
        # a mesh was edited somewhere since the last check: the full shape check, once
        Vs = None
        if ps.source_reference == 'REST':
            Vs = geometry.apply_matrix(geometry.matrix_to_numpy(src.matrix_world), geometry.rest_vertices(src))
        Vs_check, Vt_check = pipeline.check_space_vertices(ps, src, tgt, Vs)
        why = pipeline.stale_reason(ps.meta, src, tgt, ps, Vs_check, Vt_check, check_markers=False)
        if why:
            raise BlenderInputError("Stale correspondence: " + why)
        entry.geometry_generation = pipeline.geometry_generation()
    if len(src.data.vertices) != entry.n_source or len(tgt.data.vertices) != entry.n_target:
        raise BlenderInputError("The source or target vertex count changed: Fit again")
    t0 = time.perf_counter()
    X = _read_source(entry, src, depsgraph)
    t1 = time.perf_counter()
    data = _solve_pose(entry, X)
    t2 = time.perf_counter()
    _write(tgt, data)
    t3 = time.perf_counter()
    entry.solves += 1
    entry.timings = {"read_s": t1 - t0, "solve_s": t2 - t1, "write_s": t3 - t2}
    entry.last_frame = (scene.frame_current, scene.frame_subframe)
    entry.status = status_text(tgt)
    return True


def _renamed_target(entry):
    """The live target of ``entry`` after a rename (a marked object the registry does not know,
    for the same source); the registry is re-keyed. None when it was deleted."""
    for obj in bpy.data.objects:
        if is_live(obj) and obj.name not in _registry and str(_mark(obj).get("source", "")) == entry.source_name:
            _registry.pop(entry.target_name, None)
            entry.target_name = obj.name
            _registry[obj.name] = entry
            return obj
    return None


def _fail(entry, exc):
    """An error while live: Live off for that target (restored), one report."""
    name = entry.target_name
    _registry.pop(name, None)
    tgt = bpy.data.objects.get(name)
    restored = ""
    try:
        if tgt is not None and is_live(tgt) and tgt.mode == 'EDIT':
            restored = f"; leave Edit Mode on '{name}' and turn Live off to restore it"
        elif tgt is not None and is_live(tgt):
            restore(tgt)
            restored = f"; '{name}' restored"
    except Exception as exc2:  # pragma: no cover - restoring must not raise from a handler
        restored = f"; restoring '{name}' failed: {exc2}"
    if isinstance(exc, ValueError):
        text = str(exc)
    elif isinstance(exc, ReferenceError):
        text = "an object of the live preview was removed"
    else:
        text = f"internal error ({type(exc).__name__}: {exc})"
    report('ERROR', f"Live preview of '{name}' turned off: {text}{restored}")


# ------------------------------------------------------------------------------- start / stop
def start(scene, src, tgt, view_layer=None, depsgraph=None):
    """Turn Live on for ``src -> tgt`` (the scene's stored correspondence). Everything is checked and
    the factorization is made before the target is changed; raises :class:`BlenderInputError`.
    Returns the :class:`LiveEntry` (its ``prepare_s``/``timings`` say how long it took)."""
    if view_layer is None:
        view_layer = bpy.context.view_layer
    for role, obj in (("source", src), ("target", tgt)):
        geometry.check_mesh_object(obj, role)
        if obj.mode == 'EDIT':
            raise BlenderInputError(f"The {role} '{obj.name}' is in Edit Mode: leave Edit Mode first")
    if src == tgt:
        raise BlenderInputError(f"'{src.name}' is both source and target: choose two different objects")
    if is_live(tgt):
        raise BlenderInputError(f"Live is already on for '{tgt.name}'")
    if is_live(src):
        raise BlenderInputError(f"The source '{src.name}' is itself a live target: turn its Live off first")
    if any(str(_mark(o).get("source", "")) == tgt.name for o in live_targets()):
        raise BlenderInputError(f"The target '{tgt.name}' is the source of a live preview: chains are not live")
    _check_target_editable(tgt)
    ps = _check_pair(scene, src, tgt)
    t0 = time.perf_counter()
    entry = LiveEntry(scene.name, src.name, tgt.name)
    _build(entry, scene, src, tgt, view_layer, ps)
    dg = depsgraph or view_layer.depsgraph
    X = _read_source(entry, src, dg)
    data = _solve_pose(entry, X).copy()
    # ---- the target changes only from here on
    key = tgt.data.shape_keys
    mark = {"version": 1, "scene": scene.name, "source": src.name, "source_object": src,
            "created_basis": int(key is None), "active_index": int(tgt.active_shape_key_index)}
    if key is None:
        tgt.shape_key_add(name="Basis", from_mix=False)
    kb = tgt.shape_key_add(name=KEY_NAME, from_mix=False)
    kb.relative_key = tgt.data.shape_keys.reference_key
    kb.slider_min, kb.slider_max = 0.0, 1.0
    kb.value = 1.0
    mark["key"] = kb.name
    tgt.active_shape_key_index = mark["active_index"]
    try:
        tgt[MARK] = mark
    except TypeError:  # an ID pointer in an ID property group: not on every version
        del mark["source_object"]
        tgt[MARK] = mark
    _snapshot(tgt, ps)
    _write(tgt, data)
    entry.solves += 1
    entry.last_frame = (scene.frame_current, scene.frame_subframe)
    entry.first_frame_s = time.perf_counter() - t0
    _registry[tgt.name] = entry
    entry.status = f"Live: on (prepared in {entry.first_frame_s:.2f} s)"
    return entry


def restore(tgt):
    """Remove what Live added to ``tgt`` (the marked key, the Basis it created) and the mark."""
    mark = _mark(tgt)
    key = tgt.data.shape_keys
    if key is not None:
        kb = key.key_blocks.get(str(mark.get("key", "")))
        if kb is not None and kb != key.reference_key:
            tgt.shape_key_remove(kb)
        key = tgt.data.shape_keys
        if key is not None and int(mark.get("created_basis", 0)) and len(key.key_blocks) == 1:
            tgt.shape_key_remove(key.key_blocks[0])
    if tgt.data.shape_keys is not None:
        n = len(tgt.data.shape_keys.key_blocks)
        tgt.active_shape_key_index = min(int(mark.get("active_index", 0)), max(n - 1, 0))
    else:
        tgt.active_shape_key_index = 0
    del tgt[MARK]
    tgt.data.update()


def stop(tgt):
    """Turn Live off for ``tgt``: the target restored, the runtime dropped. Returns True when it was
    live. Raises :class:`BlenderInputError` for a target in Edit Mode (its keys cannot be removed)."""
    if not is_live(tgt):
        return False
    if tgt.mode == 'EDIT':
        raise BlenderInputError(f"The target '{tgt.name}' is in Edit Mode: leave Edit Mode first")
    _registry.pop(tgt.name, None)
    restore(tgt)
    return True


live_guard.install_stop(stop)  # the jobs turn Live off through live_guard (no import cycle)


def stop_all(scene=None):
    n = 0
    for obj in live_targets(scene):
        n += bool(stop(obj))
    return n


def rearm(solve_now=False):
    """Rebuild the runtime registry from the marks (after load, undo, redo). Entries of targets that
    are still live keep their factorization (re-checked by signature); others are dropped."""
    old = dict(_registry)
    _registry.clear()
    for obj in bpy.data.objects:
        if not is_live(obj):
            continue
        mark = _mark(obj)
        src_name = str(mark.get("source", ""))
        prev = old.get(obj.name)
        if prev is not None and prev.source_name == src_name:
            entry = prev
        else:
            entry = LiveEntry(str(mark.get("scene", "")), src_name, obj.name)
        _registry[obj.name] = entry
    if solve_now:
        for entry in list(_registry.values()):
            scene = bpy.data.scenes.get(entry.scene_name)
            if scene is None:
                continue
            _solve_entry(entry, scene, None)


def _solve_entry(entry, scene, depsgraph):
    with _guarded():
        try:
            if depsgraph is None:
                view_layer = scene.view_layers[0] if bpy.context.scene != scene else bpy.context.view_layer
                depsgraph = view_layer.depsgraph
                depsgraph.update()
            _solve(entry, scene, depsgraph)
        except Exception as exc:  # any error: Live off with one report, never raise per frame
            _fail(entry, exc)


# ----------------------------------------------------------------------------------- handlers
def _of_scene(entry, scene):
    """The entry belongs to ``scene`` (or its scene was renamed/removed: any scene showing it)."""
    if entry.scene_name == scene.name:
        return True
    if entry.scene_name not in bpy.data.scenes and entry.target_name in scene.objects:
        entry.scene_name = scene.name
        return True
    return False


def render_refusal(scene, entry, depsgraph, background=None):
    """Why a render frame cannot show the live pose of ``entry`` ('' when it can).

    An animation render (F12 on a range, ``blender -b file.blend -a``) calls ``frame_change_post``
    with the render depsgraph on every frame, and the live pose written there is what is rendered
    (tested against the baked render). Two cases cannot work and are refused with a report (the
    target is not changed during that render): a render from the interface without Render > Lock
    Interface (the handler would change data the viewport draws from another thread; Blender's
    handler documentation asks for the lock), and a source disabled in renders (the render
    depsgraph does not deform it, so its pose there is the undeformed mesh)."""
    background = bpy.app.background if background is None else background
    if not background and not scene.render.use_lock_interface:
        return ("the render runs beside the interface: enable Render > Lock Interface to render the "
                "live pose, or Bake (Transfer) first")
    names = {o.original.name for o in depsgraph.objects}
    if entry.source_name not in names:
        return (f"its source '{entry.source_name}' is disabled in renders, so the render does not "
                "deform it: hide it from the camera instead (Object > Visibility), or Bake first")
    return ""


@bpy.app.handlers.persistent
def on_frame_change(scene, depsgraph=None):
    if _state["guard"] or live_guard.is_paused() or not _registry:
        return
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    rendering = depsgraph.mode == 'RENDER'
    for entry in list(_registry.values()):
        if not _of_scene(entry, scene):
            continue
        if rendering:
            why = render_refusal(scene, entry, depsgraph)
            if why:
                if entry.target_name not in _state["render_refused"]:
                    _state["render_refused"].add(entry.target_name)
                    report('ERROR', f"Live preview of '{entry.target_name}' is not rendered: {why}")
                continue
        _solve_entry(entry, scene, depsgraph)


@bpy.app.handlers.persistent
def on_render_init(*_args):
    _state["render_refused"].clear()


@bpy.app.handlers.persistent
def on_depsgraph_update(scene, depsgraph=None):
    """Solve again when the source's evaluated shape changed at the same frame (a bone rotated, a
    shape-key value changed), the edited source copy changed (build again), the target moved, or
    the scene's settings changed what the factorization depends on. Updates of the target's own
    data (our writes) never trigger a solve."""
    if _state["guard"] or live_guard.is_paused() or not _registry or depsgraph is None:
        return
    changed, moved, scene_updated = set(), set(), False
    for u in depsgraph.updates:
        try:
            idv = u.id.original or u.id
            if isinstance(idv, bpy.types.Object):
                if u.is_updated_geometry or u.is_updated_transform:
                    changed.add(idv.name)
                if u.is_updated_transform:
                    moved.add(idv.name)
            elif isinstance(idv, bpy.types.Scene) and idv.name == scene.name:
                scene_updated = True
        except ReferenceError:  # an ID removed meanwhile
            scene_updated = True
    for entry in list(_registry.values()):
        if not _of_scene(entry, scene):
            continue
        try:
            run = _needs_solve(entry, scene, changed, moved, scene_updated)
        except Exception as exc:  # never raise from the handler on every update
            _fail(entry, exc)
            continue
        if run:
            _solve_entry(entry, scene, depsgraph)


def _needs_solve(entry, scene, changed, moved, scene_updated):
    """Whether a depsgraph update concerns this live pair (see :func:`on_depsgraph_update`)."""
    tgt = bpy.data.objects.get(entry.target_name)
    if tgt is None or not is_live(tgt):
        return True  # deleted or renamed: the solve finds it again, or reports and turns Live off
    if entry.source_name in moved and entry.solver is not None:
        src = bpy.data.objects.get(entry.source_name)
        if src is not None and not np.allclose(geometry.matrix_to_numpy(src.matrix_world), entry.source_matrix,
                                               rtol=0, atol=1e-9):
            entry.solver = None  # the user moved the source: its world-space reference, again (as Bake)
    if entry.source_name in changed or entry.target_name in moved:
        return True
    mark = _mark(tgt)
    if mark.get("use_edit") and str(mark.get("edit_object", "")) in changed:
        entry.solver = None  # the edit's gradients changed: factorize again
        return True
    if scene_updated and entry.solver is not None:
        src = _source_of(mark)
        return src is None or _signature(pair_settings(scene, src, tgt), tgt) != entry.signature
    return False


@bpy.app.handlers.persistent
def on_load_pre(*_args):
    _registry.clear()
    _state["guard"] = 0
    live_guard.reset()  # a job that never closed cannot keep Live paused


@bpy.app.handlers.persistent
def on_load_post(*_args):
    rearm(solve_now=False)


@bpy.app.handlers.persistent
def on_undo_redo(*_args):
    rearm(solve_now=True)


def _handlers():
    return (("frame_change_post", on_frame_change), ("depsgraph_update_post", on_depsgraph_update),
            ("load_pre", on_load_pre), ("load_post", on_load_post), ("undo_post", on_undo_redo),
            ("redo_post", on_undo_redo), ("render_init", on_render_init))


def register():
    for name, fn in _handlers():
        lst = getattr(bpy.app.handlers, name)
        if fn not in lst:
            lst.append(fn)
    try:
        rearm(solve_now=False)  # enabling the add-on in a file that has live targets
    except AttributeError:  # bpy.data is restricted while Blender starts up: load_post re-arms
        pass


def unregister():
    """Handlers removed, runtime dropped; the targets' live data stays in the file (re-armed when
    the add-on is enabled again)."""
    for name, fn in _handlers():
        lst = getattr(bpy.app.handlers, name)
        if fn in lst:
            lst.remove(fn)
    _registry.clear()
