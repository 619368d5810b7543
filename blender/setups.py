"""Several transfer setups per .blend (``scene.deformation_transfer_setups``).

``scene.deformation_transfer`` stays the *active* setup: every job, panel and script uses it as
before.  The list holds one :class:`DT_Setup` per setup, each with the full state of one
(``state``: a ``DT_Settings`` copy — source, target, source kind and key list or frame range,
markers, fit settings, output) and its correspondence (the ID property ``storage.KEY`` on the
item).  Activating a setup first stores the live state (and ``scene[storage.KEY]``) into the item
it came from (``scene.deformation_transfer_setup_loaded``), then copies the chosen item into the
live state.  An empty list means one implicit setup, the live state: files made before the list
existed open unchanged, and the first Add turns their state into the list's first item.
"""
from __future__ import annotations

import bpy

from . import storage
from .errors import BlenderInputError
from .jobs import Step, Work

SETUPS = "deformation_transfer_setups"
INDEX = "deformation_transfer_setup_index"
LOADED = "deformation_transfer_setup_loaded"

_guard = [False]


# ------------------------------------------------------------------------------ copying state
def copy_group(src, dst):
    """Copy every RNA property of the PropertyGroup ``src`` into ``dst`` (same type), recursing
    into nested groups and collections; ID pointers are copied as pointers.  Extra ID
    properties on ``src`` (not RNA-defined) are copied too, and ``dst``'s extra ones removed."""
    rna_ids = set()
    for prop in src.bl_rna.properties:
        pid = prop.identifier
        if pid == "rna_type":
            continue
        rna_ids.add(pid)
        if prop.type == 'COLLECTION':
            a, b = getattr(src, pid), getattr(dst, pid)
            b.clear()
            for item in a:
                copy_group(item, b.add())
            continue
        if prop.type == 'POINTER':
            val = getattr(src, pid)
            if isinstance(val, bpy.types.PropertyGroup):
                copy_group(val, getattr(dst, pid))
                continue
            if prop.is_readonly:
                continue
            setattr(dst, pid, val)
            continue
        if prop.is_readonly:
            continue
        setattr(dst, pid, getattr(src, pid))
    extra_src = [k for k in src.keys() if k not in rna_ids]
    for k in [k for k in dst.keys() if k not in rna_ids and k not in extra_src]:
        del dst[k]
    for k in extra_src:
        dst[k] = src[k]


def _copy_corr(src_holder, dst_holder):
    if storage.KEY in src_holder.keys():
        dst_holder[storage.KEY] = src_holder[storage.KEY]
    elif storage.KEY in dst_holder.keys():
        del dst_holder[storage.KEY]


# ------------------------------------------------------------------------------ the list
def items(scene):
    return getattr(scene, SETUPS)


def default_name(scene, settings=None):
    s = settings if settings is not None else scene.deformation_transfer
    if s.source is not None and s.target is not None:
        base = f"{s.source.name} -> {s.target.name}"
    else:
        base = f"Setup {len(items(scene)) + 1}"
    names = {it.name for it in items(scene)}
    name, i = base, 2
    while name in names:
        name, i = f"{base} {i}", i + 1
    return name


def _set_index(scene, i):
    _guard[0] = True
    try:
        setattr(scene, INDEX, i)
    finally:
        _guard[0] = False


def ensure_list(scene):
    """An empty list gets its first item: the live state (the file's one setup)."""
    col = items(scene)
    if len(col) == 0:
        item = col.add()
        item.name = default_name(scene)
        store_active(scene, 0)
        setattr(scene, LOADED, 0)
        _set_index(scene, 0)
    return col


def store_active(scene, index=None):
    """Copy the live state (and its correspondence) into the item it belongs to."""
    col = items(scene)
    i = getattr(scene, LOADED) if index is None else index
    if 0 <= i < len(col):
        copy_group(scene.deformation_transfer, col[i].state)
        _copy_corr(scene, col[i])


def activate(scene, i):
    """Make setup ``i`` the active one (its state into ``scene.deformation_transfer``)."""
    col = items(scene)
    if not 0 <= i < len(col):
        raise BlenderInputError(f"There is no setup {i + 1} (the file has {len(col)})")
    loaded = getattr(scene, LOADED)
    if loaded != i:
        store_active(scene)
        copy_group(col[i].state, scene.deformation_transfer)
        _copy_corr(col[i], scene)
        setattr(scene, LOADED, i)
        from . import pipeline
        pipeline.note_geometry_update()
    if getattr(scene, INDEX) != i:
        _set_index(scene, i)


