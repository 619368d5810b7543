"""F-curve access that works with legacy actions (Blender 4.2-4.3) and slotted actions (4.4+).

In Blender 4.4 actions became *slotted* (layers -> strips -> channelbags per slot) and in 5.0
``Action.fcurves`` was removed; :func:`fcurve_collection` hides the difference and returns an
object whose ``.fcurves`` collection has ``new(data_path, index=0)``, ``remove(fc)`` and iteration.
"""
from __future__ import annotations

import bpy

SLOTTED = bpy.app.version >= (4, 4, 0)


def _ensure_channelbag(action, slot):
    try:
        from bpy_extras.anim_utils import action_ensure_channelbag_for_slot
    except ImportError:  # 4.4 has no helper: do what it does
        action_ensure_channelbag_for_slot = None
    if action_ensure_channelbag_for_slot is not None:
        return action_ensure_channelbag_for_slot(action, slot)
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type='KEYFRAME')
    return strip.channelbag(slot, ensure=True)


def _find_channelbag(action, slot):
    for layer in action.layers:
        for strip in layer.strips:
            bag = strip.channelbag(slot)
            if bag is not None:
                return bag
    return None


def fcurve_collection(id_data, id_type: str, create: bool = True):
    """The F-curve container animating ``id_data`` (an ID such as a shape-key ``Key``).

    Legacy actions: the action itself; slotted actions: the channelbag of the assigned slot.
    With ``create`` the animation data, action and slot are created when missing, otherwise
    ``None`` is returned when there is nothing yet.
    """
    adt = id_data.animation_data
    if adt is None:
        if not create:
            return None
        adt = id_data.animation_data_create()
    action = adt.action
    if action is None:
        if not create:
            return None
        action = bpy.data.actions.new(f"{id_data.name}Action")
        adt.action = action
    if not SLOTTED:
        return action
    slot = adt.action_slot
    if slot is None:
        if not create:
            return None
        suitable = list(getattr(adt, "action_suitable_slots", []))  # (bpy API: not in every slotted version)
        slot = suitable[0] if suitable else action.slots.new(id_type=id_type, name=id_data.name)
        adt.action_slot = slot
    if not create:
        return _find_channelbag(action, slot)
    return _ensure_channelbag(action, slot)


def remove_fcurves(container, predicate) -> int:
    """Remove the F-curves of ``container`` whose data_path satisfies ``predicate``; returns count."""
    if container is None:
        return 0
    doomed = [fc for fc in container.fcurves if predicate(fc.data_path)]
    for fc in doomed:
        container.fcurves.remove(fc)
    return len(doomed)


def new_fcurve(container, data_path: str, index: int = 0, group: str = ""):
    """Add an F-curve (with an optional group name) to ``container``."""
    if not SLOTTED:
        return container.fcurves.new(data_path, index=index, action_group=group)
    fc = container.fcurves.new(data_path, index=index)
    if group:
        grp = container.groups.get(group) or container.groups.new(group)
        fc.group = grp
    return fc


def set_keyframes(fcurve, frames, values, interpolation: str = 'CONSTANT'):
    """Bulk-insert keyframes ``(frame, value)`` into an empty ``fcurve``."""
    import numpy as np
    co = np.empty(len(frames) * 2, dtype=np.float32)
    co[0::2] = frames
    co[1::2] = values
    kps = fcurve.keyframe_points
    kps.add(len(frames))
    kps.foreach_set("co", co)
    enum_value = kps[0].bl_rna.properties["interpolation"].enum_items[interpolation].value
    kps.foreach_set("interpolation", [enum_value] * len(frames))
    fcurve.update()
