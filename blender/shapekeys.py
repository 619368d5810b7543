"""Writing a transferred animation as one shape key per frame, named by its scene frame
(``DT 0001`` for frame 1, ``DT 0120`` for frame 120).

Each key is keyed to 1 on its own frame and 0 on the frames either side, with constant
interpolation, so playback shows exactly the transferred pose on every frame; before the first
and after the last frame the nearest transferred pose is held (as the point cache does).
Re-running replaces only the keys the add-on wrote (``safety.owned_keys``: listed on the Key and
unchanged since), never a user key of a similar name; a name taken by a user key is reported and
the add-on's key gets Blender's next free name. A key of the previous run whose name is wanted
again (the same frame) is rewritten in place, its settings reset to a new key's: Blender frees a
removed key's coordinates and a new key's are fresh memory, which at 700,000 vertices costs more
than writing them (page faults); the others are removed and new ones added.
"""
from __future__ import annotations

import numpy as np

from . import animation, safety
from .errors import BlenderInputError

DEFAULT_PREFIX = "DT "


def key_name(prefix: str, frame: int) -> str:
    """``key_name("DT ", 120) == "DT 0120"``: the key of scene frame 120 (sortable)."""
    return f"{prefix}{frame:04d}"


def transfer_keys(obj, prefix: str = DEFAULT_PREFIX):
    """The shape keys of ``obj`` written by a previous transfer (list of ShapeKey), found by the
    add-on's mark (``safety.owned_keys``), not by their names."""
    if obj.data.shape_keys is None:
        return []
    return safety.owned_keys(obj)


def remove_transfer_keys(obj, prefix: str = DEFAULT_PREFIX, keep=(), doomed=None) -> int:
    """Remove the keys of a previous transfer and their value F-curves; returns the number removed.
    ``keep``: names of those keys to leave in place (their F-curves are removed all the same: the
    caller rewrites them); ``doomed``: the keys of the previous transfer when already found."""
    key = obj.data.shape_keys
    if key is None:
        return 0
    doomed = transfer_keys(obj, prefix) if doomed is None else doomed
    paths = {f'key_blocks["{kb.name}"].value' for kb in doomed}
    animation.remove_fcurves(animation.fcurve_collection(key, 'KEY', create=False), lambda p: p in paths)
    keep = set(keep)
    gone = [kb for kb in doomed if kb.name not in keep]
    names = [kb.name for kb in gone]
    for kb in reversed(gone):
        obj.shape_key_remove(kb)
    if obj.data.shape_keys is not None:
        safety.forget_keys(obj.data.shape_keys, names)
    return len(gone)


def _reset_key(kb, basis):
    """Give a reused key of the add-on the settings of a new one (what ``shape_key_add`` makes)."""
    kb.relative_key = basis
    kb.vertex_group = ""
    kb.slider_max = max(kb.slider_max, 1.0)  # (each bound is clamped by the other: widen first)
    kb.slider_min = 0.0
    kb.slider_max = 1.0
    kb.interpolation = 'KEY_LINEAR'
    kb.mute = False
    for prop in ("lock_shape", "select"):  # (lock_shape: 4.x and later; select: 5.x)
        if hasattr(kb, prop):
            setattr(kb, prop, False)


def write_shape_keys(obj, frames_local, frame_numbers, prefix: str = DEFAULT_PREFIX, warnings=None):
    """Write ``frames_local`` (target local space) as shape keys on ``obj``: a ``(k, n, 3)`` array,
    or a list of ``k`` ``(n, 3)`` float32 arrays (``FrameSink.take_frames``) that is emptied as the
    keys are written: each frame is let go once its key holds it, so Blender's next key can take
    the memory just freed (fresh memory costs more than writing it: page faults, 7 ns a vertex of
    a key) and the frames and the keys are not all held at once.

    The key of scene frame ``f`` is named ``<prefix>{f:04d}`` and keyed to 1 at ``f`` and 0 at the
    frames either side (constant interpolation); the first and last keys stay at 1 before/after the
    range (the nearest pose is held).  Keys from a previous run are replaced (rewritten in place
    where their name is wanted again); other shape keys and other animation are left alone.  A name
    already taken by a key the add-on did not make is kept by that key: the new key gets the next
    free name and a line goes to ``warnings`` (a list). Bad data (a wrong shape, a non-finite
    value) is refused before anything changes. Returns the list of key names.
    """
    frame_numbers = [int(f) for f in frame_numbers]
    rows, flat = _checked_frames(frames_local, len(frame_numbers), len(obj.data.vertices))
    wanted = [key_name(prefix, f) for f in frame_numbers]
    previous = transfer_keys(obj, prefix)
    wanted_set = set(wanted)
    reuse = {kb.name: kb for kb in previous if kb.name in wanted_set}  # (names are unique on a Key)
    remove_transfer_keys(obj, prefix, keep=reuse, doomed=previous)
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    key = obj.data.shape_keys
    reuse = {name: key.key_blocks[name] for name in reuse}  # (fresh references after the removals)
    names, clashes = _write_keys(obj, key, wanted, reuse, rows, flat)
    _key_frames(key, names, frame_numbers, prefix)
    obj.data.update()
    if clashes and warnings is not None:
        shown = ", ".join(f"'{a}' -> '{b}'" for a, b in clashes[:3]) + (" ..." if len(clashes) > 3 else "")
        warnings.append(f"{len(clashes)} shape key name(s) on '{obj.name}' belong to keys the add-on did not "
                        f"make (left untouched); its keys were named {shown}")
    return names


