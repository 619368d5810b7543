"""Named shape-key transfer: the source's shape keys become target keys of the same names.

For each chosen source key the pose it shows alone at 1 (Basis + key - its relative key, times
the weights of the key's vertex group when it has one) is transferred through the stored
correspondence (one batched :class:`~..solver.TransferSolver` solve for all keys), and written
as the target key of that name, relative to the target key of the source's relative key's name,
so that alone at 1 it shows the transferred pose (:mod:`..solver.blendshapes`).  New keys copy
the source key's ``slider_min``/``slider_max``, ``interpolation``, ``mute`` and ``value``, and
its driver (``key_blocks["NAME"].value``) with the
expression and variables; variables pointing at the source's shape-key datablock are re-pointed
at the target's.  A source key's vertex group is baked into the transferred pose (the target key
gets none).

Ownership mark: the target's ``Key`` datablock holds the ID property :data:`MARK`,
``{target key name: {"source": source key name, "checksum": digest}}`` for the keys this add-on
wrote (a digest of the float32 coordinates written, :func:`..solver.blendshapes.data_checksum`).
It is re-validated on every run: an entry whose key is gone or whose coordinates differ from
what was written (the user sculpted or recreated it) is dropped, and that key counts as the
user's.  Re-running rewrites only the
coordinates (and relative key) of owned keys, keeping their names, values, mute, slider ranges,
drivers and animation; user keys with a chosen name are left alone (reported) unless
``overwrite_user_keys`` is on.  The target's reference (Basis) key is never written.
"""
from __future__ import annotations

import fnmatch
import time

import numpy as np

from . import geometry, live_guard
from .errors import BlenderInputError
from .jobs import Step, Work

MARK = "deformation_transfer_shape_keys"


# ------------------------------------------------------------------------------ choosing keys
def source_key_blocks(obj):
    """The object's shape keys other than its reference (Basis) key, in order."""
    key = obj.data.shape_keys if obj is not None and obj.type == 'MESH' else None
    if key is None:
        return []
    ref = key.reference_key
    return [kb for kb in key.key_blocks if kb != ref]


def matches_filter(name: str, pattern: str) -> bool:
    """``pattern``: comma-separated fnmatch patterns (``*``, ``?``, ``[..]``, case-insensitive);
    a part without wildcards matches names containing it; empty matches everything."""
    parts = [p.strip() for p in (pattern or "").split(",") if p.strip()]
    if not parts:
        return True
    low = name.lower()
    for p in parts:
        p = p.lower()
        if any(c in p for c in "*?["):
            if fnmatch.fnmatchcase(low, p):
                return True
        elif p in low:
            return True
    return False


def sync_key_list(options, src):
    """Make ``options.choices`` list the source's keys (new ones checked), keeping the choices of
    keys already listed; entries of keys the source no longer has are removed."""
    names = [kb.name for kb in source_key_blocks(src)]
    have = {c.name: c.use for c in options.choices}
    if [c.name for c in options.choices] == names:
        return
    options.choices.clear()
    for n in names:
        item = options.choices.add()
        item.name = n
        item.use = have.get(n, True)


def chosen_names(settings, src, pattern=None):
    """Names of the source keys to transfer (source order): listed as used (keys not listed yet
    count as used) and matching the filter (``pattern`` overrides ``shape_keys.key_filter``)."""
    opts = settings.shape_keys
    key = src.data.shape_keys
    blocks = source_key_blocks(src)
    if key is None or not blocks:
        raise BlenderInputError(f"The source '{src.name}' has no shape keys to transfer (besides its Basis)")
    if not key.use_relative:
        raise BlenderInputError(f"The source '{src.name}' uses absolute shape keys (Relative is off): "
                                "only relative shape keys can be transferred")
    use = {c.name: c.use for c in opts.choices}
    pat = opts.key_filter if pattern is None else pattern
    names = [kb.name for kb in blocks if use.get(kb.name, True) and matches_filter(kb.name, pat)]
    if not names:
        why = f" matching '{pat}'" if pat else ""
        raise BlenderInputError(f"No shape key of '{src.name}'{why} is chosen")
    return names


