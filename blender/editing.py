"""Blender side of animation editing (issue 5): settings, the editable copy, the propagate job and
the transfer-with-edit input. I/O only; the math is in ``editing/``.

Settings live in ``scene.deformation_editing`` (``properties.DT_EditSettings``). The result of a
propagation is written onto a NEW object (a copy of the animated object's mesh without shape keys,
modifiers, armature or parent) as one shape key per frame (``blender/shapekeys``) or a PC2 point
cache (``blender/pointcache``); the animated object is never changed.
"""
from __future__ import annotations

import time

import bpy
import numpy as np

from . import geometry, live_guard, pointcache, safety
from .errors import BlenderInputError
from .jobs import Work, read_frames_stepwise

RESULT_SUFFIX = " edited"
# Blender stores float32 coordinates: differences below this fraction of the diagonal are rounding
# noise of the copy, not an edit (editing/: ``tolerance``).
FLOAT32_TOLERANCE = 1e-6


def settings_of(scene):
    return scene.deformation_editing


# ------------------------------------------------------------------------------------ the copy
def make_editable_copy(context, obj, frame=None, register=True):
    """Duplicate the evaluated mesh of ``obj`` at ``frame`` (default: the current frame) as a new
    plain mesh object (no modifiers, armature, parent or shape keys) at the same world place, and
    (``register``) add it to the edited frames as the edit of that frame. Returns the new object."""
    geometry.check_mesh_object(obj, "animated object")
    scene = context.scene
    frame = scene.frame_current if frame is None else int(frame)
    old = (scene.frame_current, scene.frame_subframe)
    try:
        if frame != scene.frame_current:
            scene.frame_set(frame)
        dg = context.evaluated_depsgraph_get()
        ob_eval = obj.evaluated_get(dg)
        mesh = bpy.data.meshes.new_from_object(ob_eval, preserve_all_data_layers=True, depsgraph=dg)
        matrix = ob_eval.matrix_world.copy()
    finally:
        scene.frame_set(old[0], subframe=old[1])
    if len(mesh.vertices) != len(obj.data.vertices):
        n = len(mesh.vertices)
        bpy.data.meshes.remove(mesh)
        raise BlenderInputError(f"The evaluated '{obj.name}' has {n} vertices instead of "
                                f"{len(obj.data.vertices)}: a modifier changes the vertex count; disable it")
    mesh.name = f"{obj.name} frame {frame}"
    copy = bpy.data.objects.new(f"{obj.name} edit {frame}", mesh)
    for coll in (obj.users_collection or (scene.collection,)):
        coll.objects.link(copy)
    copy.matrix_world = matrix
    if not register:
        return copy
    s = settings_of(scene)
    if s.obj is None:
        s.obj = obj
    entry = next((e for e in s.edits if e.frame == frame), None)
    if entry is None:
        entry = s.edits.add()
        entry.frame = frame
    entry.edited = copy
    s.active_edit = list(s.edits).index(entry)
    return copy


def edited_world_vertices(edited, n, role="edited copy", depsgraph=None):
    """World-space vertices (n, 3) of an edited copy (its evaluated mesh), checked against ``n``."""
    geometry.check_mesh_object(edited, role)
    if len(edited.data.vertices) != n:
        raise BlenderInputError(f"The {role} '{edited.name}' has {len(edited.data.vertices)} vertices but the "
                                f"animated mesh has {n}: edit a copy made with 'Make editable copy'")
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    return geometry.evaluated_vertices(edited, depsgraph, role)


def edit_space(value):
    """The core's edit space ("reference" | "posed") for the panel's enum value."""
    return "reference" if value == 'REFERENCE' else "posed"


# ------------------------------------------------------------------------------------ inputs
def check_inputs(scene, blend_filepath=""):
    """Validate the editing settings; returns ``(obj, frames, [(frame, edited_obj), ...])``."""
    s = settings_of(scene)
    obj = s.obj
    if obj is None:
        raise BlenderInputError("Choose the animated object to edit")
    geometry.check_mesh_object(obj, "animated object")
    frames = s.frame_numbers(scene)
    start, end = frames[0], frames[-1]
    if len(s.edits) == 0:
        raise BlenderInputError("No edited frame: make an editable copy of a frame and sculpt it")
    n = len(obj.data.vertices)
    edits, seen = [], set()
    for e in s.edits:
        if e.edited is None:
            raise BlenderInputError(f"Edited frame {e.frame} has no edited object")
        if e.edited == obj:
            raise BlenderInputError(f"The edited copy of frame {e.frame} is the animated object itself")
        if not start <= e.frame <= end:
            raise BlenderInputError(f"Edited frame {e.frame} is outside the frame range {start}-{end}")
        if e.frame in seen:
            raise BlenderInputError(f"Frame {e.frame} is edited twice")
        seen.add(e.frame)
        geometry.check_mesh_object(e.edited, "edited copy")
        if len(e.edited.data.vertices) != n:
            raise BlenderInputError(f"The edited copy '{e.edited.name}' has {len(e.edited.data.vertices)} "
                                    f"vertices but '{obj.name}' has {n}")
        edits.append((int(e.frame), e.edited))
    for o in [obj] + [o for _, o in edits]:
        if o.mode == 'EDIT':  # its mesh data is stale until Edit Mode is left
            raise BlenderInputError(f"'{o.name}' is in Edit Mode: leave Edit Mode first")
    safety.check_transform(obj, "animated object")
    for f, o in edits:
        safety.check_transform(o, f"edited copy of frame {f}")
    if s.output != 'POINT_CACHE':
        safety.check_shape_key_size(len(frames), n)
    if s.output == 'POINT_CACHE':
        _cache_path(s, obj, blend_filepath)
    return obj, frames, edits


