"""Building Blender objects from the core's procedural data (for tests, benchmarks, the demo).

``mesh_object`` makes a mesh object from vertices and polygons; ``rig_creature`` gives a
procedural creature an armature with its bones, keyframes a procedural
:class:`~deformation_transfer.tooling.procedural.Animation` on it (bulk F-curves, slotted or legacy
actions) and skins the mesh with automatic (bone heat) weights or the creature's own weights.
"""
from __future__ import annotations

import numpy as np

from . import animation


def mesh_object(name, vertices, polygons, collection=None, location=(0, 0, 0), rotation=(0, 0, 0),
                scale=(1, 1, 1)):
    """A new mesh object from ``vertices (n,3)`` and polygons ``(p, s)`` int (bulk, no loops)."""
    import bpy
    V = np.asarray(vertices, dtype=np.float64)
    P = np.asarray(polygons, dtype=np.int64)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(V))
    me.vertices.foreach_set("co", V.astype(np.float32).ravel())
    me.loops.add(P.size)
    me.loops.foreach_set("vertex_index", P.astype(np.int32).ravel())
    me.polygons.add(len(P))
    me.polygons.foreach_set("loop_start", (np.arange(len(P)) * P.shape[1]).astype(np.int32))
    me.update()
    ob = bpy.data.objects.new(name, me)
    (collection or bpy.context.scene.collection).objects.link(ob)
    ob.location, ob.rotation_euler, ob.scale = location, rotation, scale
    return ob


def creature_object(creature, name, polygons="quads", **placement):
    """Mesh object of a procedural :class:`Creature` (object space as built); ``polygons``
    'quads' (Blender triangulates them for the computation) or 'triangles' (the creature's own
    triangulation, e.g. a 'random' one)."""
    faces = creature.quads if polygons == "quads" else creature.triangles
    return mesh_object(name, creature.vertices, faces, **placement)


def rig_creature(obj, creature, anim=None, frame_start=1, weights='AUTO'):
    """Armature for ``creature`` parented to ``obj`` (same object transform), with ``anim``
    keyframed from ``frame_start``; ``weights`` 'AUTO' (bone heat, falls back to the creature's
    weights when heat weighting leaves vertices unweighted) or 'CREATURE'.
    Returns ``(armature_object, weights_used)``."""
    import bpy
    arm_data = bpy.data.armatures.new(obj.name + " Rig")
    arm = bpy.data.objects.new(obj.name + " Rig", arm_data)
    obj.users_collection[0].objects.link(arm)
    arm.matrix_world = obj.matrix_world.copy()
    view_layer = bpy.context.view_layer
    prev_active = view_layer.objects.active
    for o in view_layer.objects:
        o.select_set(False)
    view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode='EDIT')
    ebs = []
    for name, h, t in zip(creature.bones, creature.bone_heads, creature.bone_tails):
        eb = arm_data.edit_bones.new(name)
        eb.head, eb.tail, eb.roll = tuple(h), tuple(t), 0.0
        ebs.append(eb)
    for eb, p in zip(ebs, creature.bone_parents):
        if p >= 0:
            eb.parent = ebs[p]
    bpy.ops.object.mode_set(mode='OBJECT')
    used = weights
    if weights == 'AUTO':
        obj.select_set(True)
        arm.select_set(True)
        view_layer.objects.active = arm
        try:
            bpy.ops.object.parent_set(type='ARMATURE_AUTO')
        except RuntimeError:
            pass
        if not _all_weighted(obj):
            used = 'CREATURE'
            _clear_groups(obj)
    if used == 'CREATURE':
        _creature_groups(obj, creature)
        obj.parent = arm
        obj.matrix_parent_inverse = arm.matrix_world.inverted()
    mod = next((m for m in obj.modifiers if m.type == 'ARMATURE'), None)
    if mod is None:
        mod = obj.modifiers.new("Armature", 'ARMATURE')
    mod.object = arm
    mod.use_vertex_groups, mod.use_bone_envelopes = True, False
    for o in view_layer.objects:
        o.select_set(False)
    view_layer.objects.active = prev_active
    if anim is not None:
        keyframe_animation(arm, creature.bones, anim, frame_start)
    return arm, used


def _all_weighted(obj) -> bool:
    n = len(obj.data.vertices)
    if not obj.vertex_groups:
        return False
    weighted = np.zeros(n, dtype=bool)
    for v in obj.data.vertices:  # set-up only (not a hot path): vertex groups have no foreach
        weighted[v.index] = any(g.weight > 1e-6 for g in v.groups)
    return bool(weighted.all())


def _clear_groups(obj):
    obj.vertex_groups.clear()
    for m in [m for m in obj.modifiers if m.type == 'ARMATURE']:
        obj.modifiers.remove(m)
    obj.parent = None


def _creature_groups(obj, creature):
    W = np.asarray(creature.weights)
    for b, name in enumerate(creature.bones):
        vg = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
        idx = np.flatnonzero(W[:, b] > 0)
        # one add() per distinct weight value keeps this bulk-ish
        vals, inv = np.unique(np.round(W[idx, b], 6), return_inverse=True)
        for k, w in enumerate(vals):
            vg.add(idx[inv == k].tolist(), float(w), 'REPLACE')


def keyframe_animation(arm, bone_names, anim, frame_start=1):
    """Keyframe ``anim`` (rotations wxyz, locations) on the pose bones (bulk F-curves)."""
    for pb in arm.pose.bones:
        pb.rotation_mode = 'QUATERNION'
    container = animation.fcurve_collection(arm, 'OBJECT', create=True)
    frames = frame_start + np.arange(anim.n_frames, dtype=np.float64)
    for b, name in enumerate(bone_names):
        base = f'pose.bones["{name}"]'
        for i in range(4):
            fc = animation.new_fcurve(container, base + ".rotation_quaternion", i, name)
            animation.set_keyframes(fc, frames, anim.rotations[:, b, i], 'LINEAR')
        if np.abs(anim.locations[:, b]).max() > 0:
            for i in range(3):
                fc = animation.new_fcurve(container, base + ".location", i, name)
                animation.set_keyframes(fc, frames, anim.locations[:, b, i], 'LINEAR')