# ------------------------------------------------------------------------------ reading
def _points(kb, n, owner):
    """The key's point collection, checked to have ``n`` points.  ``ShapeKey.points`` (Blender
    4.1+) is the bulk-access view of the key's coordinates: its ``foreach_get``/``foreach_set``
    of a float32 buffer is one copy, where ``ShapeKey.data`` goes point by point (about 2 ms
    per key of 22,000 vertices, a fifth of the shape-key benchmark)."""
    pts = kb.points
    if len(pts) != n:
        raise BlenderInputError(f"The shape key '{kb.name}' of '{owner}' has {len(pts)} vertices, "
                                f"the mesh has {n}")
    return pts


def _co(kb, n, owner, out=None):
    """The key's coordinates ``(n, 3)`` float32 (into ``out``, C-contiguous float32, if given)."""
    pts = _points(kb, n, owner)
    a = np.empty((n, 3), dtype=np.float32) if out is None else out
    pts.foreach_get("co", a.reshape(-1))
    return a


def _set_co(kb, co):
    """Write ``co`` (n, 3) C-contiguous float32 into the key (the count checked by the caller)."""
    kb.points.foreach_set("co", co.reshape(-1))


def read_source_keys(src, names):
    """The chosen keys' poses, local space: ``(order, info, poses (k,n,3) float64, basis (n,3))``.

    ``order`` are the names in write order (each after the chosen key it is relative to);
    ``info[name]`` the key's properties (relative, slider range, interpolation, mute, value).
    """
    from ..solver.blendshapes import ShapeKeyError, key_poses, relative_order
    key = src.data.shape_keys
    ref = key.reference_key
    relmap = {kb.name: kb.relative_key.name for kb in key.key_blocks if kb != ref}
    try:
        order = relative_order(names, relmap, ref.name)
    except ShapeKeyError as exc:
        raise BlenderInputError(f"'{src.name}': {exc}") from None
    n = len(src.data.vertices)
    # every key needed (the chosen ones and the keys they are relative to) read once, straight
    # into one float32 block; row 0 is the Basis
    need = [ref.name] + list(order) + sorted({relmap[nm] for nm in order} - set(order) - {ref.name})
    row = {nm: i for i, nm in enumerate(need)}
    block = np.empty((len(need), n, 3), dtype=np.float32)
    for nm, i in row.items():
        _co(ref if i == 0 else key.key_blocks[nm], n, src.name, out=block[i])
    basis = block[0].astype(np.float64)
    K = block[[row[nm] for nm in order]]
    R = block[[row[relmap[nm]] for nm in order]]
    groups = {nm: key.key_blocks[nm].vertex_group for nm in order}
    W = None
    if any(g and src.vertex_groups.get(g) is not None for g in groups.values()):
        W = np.ones((len(order), n))
        cache_w = {}
        for i, nm in enumerate(order):
            g = groups[nm]
            if g and src.vertex_groups.get(g) is not None:
                if g not in cache_w:
                    cache_w[g] = group_weights(src, g)
                W[i] = cache_w[g]
    poses = key_poses(basis, K, R, W)
    info = {}
    for nm in order:
        kb = key.key_blocks[nm]
        info[nm] = {"relative": None if kb.relative_key == ref else kb.relative_key.name,
                    "slider_min": kb.slider_min, "slider_max": kb.slider_max,
                    "interpolation": kb.interpolation, "mute": kb.mute, "value": kb.value}
    return order, info, poses, basis


def group_weights(obj, name) -> np.ndarray:
    """Per-vertex weights ``(n,)`` of the vertex group ``name`` (0 where a vertex is not in it).

    Blender has no bulk access to vertex-group weights, so this walks the vertices once per
    group (only for keys that have a vertex group)."""
    idx = obj.vertex_groups[name].index
    w = np.zeros(len(obj.data.vertices))
    for v in obj.data.vertices:
        for g in v.groups:
            if g.group == idx:
                w[v.index] = g.weight
    return w


