"""Reading an object's animation without evaluating the rest of the user's scene (issue 10, case 15).

``scene.frame_set`` re-evaluates every time-dependent object of the scene, so a transfer target
with animated shape keys and a Subdivision Surface was subdivided again on every source frame.
The frames are read instead in a temporary, hidden scene (``.DT frame reader``) that links only
the object being read: its dependencies (armature, hooks, drivers' targets...) are pulled in by the
depsgraph, nothing else is evaluated, and the user's scene (its current frame included) is never
changed. The temporary scene is removed afterwards, also on errors and on cancel.

Objects with simulations (cloth, soft body, fluid, dynamic paint, particles, rigid body, Geometry
Nodes) are read in the user's scene as before: their caches belong to the user's scene.
"""
from __future__ import annotations

import contextlib

READER_SCENE = ".DT frame reader"

#: modifier types whose result depends on a per-scene simulation cache
SIMULATION_MODIFIERS = frozenset({'CLOTH', 'SOFT_BODY', 'FLUID', 'DYNAMIC_PAINT', 'PARTICLE_SYSTEM',
                                  'COLLISION', 'NODES', 'EXPLODE', 'OCEAN', 'SURFACE'})


def reads_a_scene(idb) -> bool:
    """A driver of ``idb`` reads a property of a Scene (its frame would not follow the reader's)."""
    adt = idb.animation_data if idb is not None else None
    if adt is None:
        return False
    for fc in adt.drivers:
        for var in fc.driver.variables:
            if any(t.id_type == 'SCENE' for t in var.targets):
                return True
    return False


def can_isolate(obj) -> bool:
    """Whether ``obj``'s frames can be read in the temporary scene: no simulation of its own and
    no driver of the object, its mesh or its shape keys reading a scene's properties."""
    if obj.rigid_body is not None:
        return False
    if any(m.type in SIMULATION_MODIFIERS for m in obj.modifiers):
        return False
    data = obj.data
    return not (reads_a_scene(obj) or reads_a_scene(data) or reads_a_scene(data.shape_keys))


@contextlib.contextmanager
def reader_scene(scene, obj):
    """Context manager: ``(temporary scene, its view layer)`` holding only ``obj``, with the
    user's scene's frame rate; removed on exit."""
    import bpy
    tmp = bpy.data.scenes.new(READER_SCENE)
    try:
        tmp.render.fps, tmp.render.fps_base = scene.render.fps, scene.render.fps_base
        tmp.frame_start, tmp.frame_end = scene.frame_start, scene.frame_end
        tmp.collection.objects.link(obj)
        yield tmp, tmp.view_layers[0]
    finally:
        try:
            if obj.name in tmp.collection.objects:
                tmp.collection.objects.unlink(obj)
        except ReferenceError:  # the object was removed while the job ran
            pass
        bpy.data.scenes.remove(tmp)
