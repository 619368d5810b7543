"""A snapshot of everything of the user's a job could change (issue 10): every mesh, shape key, action
(legacy F-curves on 4.2/4.3, slotted layers/strips/channel bags on 4.4+; ``Action.fcurves`` is gone
in 5.0), modifier and custom property, plus the files of chosen folders.

    before = snapshot(folders=[tmp])
    ... run an operator ...
    assert diff(before, snapshot(folders=[tmp])) == []          # nothing changed
    assert only_under(diff(before, after), "objects/Tgt/")     # only the target changed

Not a test module (no ``test_`` prefix); uses only bpy, numpy and the standard library, so a child
process testing the installed zip imports it too.
"""
from __future__ import annotations

import hashlib
import os

import numpy as np


def _hash_co(seq, n):
    co = np.empty(n * 3, dtype=np.float32)
    if n:
        seq.foreach_get("co", co)
    return hashlib.sha1(co.tobytes()).hexdigest()[:16]


def _plain(value):
    if hasattr(value, "to_dict"):
        return {k: _plain(v) for k, v in value.to_dict().items()}
    if hasattr(value, "to_list"):
        return _plain(value.to_list())
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "name") and hasattr(value, "bl_rna"):  # an ID pointer
        return f"<{type(value).__name__} {value.name}>"
    return value


def custom_props(idb) -> dict:
    try:
        keys = list(idb.keys())
    except TypeError:  # a type without ID properties
        return {}
    # before 5.0 keys() also lists the storage of registered (RNA) properties, created on first
    # access: those are add-on settings, not custom properties
    registered = type(idb).bl_rna.properties.keys()
    return {k: repr(_plain(idb[k])) for k in keys if k not in registered}


def _fcurves_of(container):
    out = {}
    for fc in container.fcurves:
        kp = fc.keyframe_points
        co = np.empty(len(kp) * 2, dtype=np.float32)
        if len(kp):
            kp.foreach_get("co", co)
        out[f"{fc.data_path}[{fc.array_index}]"] = (co.round(6).tolist(), fc.mute,
                                                    [p.interpolation for p in kp])
    return out


def action_curves(action) -> dict:
    """``{where: {data_path[index]: (keyframes, mute, interpolations)}}`` of a legacy or slotted action."""
    out = {}
    layers = getattr(action, "layers", None)
    if layers is not None and len(layers):
        for layer in layers:
            for si, strip in enumerate(layer.strips):
                for bag in getattr(strip, "channelbags", []):
                    slot = bag.slot.identifier if bag.slot is not None else "?"
                    out[f"{layer.name}/{si}/{slot}"] = _fcurves_of(bag)
    elif hasattr(action, "fcurves"):
        out["legacy"] = _fcurves_of(action)
    return out


def _modifier(m) -> dict:
    d = {"type": m.type, "show_viewport": m.show_viewport, "show_render": m.show_render}
    for attr in ("filepath", "frame_start", "levels", "strength", "object"):
        if hasattr(m, attr):
            d[attr] = _plain(getattr(m, attr))
    d["uid"] = getattr(m, "persistent_uid", None)
    return d


def snapshot(folders=()) -> dict:
    """Flat ``{path: value}`` of the current file's user data (see the module docstring)."""
    import bpy
    snap = {}
    for ob in bpy.data.objects:
        p = f"objects/{ob.name}/"
        snap[p + "type"] = ob.type
        snap[p + "data"] = ob.data.name if ob.data is not None else None
        snap[p + "matrix"] = np.array(ob.matrix_world).round(9).tolist()
        snap[p + "props"] = custom_props(ob)
        snap[p + "modifiers"] = [(m.name, _modifier(m)) for m in ob.modifiers]
        snap[p + "collections"] = sorted(c.name for c in ob.users_collection)
        if ob.animation_data is not None and ob.animation_data.action is not None:
            snap[p + "action"] = ob.animation_data.action.name
    for me in bpy.data.meshes:
        p = f"meshes/{me.name}/"
        snap[p + "counts"] = (len(me.vertices), len(me.edges), len(me.polygons))
        snap[p + "co"] = _hash_co(me.vertices, len(me.vertices))
        snap[p + "props"] = custom_props(me)
        snap[p + "attributes"] = sorted(a.name for a in me.attributes)
        snap[p + "key"] = me.shape_keys.name if me.shape_keys is not None else None
    for key in bpy.data.shape_keys:
        p = f"shape_keys/{key.name}/"
        snap[p + "props"] = custom_props(key)
        snap[p + "blocks"] = [(kb.name, _hash_co(kb.data, len(kb.data)), round(kb.value, 6),
                               kb.relative_key.name, kb.mute, kb.slider_min, kb.slider_max)
                              for kb in key.key_blocks]
        adt = key.animation_data
        snap[p + "action"] = adt.action.name if adt is not None and adt.action is not None else None
    for act in bpy.data.actions:
        p = f"actions/{act.name}/"
        snap[p + "curves"] = action_curves(act)
        snap[p + "props"] = custom_props(act)
        snap[p + "slots"] = [s.identifier for s in getattr(act, "slots", [])]
    for sc in bpy.data.scenes:
        p = f"scenes/{sc.name}/"
        snap[p + "frame"] = (sc.frame_current, sc.frame_start, sc.frame_end)
        snap[p + "props"] = custom_props(sc)
        snap[p + "view_layers"] = [v.name for v in sc.view_layers]
    snap["libraries"] = sorted(lib.filepath for lib in bpy.data.libraries)
    snap["counts"] = {name: len(getattr(bpy.data, name)) for name in
                      ("objects", "meshes", "shape_keys", "actions", "scenes", "collections", "armatures")}
    for folder in folders:
        files = []
        for root, dirs, names in os.walk(folder):
            for n in names + [d + "/" for d in dirs]:
                path = os.path.join(root, n)
                size = os.path.getsize(path) if os.path.isfile(path) else -1
                files.append((os.path.relpath(path, folder), size))
        snap[f"files/{folder}"] = sorted(files)
    return snap


def diff(a: dict, b: dict) -> list:
    """Sorted paths whose values differ between two snapshots (added and removed ones included)."""
    return sorted(k for k in set(a) | set(b) if a.get(k, "<missing>") != b.get(k, "<missing>"))


def only_under(paths, *prefixes) -> bool:
    """Every changed path starts with one of ``prefixes``."""
    return all(any(p.startswith(x) for x in prefixes) for p in paths)