# ------------------------------------------------------------------------------ ownership mark
def owned_keys(tgt):
    """``{target key name: source key name}`` of the keys this add-on wrote that still hold what
    was written (the mark re-validated against the target's keys; nothing is changed)."""
    from ..solver.blendshapes import data_checksum
    key = tgt.data.shape_keys if tgt is not None and tgt.type == 'MESH' else None
    if key is None or MARK not in key.keys():
        return {}
    n = len(tgt.data.vertices)
    out = {}
    mark = key[MARK]
    for name in mark.keys():
        kb = key.key_blocks.get(name)
        entry = mark[name]
        if kb is None or kb == key.reference_key or len(kb.data) != n:
            continue
        try:
            want = str(entry["checksum"])
            src_name = str(entry["source"])
        except (KeyError, TypeError, ValueError):
            continue
        if data_checksum(_co(kb, n, tgt.name)) == want:
            out[name] = src_name
    return out


def _write_mark(key, entries):
    key[MARK] = {name: {"source": src, "checksum": chk} for name, (src, chk) in entries.items()}


# ------------------------------------------------------------------------------ drivers
def _driver_fcurve(id_data, path):
    adt = id_data.animation_data
    return adt.drivers.find(path) if adt is not None else None


_TARGET_PROPS = ("id_type", "id", "data_path", "bone_target", "transform_type", "rotation_mode",
                 "transform_space", "context_property", "use_fallback_value", "fallback_value")


def copy_driver(src_fc, tgt_kb, src_key, tgt_key):
    """Copy the driver F-curve ``src_fc`` onto ``tgt_kb.value``; variable targets that are the
    source's Key datablock become ``tgt_key``.  Returns the new F-curve."""
    fc = tgt_kb.driver_add("value")
    sd, d = src_fc.driver, fc.driver
    d.type = sd.type
    d.use_self = sd.use_self
    for v in list(d.variables):
        d.variables.remove(v)
    for sv in sd.variables:
        v = d.variables.new()
        v.name = sv.name
        v.type = sv.type
        for st, t in zip(sv.targets, v.targets):
            for prop in _TARGET_PROPS:
                if not hasattr(st, prop):  # DriverTarget's properties differ between Blender versions
                    continue
                val = getattr(st, prop)
                if prop == "id" and val is not None and val == src_key:
                    val = tgt_key
                try:
                    setattr(t, prop, val)
                except (AttributeError, TypeError, ValueError):
                    pass  # read-only for this variable type (id_type outside SINGLE_PROP ...)
    d.expression = sd.expression
    for m in list(fc.modifiers):
        fc.modifiers.remove(m)
    for sm in src_fc.modifiers:
        m = fc.modifiers.new(sm.type)
        for p in sm.bl_rna.properties:
            if p.is_readonly or p.identifier in ("rna_type", "type", "active", "show_expanded"):
                continue
            try:
                setattr(m, p.identifier, getattr(sm, p.identifier))
            except (AttributeError, TypeError, ValueError):
                pass
    kp = src_fc.keyframe_points
    while len(fc.keyframe_points):  # driver_add may give the new curve points of its own
        fc.keyframe_points.remove(fc.keyframe_points[0], fast=True)
    if len(kp):
        fc.keyframe_points.add(len(kp))
        for attr, width in (("co", 2), ("handle_left", 2), ("handle_right", 2)):
            buf = np.empty(len(kp) * width, dtype=np.float32)
            kp.foreach_get(attr, buf)
            fc.keyframe_points.foreach_set(attr, buf)
        for a, b in zip(kp, fc.keyframe_points):
            b.interpolation = a.interpolation
            b.handle_left_type, b.handle_right_type = a.handle_left_type, a.handle_right_type
        fc.update()
    fc.extrapolation = src_fc.extrapolation
    fc.mute = src_fc.mute
    return fc


