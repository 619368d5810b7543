"""The fit and transfer jobs: gather and validate Blender inputs, call the core, write results.

Each ``*_job`` is a generator for :mod:`.jobs` (run synchronously headless, modally in the UI).
Everything that can fail is checked before the scene is changed; the scene is written only in
the last step.
"""
from __future__ import annotations

import contextlib
import time

import numpy as np

from . import geometry, live_guard, pointcache, safety, storage
from .errors import BlenderInputError
from .jobs import Step, Work, read_frames_stepwise


# ------------------------------------------------------------------------------------ inputs
def settings_of(scene):
    return scene.deformation_transfer


def check_objects(settings, allow_edit_mode=False):
    """Validate the source/target choice; returns ``(source, target)``.

    Jobs that read or write the meshes refuse objects in Edit Mode (their mesh data is stale there,
    and leaving Edit Mode would write the old mesh over new shape keys); picking markers needs it.
    """
    src, tgt = settings.source, settings.target
    if src is None and tgt is None:
        raise BlenderInputError("Choose a source and a target object")
    if src is None:
        raise BlenderInputError("No source object is set")
    if tgt is None:
        raise BlenderInputError("No target object is set")
    if src == tgt:
        raise BlenderInputError(f"'{src.name}' is both source and target: choose two different objects")
    geometry.check_mesh_object(src, "source")
    geometry.check_mesh_object(tgt, "target")
    for role, obj in (("source", src), ("target", tgt)):
        if not allow_edit_mode and obj.mode == 'EDIT':
            raise BlenderInputError(f"The {role} '{obj.name}' is in Edit Mode: leave Edit Mode first")
    return src, tgt


def marker_array(settings) -> np.ndarray:
    """Markers as ``(K, 2)`` int64 ``(source_vertex, target_vertex)``."""
    if len(settings.markers) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    return np.array([(m.source_vertex, m.target_vertex) for m in settings.markers], dtype=np.int64)


def check_markers(markers, src, tgt):
    ns, nt = len(src.data.vertices), len(tgt.data.vertices)
    for i, (a, b) in enumerate(markers):
        if not 0 <= a < ns:
            raise BlenderInputError(f"Marker {i + 1}: source vertex {a} does not exist on '{src.name}' "
                                    f"({ns} vertices)")
        if not 0 <= b < nt:
            raise BlenderInputError(f"Marker {i + 1}: target vertex {b} does not exist on '{tgt.name}' "
                                    f"({nt} vertices)")


def read_source_reference(scene, settings, src, view_layer=None):
    return geometry.read_reference(scene, src, settings.source_reference,
                                   settings.source_reference_frame, view_layer=view_layer, role="source")


def _checksum(V):
    V = np.asarray(V, dtype=np.float64)
    w = np.arange(1, len(V) + 1, dtype=np.float64)
    return [float(V.sum()), float((V * w[:, None]).sum() / len(V))]


def fit_settings(settings):
    """The validated core ``FitSettings`` of the scene's fit settings (one parser for every front end:
    ``correspondence.parse_fit_settings``)."""
    from ..correspondence import parse_fit_settings
    return parse_fit_settings(w_smooth=settings.w_smooth, w_identity=settings.w_identity,
                              w_closest=settings.w_closest, w_closest_label="The closest-point schedule",
                              pair_threshold=settings.pair_threshold, fitted=settings.fitted,
                              orient=settings.auto_orient, settle=settings.fit_settle)


def set_fit_options(settings, **options):
    """Write the fit options a script gives (``fitted``, ``pair_threshold``, ``w_smooth``, ``w_identity``,
    ``w_closest`` as text; None keeps the scene's value) into the scene's settings, after the core's
    parser accepted them (a bad value fails here, naming its command-line flag, and changes nothing).
    """
    from ..correspondence import parse_fit_settings
    given = {k: v for k, v in options.items() if v is not None}
    parse_fit_settings(**given)
    if "fitted" in given:
        settings.fitted = given["fitted"].upper()
    if "w_closest" in given:
        settings.w_closest = given["w_closest"]  # (as typed: fit_settings parses it again)
    for key in ("pair_threshold", "w_smooth", "w_identity"):
        if key in given:
            setattr(settings, key, given[key])