def _cache_path(s, obj, blend_filepath):
    return pointcache.resolve_cache_path(s.cache_path, blend_filepath, obj.name + RESULT_SUFFIX)


def _reusable_result(obj, s):
    """The previous result object when it can take the new result, else None."""
    res = s.result
    if res is not None and res.name in bpy.data.objects and res != obj and res.type == 'MESH' \
            and len(res.data.vertices) == len(obj.data.vertices) and res.users_collection \
            and res.library is None:
        return res
    return None


def _result_object(scene, obj, s):
    """The previous result object (reused) or a new one: a copy of ``obj``'s mesh without shape keys,
    at ``obj``'s world placement, with no modifiers, armature or parent."""
    res = _reusable_result(obj, s)
    if res is not None:
        return res
    mesh = obj.data.copy()
    mesh.name = obj.data.name + RESULT_SUFFIX
    res = bpy.data.objects.new(obj.name + RESULT_SUFFIX, mesh)
    for coll in (obj.users_collection or (scene.collection,)):
        coll.objects.link(res)
    if mesh.shape_keys is not None:
        res.shape_key_clear()
    res.matrix_world = obj.matrix_world.copy()
    s.result = res
    return res


# ------------------------------------------------------------------------------------ the job
def scene_frame_message(message: str, first_frame: int) -> str:
    """A core message about "edited frame <index>" (0-based) with the scene frame instead."""
    import re
    return re.sub(r"(edited frame|original frame|edit) (\d+)",
                  lambda m: f"{m.group(1)} {int(m.group(2)) + first_frame}", message)


#: frames read, propagated and written per batch (point-cache output streams them)
BATCH_FRAMES = 64


def _edit_pairs(scene, view_layer, obj, frames, edits, n):
    """``{frame index: (original (n, 3), edited (n, 3))}`` world space, of every edited frame."""
    dg = view_layer.depsgraph
    originals = geometry.read_frames(scene, obj, [f for f, _ in edits], view_layer=view_layer,
                                     role="animated object")
    pairs = {}
    for (f, o), orig in zip(edits, originals):
        E = edited_world_vertices(o, n, f"edited copy of frame {f}", dg)
        if not np.all(np.isfinite(E)):
            raise BlenderInputError(f"The edited copy of frame {f} ('{o.name}') has non-finite vertex coordinates")
        pairs[f - frames[0]] = (orig, E)
    return pairs


def _propagate_batches(scene, view_layer, s, obj, frames, V, ep, inv, sink, times):
    """Generator step of :func:`propagate_job`: read, propagate and hand to ``sink`` (result local
    space, ``inv`` its inverse world matrix) the frames batch by batch; ``times`` gets read_s and
    solve_s added. Returns the core's timings. Refuses an object that does not move.

    The batches are read into one buffer through one reader (``geometry.frame_reader``: one
    reader scene -- or, for a large skinned object, one weights read and first-frame check -- for
    the whole job, removed when it ends, fails or is cancelled)."""
    from ..solver.mesh import bounding_box_diagonal
    n = len(obj.data.vertices)
    scale = max(bounding_box_diagonal(V), 1e-12)
    first, moved, core = None, 0.0, {}
    buffer = np.empty((min(BATCH_FRAMES, len(frames)), n, 3))
    with live_guard.paused(), geometry.frame_reader(scene, view_layer, obj, "animated object",
                                                    frames=len(frames)) as reader:
        for b0 in range(0, len(frames), BATCH_FRAMES):
            batch = frames[b0:b0 + BATCH_FRAMES]
            tr = time.perf_counter()
            X = yield from read_frames_stepwise(scene, view_layer, obj, batch, "animated object",
                                                share=0.85 * len(batch) / len(frames),
                                                start=0.1 + 0.85 * b0 / len(frames), out=buffer,
                                                reader=reader)
            times["read_s"] += time.perf_counter() - tr
            if first is None:
                first = X[0].copy()
            moved = max(moved, float(np.abs(X - first).max()))

            def work(progress, X=X, b0=b0, k=len(batch)):
                t1 = time.perf_counter()
                out = ep.propagate(X, offset=b0,
                                   progress=lambda f, m="": progress(0.1 + 0.85 * (b0 + f * k) / len(frames), m))
                return out, time.perf_counter() - t1, dict(ep.timings)
            world, dt, core = yield Work(work, "Propagating the edit")
            times["solve_s"] += dt
            if s.obj != obj or len(obj.data.vertices) != n:
                raise BlenderInputError("The animated object changed during the propagation; run it again")
            sink.write(geometry.apply_matrix(inv, world))
            del world, X
    if len(frames) > 1 and moved <= 1e-9 * scale and np.abs(first - V).max() <= 1e-9 * scale:
        raise BlenderInputError(f"'{obj.name}' has no animation in frames {frames[0]}-{frames[-1]}")
    return core