# ------------------------------------------------------------------------------ writing
def plan(tgt, order, info, overwrite_user_keys=False):
    """What happens to each chosen name on the target (no change made):
    ``{name: 'NEW' | 'UPDATE' | 'OVERWRITE' | 'SKIP_USER' | 'SKIP_BASIS'}`` plus the owned map.

    Raises :class:`BlenderInputError` when a key's relative key is neither chosen nor on the target.
    """
    key = tgt.data.shape_keys
    owned = owned_keys(tgt)
    actions = {}
    for name in order:
        kb = key.key_blocks.get(name) if key is not None else None
        if kb is None:
            actions[name] = 'NEW'
        elif kb == key.reference_key:
            actions[name] = 'SKIP_BASIS'
        elif name in owned:
            actions[name] = 'UPDATE'
        else:
            actions[name] = 'OVERWRITE' if overwrite_user_keys else 'SKIP_USER'
    chosen = set(order)
    for name in order:
        rel = info[name]["relative"]
        if rel is None or rel in chosen:
            continue
        if key is None or key.key_blocks.get(rel) is None:
            raise BlenderInputError(f"The shape key '{name}' is relative to '{rel}', which is neither "
                                    f"chosen nor a shape key of '{tgt.name}': choose '{rel}' too")
    return actions, owned


def write_keys(tgt, src, order, info, poses_local, actions, owned, to_local=None):
    """Write the transferred poses ``(k, n, 3)`` (target local space, in ``order``) as shape keys.
    ``to_local`` ``(4, 4)``: the poses are in world space and each is taken to the target's local
    space just before its key is written (no second (k, n, 3) array: at 350k vertices and 52
    keys its fresh memory cost up to a second).

    Returns ``{"created", "updated", "skipped", "orphaned"}`` lists of names.
    """
    from ..solver.blendshapes import affine, data_checksum, key_data_for_poses
    n = len(tgt.data.vertices)
    if tgt.data.shape_keys is None:
        tgt.shape_key_add(name="Basis", from_mix=False)
    key = tgt.data.shape_keys
    ref = key.reference_key
    basis = _co(ref, n, tgt.name).astype(np.float64)
    src_key = src.data.shape_keys
    entries = {nm: (s, None) for nm, s in owned.items()}
    created, updated, skipped = [], [], []
    for i, name in enumerate(order):
        act = actions[name]
        if act in ('SKIP_USER', 'SKIP_BASIS'):
            skipped.append(name)
            continue
        meta = info[name]
        rel_kb = ref if meta["relative"] is None else key.key_blocks[meta["relative"]]
        rel_co = basis if rel_kb == ref else _co(rel_kb, n, tgt.name).astype(np.float64)
        pose = poses_local[i:i + 1] if to_local is None else affine(to_local, poses_local[i:i + 1])
        data = key_data_for_poses(pose, basis, rel_co[None])[0].astype(np.float32)
        del pose
        if act == 'NEW':
            kb = tgt.shape_key_add(name=name, from_mix=False)
            if kb.name != name:  # cannot happen (the name was free); never write another key
                tgt.shape_key_remove(kb)
                raise BlenderInputError(f"Could not create the shape key '{name}' on '{tgt.name}'")
        else:
            kb = key.key_blocks[name]
        kb.relative_key = rel_kb
        _points(kb, n, tgt.name)
        _set_co(kb, data)
        if act in ('NEW', 'OVERWRITE'):
            kb.slider_max = 10.0
            kb.slider_min = meta["slider_min"]
            kb.slider_max = meta["slider_max"]
            kb.interpolation = meta["interpolation"]
            kb.mute = meta["mute"]
            kb.value = meta["value"]
            src_fc = _driver_fcurve(src_key, src_key.key_blocks[name].path_from_id("value"))
            if src_fc is not None and _driver_fcurve(key, kb.path_from_id("value")) is None:
                copy_driver(src_fc, kb, src_key, key)
        (created if act == 'NEW' else updated).append(name)
        entries[name] = (name, data_checksum(data))
    for nm, (s, chk) in list(entries.items()):
        if chk is None:  # owned, not written this run: keep its checksum as it is now
            entries[nm] = (s, data_checksum(_co(key.key_blocks[nm], n, tgt.name)))
    _write_mark(key, entries)
    src_names = {kb.name for kb in source_key_blocks(src)}
    orphaned = sorted(nm for nm, s in owned.items() if s not in src_names)
    tgt.data.update()
    return {"created": created, "updated": updated, "skipped": skipped, "orphaned": orphaned}