def on_index(scene, context):
    """Update of the setup index (``properties``): activate the chosen setup."""
    if _guard[0]:
        return
    col = items(scene)
    i = getattr(scene, INDEX)
    if 0 <= i < len(col):
        activate(scene, i)


def add(scene, duplicate=False):
    """Add a setup (empty, or a copy of the active one) and activate it; returns its index."""
    ensure_list(scene)
    store_active(scene)
    col = items(scene)
    item = col.add()
    src = col[getattr(scene, LOADED)]
    if duplicate:
        copy_group(src.state, item.state)
        _copy_corr(src, item)
        base = src.name + " copy"
        names = {it.name for it in col if it != item}
        item.name, n = base, 2
        while item.name in names:
            item.name, n = f"{base} {n}", n + 1
    else:
        item.name = default_name(scene, item.state)
    i = len(col) - 1
    activate(scene, i)
    return i


def remove(scene, i=None):
    """Remove setup ``i`` (default: the active one); the next one becomes active.  The last
    setup cannot be removed."""
    col = items(scene)
    if len(col) <= 1:
        raise BlenderInputError("The last setup cannot be removed")
    i = getattr(scene, LOADED) if i is None else i
    loaded = getattr(scene, LOADED)
    if i == loaded:
        nxt = min(i, len(col) - 2)
        col.remove(i)
        setattr(scene, LOADED, -1)  # the live state belonged to the removed one: not stored back
        activate(scene, nxt)
    else:
        store_active(scene)
        col.remove(i)
        if loaded > i:
            setattr(scene, LOADED, loaded - 1)
        _set_index(scene, getattr(scene, LOADED))


def find(scene, name):
    for i, it in enumerate(items(scene)):
        if it.name == name:
            return i
    return None


# ------------------------------------------------------------------------------ jobs
def transfer_job_for_active(scene, view_layer=None, blend_filepath="", pattern=None):
    """The active setup's transfer: named shape keys or the animation, by its source kind."""
    settings = scene.deformation_transfer
    if settings.source_kind == 'SHAPE_KEYS':
        from . import shapekey_transfer
        return shapekey_transfer.transfer_job(scene, view_layer, pattern=pattern)
    from . import pipeline
    return pipeline.transfer_job(scene, view_layer, blend_filepath)


class _Failed:
    __slots__ = ("exc",)

    def __init__(self, exc):
        self.exc = exc


def _scaled(gen, lo, hi):
    """Run the job generator ``gen`` as a part ``lo..hi`` of a bigger job's progress; an input
    error of its heavy part is raised here (not out of the runner)."""
    def scale(f):
        return lo + (hi - lo) * float(f)
    value = None
    try:
        while True:
            item = gen.send(value)
            value = None
            if isinstance(item, Step):
                value = yield Step(scale(item.fraction), item.message)
            elif isinstance(item, Work):
                def fn(progress, _fn=item.fn):
                    try:
                        return _fn(lambda f, m="": progress(scale(f), m))
                    except (ValueError, ReferenceError) as exc:
                        return _Failed(exc)
                value = yield Work(fn, item.label)
                if isinstance(value, _Failed):
                    raise value.exc
            else:
                value = yield item
    except StopIteration as stop:
        return stop.value
    finally:
        gen.close()


def transfer_all_job(scene, view_layer=None, blend_filepath="", done=None):
    """Generator: every setup's transfer in turn (one progress bar).  A setup that fails its
    checks is reported by name and the others are still done; the active setup is restored.

    ``done`` (a list) receives the names of the setups finished so far (for a cancel report).
    Returns ``{"done": [(name, result)], "failed": [(name, message)]}``.
    """
    col = items(scene)
    done = [] if done is None else done
    if len(col) == 0:
        res = yield from _scaled(transfer_job_for_active(scene, view_layer, blend_filepath), 0.0, 1.0)
        done.append("(this file's setup)")
        return {"done": [("(this file's setup)", res)], "failed": []}
    original = getattr(scene, LOADED)
    if not 0 <= original < len(col):
        original = max(0, min(getattr(scene, INDEX), len(col) - 1))
    store_active(scene)
    out, failed = [], []
    k = len(col)
    try:
        for i in range(k):
            name = col[i].name
            activate(scene, i)
            try:
                gen = transfer_job_for_active(scene, view_layer, blend_filepath)
                res = yield from _scaled(gen, i / k, (i + 1) / k)
            except ReferenceError:
                failed.append((name, "an object it uses was removed"))
                continue
            except ValueError as exc:
                failed.append((name, str(exc)))
                continue
            finally:
                store_active(scene)
            out.append((name, res))
            done.append(name)
    finally:
        activate(scene, original)
    return {"done": out, "failed": failed}