def propagate_job(scene, view_layer=None, blend_filepath=""):
    """Generator (blender/jobs): rebuild every frame of the animated object with the edits and write
    the result onto a new object. Nothing changes in the scene until the solve has finished.

    Frames are read, propagated and (point cache) written in batches of :data:`BATCH_FRAMES`
    (``EditPropagator.propagate(batch, offset=...)``), so a point-cache job's memory does not grow
    with the number of frames."""
    from ..editing import EditPropagator
    from .jobs import Step
    if view_layer is None:
        view_layer = bpy.context.view_layer
    s = settings_of(scene)
    obj, frames, edits = check_inputs(scene, blend_filepath)
    n = len(obj.data.vertices)
    reuse = _reusable_result(obj, s)
    if reuse is not None:
        safety.check_transform(reuse, "result object")
    path = _cache_path(s, obj, blend_filepath) if s.output == 'POINT_CACHE' else None
    t0 = time.perf_counter()
    V, F = geometry.read_reference(scene, obj, s.reference, s.reference_frame, view_layer=view_layer,
                                   role="animated object")
    pairs = _edit_pairs(scene, view_layer, obj, frames, edits, n)
    yield Step(0.05, "Read the edited frames")
    times = {"read_s": time.perf_counter() - t0, "solve_s": 0.0}
    mode = edit_space(s.mode)

    def setup(progress):
        t1 = time.perf_counter()
        progress(0.06, "Factoring")
        try:
            ep = EditPropagator(V, F, None, pairs, mode=mode, tolerance=FLOAT32_TOLERANCE)
        except ValueError as exc:  # the core counts frames from 0: say the scene frame
            raise BlenderInputError(scene_frame_message(str(exc), frames[0])) from None
        return ep, time.perf_counter() - t1
    ep, times["setup_s"] = yield Work(setup, "Setting up the edit")
    M = geometry.matrix_to_numpy((reuse or obj).matrix_world)
    with pointcache.FrameSink(path, len(frames), n, frames[0]) as sink:
        core = yield from _propagate_batches(scene, view_layer, s, obj, frames, V, ep, np.linalg.inv(M), sink,
                                             times)
    # ---- the scene changes only from here on
    t2 = time.perf_counter()
    res = _result_object(scene, obj, s)
    local = sink.take_frames()
    world = None if local is None else np.stack([geometry.apply_matrix(M, f) for f in local])
    warnings = []
    pointcache.write_result(res, local, frames, s.output, path, warnings=warnings, pc2_written=True)
    t = dict(times, write_s=sink.seconds + time.perf_counter() - t2, frames=len(frames))
    s.timings = (f"{len(frames)} frames, {len(edits)} edit(s): read {t['read_s']:.2f} s, setup "
                 f"{t['setup_s']:.2f} s, solve {t['solve_s']:.2f} s, write {t['write_s']:.2f} s")
    out = {"result": res, "frames": frames, "path": path, "core_timings": core, "warnings": warnings,
           "timings": {k: t[k] for k in ("read_s", "setup_s", "solve_s", "write_s", "frames")}}
    if world is not None:
        out["result_world"] = world
    return out


# ------------------------------------------------------------------------------------ transfer
def transfer_target_frames(scene, src, frames, src_frames, Vs, Fs, Vt, Ft, pairs, view_layer=None,
                           source_map=None):
    """Target reference frames (m_t, 3, 3) carrying the edit of one source frame, or None when the
    Transfer panel's "Include an edit" is off (or the edit moves nothing). Raises on bad input."""
    s = settings_of(scene)
    if not s.transfer_use_edit:
        return None
    if s.transfer_edit_object is None:
        raise BlenderInputError("Include an edit: choose the edited copy of the source frame")
    if s.transfer_edit_frame not in frames:
        raise BlenderInputError(f"Edited source frame {s.transfer_edit_frame} is outside the frame range "
                                f"{frames[0]}-{frames[-1]}")
    if s.transfer_edit_object == src:
        raise BlenderInputError("The edited source copy is the source object itself")
    dg = (view_layer or bpy.context.view_layer).depsgraph
    Xe = edited_world_vertices(s.transfer_edit_object, len(src.data.vertices), "edited source copy", dg)
    from ..editing import transfer_edit_frames
    return transfer_edit_frames(Vs, Fs, Vt, Ft, pairs, src_frames[frames.index(s.transfer_edit_frame)], Xe,
                                mode=edit_space(s.transfer_edit_mode), tolerance=FLOAT32_TOLERANCE,
                                source_map=source_map)