def _checked_frames(frames_local, k, n):
    """(rows, flat) for the frames of :func:`write_shape_keys`: rows the caller's list (or None
    for an array) and ``flat(i)`` frame i as float32 (3 n,) (no copy when float32). Refuses a
    wrong shape or a non-finite value (BlenderInputError) before anything changes."""
    if isinstance(frames_local, list):
        rows = frames_local
        shapes = {np.shape(r) for r in rows}
        shape = (len(rows),) + (shapes.pop() if len(shapes) == 1 else (-1,) if rows else (n, 3))
    else:
        frames_local = np.asarray(frames_local)
        rows, shape = None, frames_local.shape
    if len(shape) != 3 or shape[1:] != (n, 3) or k != shape[0]:
        raise BlenderInputError(f"Shape-key data has shape {shape}, expected ({k}, {n}, 3)")

    def flat(i):
        return np.asarray(rows[i] if rows is not None else frames_local[i], dtype=np.float32).reshape(-1)
    if not all(np.isfinite(flat(i)).all() for i in range(shape[0])):  # (key by key: no (k, n, 3) mask)
        raise BlenderInputError("The transferred positions contain NaN or infinite values")
    return rows, flat


def _write_keys(obj, key, wanted, reuse, rows, flat):
    """Write frame i into the key named ``wanted[i]`` (a reused key of the previous run, or a new
    one), each marked as the add-on's while its frame is in the cache; a listed frame is let go
    once its key holds it. Returns (the keys' names, [(wanted, given)] for names taken by keys
    the add-on did not make)."""
    basis = key.reference_key
    names, made, marks, clashes = [], [], [], []
    for i, name in enumerate(wanted):
        kb = reuse.get(name)
        if kb is None:
            kb = obj.shape_key_add(name=name, from_mix=False)
        _reset_key(kb, basis)
        co = flat(i)
        getattr(kb, "points", kb.data).foreach_set("co", co)  # ``points``: the fast path (4.1+)
        marks.append(safety.coordinate_mark(co))
        del co
        if rows is not None:
            rows[i] = None  # (this frame's memory goes back for the next key)
        kb.value = 0.0
        if kb.name != name:
            clashes.append((name, kb.name))
        names.append(kb.name)
        made.append(kb)
    if rows is not None:
        rows.clear()
    safety.mark_keys(key, made, marks=marks)
    return names, clashes


def _key_frames(key, names, frame_numbers, prefix):
    """Key each named key to 1 at its frame and 0 at the frames either side (constant); the
    first and last stay at 1 before/after the range."""
    container = animation.fcurve_collection(key, 'KEY', create=True)
    group = prefix.strip() or "DT"
    last = len(frame_numbers) - 1
    for i, (name, f) in enumerate(zip(names, frame_numbers)):
        fc = animation.new_fcurve(container, f'key_blocks["{name}"].value', 0, group)
        if last == 0:
            fr, vals = [f], [1.0]
        elif i == 0:
            fr, vals = [f, f + 1], [1.0, 0.0]
        elif i == last:
            fr, vals = [f - 1, f], [0.0, 1.0]
        else:
            fr, vals = [f - 1, f, f + 1], [0.0, 1.0, 0.0]
        animation.set_keyframes(fc, fr, vals, 'CONSTANT')