# ------------------------------------------------------------------------------ the job
_solver_cache = {}


def clear_solver_cache():
    """Forget the kept solver (the next transfer builds and factors its system again; also when
    the add-on is unregistered)."""
    _solver_cache.clear()


def cached_solver(Vt, Ft, Vs, Fs, corr):
    """The factored :class:`~..solver.TransferSolver` for these reference meshes (world space)
    and correspondence, and whether it was cached: ``(solver, cached)``.  The last one is kept,
    so re-running the same setup skips the factoring; the key is a digest of every input array,
    so any change builds a new one."""
    import hashlib

    from ..solver import TransferSolver
    h = hashlib.blake2b(digest_size=20)
    for a in (Vt, Ft, Vs, Fs, corr.pairs):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    # issue 12: the source turned and scaled into the target's frame by the markers (objects as now)
    smap = corr.source_map(Vs, Vt)
    scale = corr.motion_scale if smap is None else 1.0
    key = (h.hexdigest(), scale, None if smap is None else smap.tobytes())
    solver = _solver_cache.get(key)
    if solver is not None:
        return solver, True
    _solver_cache.clear()
    # Factored on a worker thread while this thread reads the keys and makes the source operators
    # (issue 13's benchmark, the first run after Fit). "auto" in the background is a backend that
    # releases the GIL (sparse.resolve_backend): CHOLMOD through ctypes where it checks out (its
    # back-substitutions then run on two threads of their own), else SuperLU (whose worker then
    # back-substitutes batch after batch beside the right-hand sides). At production sizes CHOLMOD
    # is the one that scales (52 keys onto 350k target vertices: see the README).
    solver = TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                            backend="auto", motion_scale=scale, source_map=smap,
                            factor_in_background=True)
    _solver_cache[key] = solver
    return solver, False