_STAT_KEYS = ("target_paired_fraction", "source_paired_fraction", "mean_distance_relative",
              "max_distance_relative", "n_pairs")


def format_stats(stats) -> str:
    """The coverage statistics of a fit in words, '; '-separated parts (one panel line each):
    "target covered 100 %, source covered 97 %; gaps: mean 0.08 %, worst 0.65 % of the size; ..."."""
    from ..correspondence.quality import coverage_sentence
    stats = stats or {}
    if "target_paired_fraction" in stats:
        return coverage_sentence(stats).replace(", gaps:", "; gaps:")
    parts = []
    shown = {k: stats[k] for k in _STAT_KEYS if k in stats} or stats
    for k, v in shown.items():
        if isinstance(v, (float, np.floating)):
            parts.append(f"{k}: {v:.4g}")
        elif isinstance(v, (int, np.integer, str)):
            parts.append(f"{k}: {v}")
    return "; ".join(parts)


# --------------------------------------------------------------------------- correspondence
# Panel redraws: the shape checksums are recomputed only after the geometry may have changed.
# ``_geometry_generation`` (read with :func:`geometry_generation`) is bumped by the depsgraph/undo/load handlers (``properties.register``).
_geometry_generation = [0]
_status_cache = {}


def geometry_generation() -> int:
    """How many times the geometry may have changed (undo, load, mesh edits) since start-up."""
    return _geometry_generation[0]


def note_geometry_update(*_args):
    """Invalidate the panel's cached shape checks (handler for depsgraph_update_post on a mesh,
    undo/redo and file loads)."""
    _geometry_generation[0] += 1
    _status_cache.clear()


def correspondence_status(scene, cached=False):
    """Cheap check for the panel: ``(state, message)`` with state 'NONE', 'OK' or 'STALE'.

    Reads only the stored metadata (not the correspondence arrays) and the objects' counts; the
    reference-shape checksums need both rest meshes, so with ``cached=True`` (panel redraws) their
    result is reused until :func:`note_geometry_update` says a mesh may have changed.
    """
    settings = settings_of(scene)
    meta = storage.load_meta(scene)
    if meta is None:
        return 'NONE', "No correspondence yet: add markers and Fit"
    src, tgt = settings.source, settings.target
    why = stale_reason(meta, src, tgt, settings, check_shapes=False)
    if why:
        return 'STALE', why
    key = None
    if cached:
        key = (scene.name, float(meta.get("time", 0.0)), src.name, tgt.name, src.data.name, tgt.data.name,
               settings.source_reference, _geometry_generation[0])
        if key in _status_cache:
            return _status_cache[key]
    why = stale_reason(meta, src, tgt, settings)
    res = ('STALE', why) if why else ('OK', "")
    if key is not None:
        _status_cache.clear()
        _status_cache[key] = res
    return res


def check_space_vertices(settings, src, tgt, Vs_world=None):
    """The reference shapes a stored correspondence is checked against: ``(Vs, Vt)`` (n, 3).

    Object space (the undeformed mesh or Basis key), so moving, rotating or scaling an object after
    the fit does not make it stale: the pairs depend on the shapes, not on where they stand. A source
    whose reference is a frame of its animation is checked in world space (``Vs_world``, read at
    that frame), since its reference shape is what the scene evaluates there.
    """
    Vt = geometry.rest_vertices(tgt)
    if settings.source_reference == 'REST':
        Vs = geometry.rest_vertices(src)
    else:
        Vs = Vs_world
    return Vs, Vt


