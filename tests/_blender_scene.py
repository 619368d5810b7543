"""Scenes made by code for the Blender-layer tests (imported by tests/test_blender_*.py).

Not a test module itself (no ``test_`` prefix).  Uses only bpy + numpy.
"""
from __future__ import annotations

import numpy as np

#: points on the tube (``tube()``, radius 0.5, length 4) where the tests put their marker pairs
MARKER_POINTS = [(0.5, 0, 0), (0, 0.5, 0), (-0.5, 0, 0), (0, -0.5, 0), (0.5, 0, 4), (0, 0.5, 4),
                 (-0.5, 0, 4), (0, -0.5, 4), (0.5, 0, 2), (-0.5, 0, 2), (0, 0, 0), (0, 0, 4)]


def near(V, p):
    """Index of the vertex of ``V`` (n, 3) nearest to the point ``p`` (3,)."""
    return int(np.argmin(((V - np.asarray(p)) ** 2).sum(1)))


def reset():
    import bpy
    bpy.ops.wm.read_factory_settings(use_empty=True)


def mesh_object(name, V, faces, location=(0, 0, 0), rotation=(0, 0, 0), scale=(1, 1, 1)):
    """A new mesh object linked to the scene from vertices ``(n,3)`` and a list of faces."""
    import bpy
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(map(float, v)) for v in V], [], [tuple(map(int, f)) for f in faces])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = location
    obj.rotation_euler = rotation
    obj.scale = scale
    bpy.context.view_layer.update()
    return obj


def tube(n_around=8, n_along=10, length=4.0, radius=0.5):
    """A closed-ish quad tube along +z: ``(V (n,3), faces list of quads/tris)``."""
    V = []
    for j in range(n_along):
        z = length * j / (n_along - 1)
        for i in range(n_around):
            a = 2 * np.pi * i / n_around
            V.append((radius * np.cos(a), radius * np.sin(a), z))
    faces = []
    for j in range(n_along - 1):
        for i in range(n_around):
            a, b = j * n_around + i, j * n_around + (i + 1) % n_around
            faces.append((a, b, b + n_around, a + n_around))
    V.append((0, 0, 0))
    V.append((0, 0, length))
    c0, c1 = len(V) - 2, len(V) - 1
    top = (n_along - 1) * n_around
    for i in range(n_around):
        faces.append((c0, (i + 1) % n_around, i))
        faces.append((c1, top + i, top + (i + 1) % n_around))
    return np.array(V, dtype=np.float64), faces


def bend_rig(obj, length=4.0, frames=(1, 10), angle=1.0):
    """Parent ``obj`` (a tube along its local +z) to a two-bone armature with explicit vertex
    groups (linear blend by height), keyframe the upper bone from 0 to ``angle`` radians."""
    import bpy
    arm_data = bpy.data.armatures.new(obj.name + "Rig")
    arm = bpy.data.objects.new(obj.name + "Rig", arm_data)
    bpy.context.scene.collection.objects.link(arm)
    arm.matrix_world = obj.matrix_world.copy()
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode='EDIT')
    b0 = arm_data.edit_bones.new("lower")
    b0.head, b0.tail = (0, 0, 0), (0, 0, length / 2)
    b1 = arm_data.edit_bones.new("upper")
    b1.head, b1.tail = (0, 0, length / 2), (0, 0, length)
    b1.parent = b0
    b1.use_connect = True
    bpy.ops.object.mode_set(mode='OBJECT')
    V = np.array([v.co[:] for v in obj.data.vertices])
    t = np.clip((V[:, 2] - length * 0.35) / (length * 0.3), 0, 1)
    g0, g1 = obj.vertex_groups.new(name="lower"), obj.vertex_groups.new(name="upper")
    for i, w in enumerate(t):
        if w < 1:
            g0.add([i], float(1 - w), 'REPLACE')
        if w > 0:
            g1.add([i], float(w), 'REPLACE')
    mod = obj.modifiers.new("Armature", 'ARMATURE')
    mod.object = arm
    pb = arm.pose.bones["upper"]
    pb.rotation_mode = 'XYZ'
    for f, a in zip(frames, (0.0, angle)):
        pb.rotation_euler = (a, 0, 0)
        pb.keyframe_insert("rotation_euler", frame=f)
    bpy.context.scene.frame_start, bpy.context.scene.frame_end = frames
    bpy.context.view_layer.update()
    return arm


def animated_shape_key(obj, name, co, keys):
    """A user shape key ``name`` on ``obj`` (a Basis first if it has none) with coordinates ``co``
    ``(n, 3)`` and its value keyframed at ``keys``: ``((frame, value), ...)``."""
    if obj.data.shape_keys is None:
        obj.shape_key_add(name="Basis", from_mix=False)
    kb = obj.shape_key_add(name=name, from_mix=False)
    kb.data.foreach_set("co", np.asarray(co, dtype=np.float32).ravel())
    for frame, value in keys:
        kb.value = value
        kb.keyframe_insert("value", frame=frame)
    return kb


def evaluated_world(obj, frame):
    """Evaluated world-space vertices of ``obj`` at ``frame`` (independent of blender/geometry)."""
    import bpy
    bpy.context.scene.frame_set(frame)
    dg = bpy.context.evaluated_depsgraph_get()
    ob = obj.evaluated_get(dg)
    me = ob.to_mesh()
    M = np.array(ob.matrix_world)
    V = np.array([M[:3, :3] @ np.array(v.co[:]) + M[:3, 3] for v in me.vertices])
    ob.to_mesh_clear()
    return V


def evaluated_local(obj, frame):
    import bpy
    bpy.context.scene.frame_set(frame)
    dg = bpy.context.evaluated_depsgraph_get()
    ob = obj.evaluated_get(dg)
    me = ob.to_mesh()
    V = np.array([v.co[:] for v in me.vertices])
    ob.to_mesh_clear()
    return V


def run_to_end(runner):
    """Tick a ``blender.jobs.ModalRunner`` until it ends; returns its outcome tuple."""
    res = None
    while res is None:
        res = runner.tick()
    return res


def cancel_in_worker(runner):
    """Cancel ``runner`` while its first worker-thread step is running, then run it to its end.

    The worker is held at its start until the cancel was requested, so it cannot finish first
    (deterministic, no race). Returns ``(busy_in_thread when cancelled, outcome)``.
    """
    import threading
    gate, started = threading.Event(), []
    real_run_work = runner._run_work

    def gated(fn):
        started.append(fn)
        gate.wait(timeout=60)
        real_run_work(fn)
    runner._run_work = gated
    while not started:
        assert runner.tick(budget_s=0.0) is None
    busy = runner.busy_in_thread
    runner.cancel()
    gate.set()
    return busy, run_to_end(runner)