def transfer_job(scene, view_layer=None, pattern=None):
    """Generator (:mod:`.jobs`): transfer the chosen source shape keys onto the target.

    Every check (objects, keys, relative structure, correspondence, target names) is made before
    the scene changes; the keys are written only in the last step.
    """
    from . import pipeline
    from ..solver.blendshapes import affine
    settings = pipeline.settings_of(scene)
    src, tgt = pipeline.check_objects(settings)
    if settings.source_reference != 'REST':
        raise BlenderInputError("Shape-key transfer uses the source's Basis as its reference: set the "
                                "source Reference to 'Undeformed mesh' (and Fit again)")
    t0 = time.perf_counter()
    names = chosen_names(settings, src, pattern)
    Ms = geometry.matrix_to_numpy(src.matrix_world)
    Vs, Fs, Vt, Ft, corr = _reference_meshes(scene, settings, src, tgt)
    # The solver first (it reads nothing from the scene): a new one factors its system on a
    # worker thread while the keys are read here and the right-hand sides are made in the work.
    t1 = time.perf_counter()
    solver, cached = cached_solver(Vt, Ft, Vs, Fs, corr)
    t_build = time.perf_counter() - t1
    before = dict(solver.timings) if cached else {}  # the solver's phase seconds add up over runs
    order, info, poses_local, _basis = read_source_keys(src, names)
    if len(Vs) != poses_local.shape[1]:
        raise BlenderInputError(f"Stale correspondence: made for {corr.source_counts[0]} source "
                                f"vertices, '{src.name}' has {len(Vs)}: Fit again")
    actions, owned = plan(tgt, order, info, bool(settings.shape_keys.overwrite_user_keys))
    poses_world = affine(Ms, poses_local)
    n_src, n_tgt = len(src.data.vertices), len(tgt.data.vertices)
    t_read = time.perf_counter() - t0 - t_build
    yield Step(0.3, f"Read {len(order)} shape keys")

    def work(progress):
        t2 = time.perf_counter()
        progress(0.5, "Solving")
        out = solver.transfer(poses_world, progress=progress)
        return out, time.perf_counter() - t2
    world, t_transfer = yield Work(work, "Solving shape-key transfer")
    t_solve = t_build + t_transfer
    pipeline.recheck_counts(settings, src, tgt, n_src, n_tgt)
    world = np.asarray(world)
    if not np.all(np.isfinite(world)):
        raise BlenderInputError("The transfer produced non-finite positions (degenerate meshes?)")
    to_local = np.linalg.inv(geometry.matrix_to_numpy(tgt.matrix_world))
    # ---- the scene changes only from here on
    t2 = time.perf_counter()
    live_guard.stop(tgt)  # as a Bake: a live target is restored (Live off) before its keys are written
    res = write_keys(tgt, src, order, info, world, actions, owned, to_local=to_local)
    t_write = time.perf_counter() - t2
    timings = _timings(solver, cached, before, t0, read_s=t_read, solve_s=t_solve, build_s=t_build,
                       write_s=t_write, keys=len(order))
    settings.transfer_timings = (f"{len(order)} shape keys: read {t_read:.2f} s, solve {t_solve:.2f} s, "
                                 f"write {t_write:.2f} s")
    res.update({"timings": timings, "order": order, "result_world": world, "shape_keys": True})
    return res


def _reference_meshes(scene, settings, src, tgt):
    """The source's Basis and the target's rest mesh (world space) and their stored
    correspondence, checked against the source's vertex count."""
    from . import pipeline
    Vs, Fs = geometry.read_rest(src)
    Vt, Ft = geometry.read_rest(tgt)
    corr = pipeline.load_correspondence(scene, src, tgt, settings, Vs, Fs, Vt, Ft)
    if corr.source_counts[0] != len(Vs):
        raise BlenderInputError(f"Stale correspondence: made for {corr.source_counts[0]} source "
                                f"vertices, '{src.name}' has {len(Vs)}: Fit again")
    return Vs, Fs, Vt, Ft, corr


def _timings(solver, cached, before, t0, **seconds):
    """The job's timings. solve_s: wall seconds in the solver (building the system, then
    transfer(): waiting for the factor, source operators, right-hand sides, back-substitutions,
    placement); phases: the solver's own seconds per phase, which overlap (the factor and the
    back-substitutions run on a worker thread), for this run when the solver was new (else its
    first run's)."""
    return dict(seconds, factor_cached=cached,
                factor_s=0.0 if cached else solver.timings.get("factor", 0.0),
                phases={k: v - before.get(k, 0.0) for k, v in solver.timings.items()},
                total_s=time.perf_counter() - t0)


def done_message(res) -> str:
    t = res["timings"]
    return (f"Transferred {t['keys']} shape keys ({len(res['created'])} new, {len(res['updated'])} "
            f"updated; read {t['read_s']:.2f} s, solve {t['solve_s']:.2f} s, write {t['write_s']:.2f} s)")


def _names(names, limit=8):
    shown = ", ".join(f"'{n}'" for n in names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def warnings(res) -> list:
    out = []
    if res.get("skipped"):
        out.append(f"Left alone (your own keys of the same name; turn on Overwrite user keys to replace "
                   f"them): {_names(res['skipped'])}")
    if res.get("orphaned"):
        out.append(f"Made from source keys that are gone or renamed, left as they are: "
                   f"{_names(res['orphaned'])}")
    return out