def store_correspondence(scene, settings, src, tgt, corr, Vs_world, markers):
    """Store ``corr`` for ``src -> tgt`` in the scene with the metadata staleness is judged by.

    The correspondence's own fingerprints are replaced by fingerprints of the check-space shapes
    (:func:`check_space_vertices`), so its ``check`` agrees with :func:`stale_reason`.
    """
    from ..correspondence import mesh_fingerprint
    Vs, Vt = check_space_vertices(settings, src, tgt, Vs_world)
    Fs, _ = geometry.mesh_triangles(src.data)
    Ft, _ = geometry.mesh_triangles(tgt.data)
    corr.source_fingerprint = mesh_fingerprint(Vs, Fs)
    corr.target_fingerprint = mesh_fingerprint(Vt, Ft)
    meta = {"source": src.name, "target": tgt.name,
            "source_vertices": len(src.data.vertices), "source_polygons": len(src.data.polygons),
            "target_vertices": len(tgt.data.vertices), "target_polygons": len(tgt.data.polygons),
            "source_reference": settings.source_reference,
            "source_reference_frame": int(settings.source_reference_frame),
            "source_checksum": _checksum(Vs), "target_checksum": _checksum(Vt),
            "markers": np.asarray(markers, dtype=np.int64).reshape(-1, 2), "time": time.time()}
    storage.store(scene, corr.to_dict(), meta)


def stale_reason(meta, src, tgt, settings, Vs=None, Vt=None, check_shapes=True, check_markers=True):
    """Why the stored correspondence does not match the current objects ('' when it does).

    ``Vs``/``Vt``: the check-space reference shapes (:func:`check_space_vertices`) when already read;
    otherwise they are read here (a frame reference of the source is then not re-evaluated).
    ``check_shapes=False``: names, counts and settings only (no mesh is read).
    ``check_markers=False``: ``settings`` has no marker list (a live pair's settings).
    """
    if src is None or tgt is None or src.type != 'MESH' or tgt.type != 'MESH':
        return "Source or target missing"
    # the objects are followed by the settings' pointers (a renamed object keeps its fit); which
    # meshes were fitted is judged by counts and shapes below, not by names
    for role, obj in (("source", src), ("target", tgt)):
        nv = len(obj.data.vertices)
        if int(meta.get(f"{role}_vertices", -1)) != nv:
            return f"The {role} vertex count changed since the fit ({meta.get(f'{role}_vertices')} -> {nv}): Fit again"
        if int(meta.get(f"{role}_polygons", -1)) != len(obj.data.polygons):
            return f"The {role} faces changed since the fit: Fit again"
    why = markers_changed(meta, settings) if check_markers else ""
    if why:
        return why
    if meta.get("source_reference") != settings.source_reference or (
            settings.source_reference == 'FRAME'
            and int(meta.get("source_reference_frame", 0)) != settings.source_reference_frame):
        return "The source reference pose setting changed since the fit: Fit again"
    if not check_shapes:
        return ""
    checks = [("target", Vt if Vt is not None else geometry.rest_vertices(tgt))]
    if settings.source_reference == 'REST':
        checks.append(("source", Vs if Vs is not None else geometry.rest_vertices(src)))
    elif Vs is not None:
        checks.append(("source", Vs))
    for role, V in checks:
        ref = np.asarray(meta.get(f"{role}_checksum", [np.nan, np.nan]), dtype=np.float64)
        now = np.asarray(_checksum(V))
        scale = max(1.0, float(np.abs(V).max())) * len(V)
        if not np.all(np.abs(ref - now) <= 1e-6 * scale):
            return f"The {role} reference shape changed since the fit: Fit again"
    return ""


def markers_changed(meta, settings) -> str:
    """'' when the marker list is the one the stored fit used, else the reason (issue 12)."""
    if "markers" not in meta:
        return ""
    then = np.asarray(meta["markers"], dtype=np.int64).reshape(-1, 2)
    if then.shape[0] == 0:  # the identity correspondence uses no markers
        return ""
    now = marker_array(settings)
    if now.shape == then.shape and np.array_equal(now, then):
        return ""
    if now.shape[0] == 0:
        return "The markers were cleared since the fit: Fit again"
    a = {tuple(r) for r in then.tolist()}
    b = {tuple(r) for r in now.tolist()}
    if a == b:
        return ""  # same pairs, other order: the fit would be the same
    added, removed = len(b - a), len(a - b)
    parts = [f"{added} added" if added else "", f"{removed} removed" if removed else ""]
    return f"The markers changed since the fit ({', '.join(p for p in parts if p)}): Fit again"


