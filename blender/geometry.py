"""Reading mesh geometry out of Blender as numpy arrays.

All positions returned by the ``read_*`` functions are in **world space** (float64, Blender
units); triangles are the loop triangles of the *original* mesh, ``(m, 3)`` int64, so the
vertex order and the faces of the objects never change.  Results go back into an object's
local space with :func:`to_local`.
"""
from __future__ import annotations

import numpy as np

from .errors import BlenderInputError


def matrix_to_numpy(matrix) -> np.ndarray:
    """A ``mathutils.Matrix`` 4x4 -> ``(4, 4)`` float64 array."""
    return np.array([list(row) for row in matrix], dtype=np.float64)


def apply_matrix(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``(4, 4)`` affine matrix to points ``(..., 3)``; returns float64 ``(..., 3)``."""
    points = np.asarray(points, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def to_local(obj, world_points: np.ndarray) -> np.ndarray:
    """World-space points ``(..., 3)`` -> the local space of ``obj`` (its current matrix_world)."""
    inv = np.linalg.inv(matrix_to_numpy(obj.matrix_world))
    return apply_matrix(inv, world_points)


def check_mesh_object(obj, role: str):
    """Raise :class:`BlenderInputError` unless ``obj`` is a mesh object with vertices and faces."""
    if obj is None:
        raise BlenderInputError(f"No {role} object is set")
    if obj.type != 'MESH':
        raise BlenderInputError(f"The {role} object '{obj.name}' is not a mesh (it is a {obj.type.lower()})")
    mesh = obj.data
    if len(mesh.vertices) == 0 or len(mesh.polygons) == 0:
        raise BlenderInputError(f"The {role} mesh '{obj.name}' is empty (it needs vertices and faces)")


def mesh_vertices(mesh) -> np.ndarray:
    """Vertex coordinates of a ``bpy.types.Mesh`` in its own space, ``(n, 3)`` float64."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def mesh_triangles(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Loop triangles of a mesh: ``(F (m,3) int64, tri_to_poly (m,) int64)``."""
    mesh.calc_loop_triangles()
    m = len(mesh.loop_triangles)
    tris = np.empty(m * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", tris)
    polys = np.empty(m, dtype=np.int32)
    mesh.loop_triangles.foreach_get("polygon_index", polys)
    return tris.reshape(-1, 3).astype(np.int64), polys.astype(np.int64)


def rest_vertices(obj) -> np.ndarray:
    """The object's undeformed mesh (its Basis shape key when it has shape keys), local space."""
    mesh = obj.data
    key = mesh.shape_keys
    if key is not None and key.reference_key is not None:
        kb = key.reference_key
        co = np.empty(len(kb.data) * 3, dtype=np.float32)
        kb.data.foreach_get("co", co)
        return co.reshape(-1, 3).astype(np.float64)
    return mesh_vertices(mesh)


def read_rest(obj) -> tuple[np.ndarray, np.ndarray]:
    """World-space undeformed mesh of ``obj``: ``(V (n,3) float64, F (m,3) int64)``."""
    check_mesh_object(obj, "mesh")
    V = apply_matrix(matrix_to_numpy(obj.matrix_world), rest_vertices(obj))
    F, _ = mesh_triangles(obj.data)
    return V, F


def evaluated_vertices(obj, depsgraph, role: str = "source") -> np.ndarray:
    """World-space vertices of the evaluated ``obj`` in ``depsgraph``, original vertex order.

    Raises :class:`BlenderInputError` when the evaluated mesh does not have the original
    vertex count (for example under a Remesh or Decimate modifier).
    """
    ob_eval = obj.evaluated_get(depsgraph)
    if not ob_eval.is_evaluated:  # not in this depsgraph: we would read the undeformed mesh
        raise BlenderInputError(
            f"The {role} '{obj.name}' is not evaluated in this view layer (disabled in viewports, in an "
            "excluded collection or in another scene), so its animation cannot be read")
    mesh = ob_eval.to_mesh()
    try:
        n = len(obj.data.vertices)
        if len(mesh.vertices) != n:
            raise BlenderInputError(
                f"The evaluated {role} '{obj.name}' has {len(mesh.vertices)} vertices instead of {n}: "
                "a modifier changes the vertex count (e.g. Remesh, Decimate, Subdivision); disable it")
        V = mesh_vertices(mesh)
        M = matrix_to_numpy(ob_eval.matrix_world)
    finally:
        ob_eval.to_mesh_clear()
    return apply_matrix(M, V)


def iter_frames(scene, view_layer, obj, frames, role: str = "source"):
    """Generator: for every frame number in ``frames`` set the scene there and yield
    ``(index, world vertices (n,3))``.  The caller restores the scene frame afterwards
    (see :func:`read_frames`)."""
    from . import reading
    if reading.can_isolate(obj):  # only what the job reads is evaluated (blender/reading.py)
        import bpy
        depsgraph = view_layer.depsgraph if view_layer is not None else None
        if depsgraph is None:
            depsgraph = bpy.context.evaluated_depsgraph_get()
        if not obj.evaluated_get(depsgraph).is_evaluated:
            evaluated_vertices(obj, depsgraph, role)  # raises its clear message
        with reading.reader_scene(scene, obj) as (tmp, tmp_layer):
            for i, f in enumerate(frames):
                tmp.frame_set(int(f))
                yield i, evaluated_vertices(obj, tmp_layer.depsgraph, role)
        return
    for i, f in enumerate(frames):
        scene.frame_set(int(f))
        depsgraph = view_layer.depsgraph if view_layer is not None else None
        if depsgraph is None:
            import bpy
            depsgraph = bpy.context.evaluated_depsgraph_get()
        yield i, evaluated_vertices(obj, depsgraph, role)


def read_frames(scene, obj, frames, progress=None, view_layer=None, role: str = "source") -> np.ndarray:
    """World-space evaluated vertices of ``obj`` at each frame: ``(k, n, 3)`` float64.

    ``progress(fraction, message)`` is called after each frame and may raise
    (:class:`~.errors.Cancelled`).  The scene's current frame is always restored.
    """
    frames = [int(f) for f in frames]
    if view_layer is None:
        import bpy
        view_layer = bpy.context.view_layer
    n = len(obj.data.vertices)
    out = np.empty((len(frames), n, 3), dtype=np.float64)
    old_frame, old_sub = scene.frame_current, scene.frame_subframe
    try:
        for i, V in iter_frames(scene, view_layer, obj, frames, role):
            out[i] = V
            if progress is not None:
                progress((i + 1) / max(len(frames), 1), f"Reading {role} frame {frames[i]}")
    finally:
        if (scene.frame_current, scene.frame_subframe) != (old_frame, old_sub):
            scene.frame_set(old_frame, subframe=old_sub)
    return out


def read_reference(scene, obj, mode: str, frame: int, view_layer=None, role: str = "source"):
    """Reference pose of ``obj`` in world space: ``mode`` 'REST' (undeformed mesh / Basis key)
    or 'FRAME' (the evaluated mesh at ``frame``).  Returns ``(V (n,3), F (m,3))``."""
    check_mesh_object(obj, role)
    F, _ = mesh_triangles(obj.data)
    if mode == 'FRAME':
        V = read_frames(scene, obj, [frame], view_layer=view_layer, role=role)[0]
    else:
        V = apply_matrix(matrix_to_numpy(obj.matrix_world), rest_vertices(obj))
    return V, F