def load_correspondence(scene, src, tgt, settings, Vs, Fs, Vt, Ft):
    """The stored Correspondence, checked against the current reference meshes (``Vs``: the
    source reference as read, world space; ``Vt`` unused beyond its length)."""
    from ..correspondence import Correspondence
    data, meta = storage.load(scene)
    if data is None:
        raise BlenderInputError("No correspondence yet: set markers and run Fit first")
    Vs_check, Vt_check = check_space_vertices(settings, src, tgt, Vs)
    why = stale_reason(meta, src, tgt, settings, Vs_check, Vt_check)
    if why:
        raise BlenderInputError("Stale correspondence: " + why)
    corr = Correspondence.from_dict(data)
    try:
        corr.check(Vs_check, Fs, Vt_check, Ft)
    except ValueError as exc:
        raise BlenderInputError(f"Stale correspondence: {exc}") from None
    return corr


def recheck_counts(settings, src, tgt, n_src, n_tgt):
    """After the worker thread: the objects may have been changed meanwhile (UI only)."""
    try:
        ok = (check_objects(settings) == (src, tgt) and len(src.data.vertices) == n_src
              and len(tgt.data.vertices) == n_tgt)
    except (ReferenceError, ValueError):
        ok = False
    if not ok:
        raise BlenderInputError("The source or target changed while the job was running: run it again")


def check_job_objects(src, tgt, output):
    """Checks of the objects a job writes or solves with (issue 10): the target must be saved with
    this .blend (not linked; shape keys need a local mesh) and neither transform may be degenerate."""
    safety.check_output_object(tgt, output, "target")
    safety.check_transform(src, "source")
    safety.check_transform(tgt, "target")


def fit_job(scene, view_layer=None):
    """Generator: fit the correspondence for the scene's source/target/markers and store it."""
    from ..correspondence import fit_correspondence
    settings = settings_of(scene)
    src, tgt = check_objects(settings)
    check_job_objects(src, tgt, 'ANY')
    markers = marker_array(settings)
    check_markers(markers, src, tgt)
    t0 = time.perf_counter()
    Vs, Fs = read_source_reference(scene, settings, src, view_layer)
    Vt, Ft = geometry.read_rest(tgt)
    yield Step(0.05, "Read reference meshes")
    fit = fit_settings(settings)
    t_read = time.perf_counter() - t0

    def work(progress):
        corr = fit_correspondence(Vs, Fs, Vt, Ft, markers, settings=fit,
                                  progress=progress)
        t_q = time.perf_counter()  # the gap map's measurements, still off the main thread
        return corr, fit_quality_map(corr, Vs, Fs, Vt, Ft, markers), time.perf_counter() - t_q
    corr, quality, t_quality = yield Work(work, "Fitting correspondence")
    recheck_counts(settings, src, tgt, len(Vs), len(Vt))
    # ---- the scene changes only from here on
    t_store = time.perf_counter()
    store_correspondence(scene, settings, src, tgt, corr, Vs, markers)
    settings.fit_stats = format_stats(corr.stats)
    skipped = write_gap_map(src, tgt, quality)
    from ..correspondence.quality import describe_regions
    settings.fit_regions = "; ".join(describe_regions(quality.regions)) if quality else ""
    t_all = time.perf_counter() - t0
    return {"correspondence": corr, "read_s": t_read, "total_s": t_all, "quality": quality,
            "quality_s": t_quality, "gap_map_s": time.perf_counter() - t_store, "gap_map_skipped": skipped}


def fit_quality_map(corr, Vs, Fs, Vt, Ft, markers):
    """The fit's per-vertex gaps, pairing and worst regions (core ``fit_quality``; markers in the
    panel's order, so regions name the list's numbers). None when it cannot be measured."""
    from ..correspondence.quality import fit_quality
    try:
        return fit_quality(corr, Vs, Fs, Vt, Ft, markers=markers)
    except ValueError:
        return None


def write_gap_map(src, tgt, quality):
    """Write the gap-map colour attribute on both objects; returns the objects skipped because a
    colour attribute of that name exists that the add-on did not make."""
    from . import colors
    if quality is None:
        return []
    skipped = []
    for obj, gap, paired in ((src, quality.source_gap, quality.source_paired),
                             (tgt, quality.target_gap, quality.target_paired)):
        if not colors.write_gap_colors(obj, gap, paired):
            skipped.append(obj.name)
    return skipped


def identity_job(scene, view_layer=None):
    """Generator: store the identity correspondence (source and target share their topology)."""
    from ..correspondence import Correspondence
    settings = settings_of(scene)
    src, tgt = check_objects(settings)
    check_job_objects(src, tgt, 'ANY')
    Vs, Fs = read_source_reference(scene, settings, src, view_layer)
    Vt, Ft = geometry.read_rest(tgt)
    if len(Vs) != len(Vt) or len(Fs) != len(Ft) or not np.array_equal(Fs, Ft):
        raise BlenderInputError("Identity correspondence needs source and target with the same vertices and faces")
    corr = Correspondence.identity(Vt, Ft)
    yield Step(1.0, "Identity correspondence")
    store_correspondence(scene, settings, src, tgt, corr, Vs, np.zeros((0, 2), np.int64))
    settings.fit_stats = "identity"
    return {"correspondence": corr}


# ---------------------------------------------------------------------------------- transfer
def cache_path_for(settings, blend_filepath, tgt):
    return pointcache.resolve_cache_path(settings.cache_path, blend_filepath, tgt.name)


#: frames read, solved and written per batch by the transfer (point-cache output streams them) ...
BATCH_FRAMES = 64
#: ... at most, and fewer on big meshes: a batch's source frames and solved frames (float64) stay
#: within this many bytes (at 700,000 + 700,000 vertices: 16 frames, 540 MB)
BATCH_BYTES = 1 << 30


def batch_frames(n_source: int, n_target: int, n_frames: int) -> int:
    """Frames per batch of a transfer: :data:`BATCH_FRAMES`, fewer when the batch's float64 source
    and solved frames (24 bytes a vertex each) would pass :data:`BATCH_BYTES`; a multiple of the
    solver's own right-hand-side batch when it is larger (its back-substitutions stay full)."""
    from ..solver.transfer import FRAME_BATCH
    k = max(1, min(BATCH_FRAMES, int(n_frames), BATCH_BYTES // (24 * (int(n_source) + int(n_target)))))
    return k - k % FRAME_BATCH if k >= FRAME_BATCH and k < n_frames else k


class _LazyFrames:
    """``frames[i]``: the source at ``frame_numbers[i]``, read on demand (the edit input needs one)."""

    def __init__(self, scene, view_layer, obj, frame_numbers):
        self.scene, self.view_layer, self.obj, self.frame_numbers = scene, view_layer, obj, frame_numbers

    def __len__(self):
        return len(self.frame_numbers)

    def __getitem__(self, i):
        return geometry.read_frames(self.scene, self.obj, [self.frame_numbers[i]], view_layer=self.view_layer)[0]


class _TransferInputs:
    """What a transfer solves with, read and checked before any frame: the reference meshes (world
    space), the stored correspondence, the source map, the edit's target frames and the origin the
    solve is relative to (the target's)."""

    def __init__(self, scene, view_layer, settings, src, tgt, frames):
        from . import editing
        with live_guard.paused():  # no live-preview solve for a FRAME reference read with frame_set
            self.Vs, self.Fs = read_source_reference(scene, settings, src, view_layer)
        self.Vt, self.Ft = geometry.read_rest(tgt)
        self.corr = load_correspondence(scene, src, tgt, settings, self.Vs, self.Fs, self.Vt, self.Ft)
        # issue 12: the source's motion turned and scaled into the target's frame, from the markers on
        # the objects as they stand now (world space; a similarity's linear part ignores the origin)
        self.source_map = self.corr.source_map(self.Vs, self.Vt)
        # transfer with an edit of one source frame (issue 5; blender/editing.py): None when off
        self.target_frames = editing.transfer_target_frames(
            scene, src, frames, _LazyFrames(scene, view_layer, src, frames), self.Vs, self.Fs, self.Vt,
            self.Ft, self.corr.pairs, view_layer, source_map=self.source_map)
        # solve relative to the target's origin: float64 throughout, and far-away objects lose nothing
        self.origin = geometry.matrix_to_numpy(tgt.matrix_world)[:3, 3].copy()

    def factor(self, progress):
        """Worker step: the factored TransferSolver and its seconds."""
        from ..solver import TransferSolver
        t1 = time.perf_counter()
        solver = TransferSolver(self.Vt - self.origin, self.Ft, self.corr.pairs,
                                source_vertices=self.Vs - self.origin, source_triangles=self.Fs,
                                target_frames=self.target_frames, backend="auto", source_map=self.source_map)
        return solver, time.perf_counter() - t1


def _transfer_batches(scene, view_layer, settings, src, tgt, frames, inputs, sink, times):
    """Generator step of :func:`transfer_job`: read, solve and hand to ``sink`` (target local space)
    the frames batch by batch (:func:`batch_frames`, read into one buffer reused by every batch,
    in one reader scene: ``geometry.frame_reader``);
    the solver is factored after the first batch was read. ``times`` (dict) gets read_frames_s,
    factor_s and solve_s added; returns the core's timings."""
    n, nt = len(src.data.vertices), len(inputs.Vt)
    to_local = np.eye(4)
    to_local[:3, :3] = np.linalg.inv(geometry.matrix_to_numpy(tgt.matrix_world)[:3, :3])
    step = batch_frames(n, nt, len(frames))
    buffer = np.empty((min(step, len(frames)), n, 3))
    solved = np.empty((min(step, len(frames)), len(inputs.Vt), 3))  # reused by every batch
    solver, core_timings = None, {}
    # no live-preview solve for the source frames the job steps through; one reader scene for all
    # the batches (removed when the job ends, fails or is cancelled); the solver keeps its
    # scratch from batch to batch (streaming) and frees it when the job ends
    with live_guard.paused(), geometry.frame_reader(scene, view_layer, src, "source",
                                                    frames=len(frames)) as reader, \
            contextlib.ExitStack() as stack:
        for b0 in range(0, len(frames), step):
            batch = frames[b0:b0 + step]
            share = (b0, len(batch), len(frames))
            tr = time.perf_counter()
            X = yield from read_frames_stepwise(scene, view_layer, src, batch, "source",
                                                share=0.8 * len(batch) / len(frames),
                                                start=0.1 + 0.8 * b0 / len(frames), out=buffer,
                                                shift=inputs.origin, reader=reader)
            times["read_frames_s"] += time.perf_counter() - tr
            if solver is None:  # factor once, after the first batch was read
                solver, times["factor_s"] = yield Work(inputs.factor, "Factoring")
                stack.enter_context(solver.streaming())
                recheck_counts(settings, src, tgt, n, nt)

            def solve(progress, X=X, share=share):
                t1 = time.perf_counter()
                sub = lambda f, m="": progress(0.1 + 0.8 * (share[0] + f * share[1]) / share[2], m)  # noqa: E731
                return solver.transfer(X, progress=sub, out=solved[:len(X)]), time.perf_counter() - t1
            world_rel, dt = yield Work(solve, "Solving transfer")
            times["solve_s"] += dt
            core_timings.update(solver.timings)
            recheck_counts(settings, src, tgt, n, nt)
            sink.write(world_rel, to_local)  # (world - origin) in the target's local axes, float32
            del world_rel, X
    return core_timings


def local_frames(result, obj) -> np.ndarray:
    """The frames ``(k, n, 3)`` float32 (``obj``'s local space) that a shape-key :func:`transfer_job`
    wrote on ``obj``, read back from its keys (``result["keys"]``; the job itself keeps no copy: at
    700,000 vertices and 48 frames that is 400 MB)."""
    key = obj.data.shape_keys
    out = np.empty((len(result["keys"]), len(obj.data.vertices), 3), dtype=np.float32)
    for i, name in enumerate(result["keys"]):
        kb = key.key_blocks[name]
        getattr(kb, "points", kb.data).foreach_get("co", out[i].reshape(-1))
    return out


def world_frames(result, obj) -> np.ndarray:
    """The world-space frames ``(k, n, 3)`` float64 of a shape-key :func:`transfer_job` result on
    ``obj`` (:func:`local_frames` and the ``matrix_world`` of the job)."""
    M = result["matrix_world"]
    local = local_frames(result, obj)
    out = np.empty(local.shape)
    for i in range(len(local)):
        geometry.affine_into(M, local[i], out[i])
    return out


def transfer_job(scene, view_layer=None, blend_filepath=""):
    """Generator: transfer the source's animation over the frame range onto the target.

    Frames are read, solved and (point cache) written in batches (:func:`batch_frames`), so the
    memory of a point-cache job does not grow with the number of frames; shape-key output (every
    frame becomes a key in Blender anyway) is refused up front above ``safety``'s size limit.
    Every check (linked target, transform, size, cache path) is made before reading frames.
    """
    if view_layer is None:
        import bpy
        view_layer = bpy.context.view_layer
    settings = settings_of(scene)
    src, tgt = check_objects(settings)
    frames = settings.frame_numbers(scene)
    output = settings.output
    check_job_objects(src, tgt, output)
    if output != 'POINT_CACHE':
        safety.check_shape_key_size(len(frames), len(tgt.data.vertices))
    path = cache_path_for(settings, blend_filepath, tgt) if output == 'POINT_CACHE' else None
    t0 = time.perf_counter()
    inputs = _TransferInputs(scene, view_layer, settings, src, tgt, frames)
    M = geometry.matrix_to_numpy(tgt.matrix_world)
    times = {"inputs_s": time.perf_counter() - t0, "read_frames_s": 0.0, "factor_s": 0.0, "solve_s": 0.0}
    with pointcache.FrameSink(path, len(frames), len(inputs.Vt), frames[0],
                              nonfinite="The transfer produced non-finite positions (degenerate meshes?)") as sink:
        core_timings = yield from _transfer_batches(scene, view_layer, settings, src, tgt, frames, inputs,
                                                    sink, times)
    # ---- the scene changes only from here on
    t2 = time.perf_counter()
    warnings = []
    local = sink.take_frames()  # (the writer lets each frame go once its key holds it)
    live_guard.stop(tgt)  # Bake: a live target is restored (Live off) before the result is written
    keys = pointcache.write_result(tgt, local, frames, output, path, warnings=warnings, pc2_written=True)
    del local
    timings = dict(times, read_s=times["inputs_s"] + times["read_frames_s"],
                   write_s=sink.seconds + time.perf_counter() - t2, frames=len(frames))
    settings.transfer_timings = (f"{len(frames)} frames: read {timings['read_s']:.2f} s, factor "
                                 f"{timings['factor_s']:.2f} s, solve {timings['solve_s']:.2f} s, write "
                                 f"{timings['write_s']:.2f} s")
    result = {"timings": timings, "core_timings": core_timings, "frames": frames, "path": path,
              "warnings": warnings}
    if keys is not None:  # the keys written, in frame order (local_frames / world_frames read them back)
        result["keys"], result["matrix_world"] = keys, M
    return result
