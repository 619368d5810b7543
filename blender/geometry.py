"""Reading mesh geometry out of Blender as numpy arrays.

All positions returned by the ``read_*`` functions are in **world space** (float64, Blender
units); triangles are the loop triangles of the *original* mesh, ``(m, 3)`` int64, so the
vertex order and the faces of the objects never change.  Results go back into an object's
local space with :func:`to_local`.
"""
from __future__ import annotations

import contextlib

import numpy as np

from .errors import BlenderInputError


def matrix_to_numpy(matrix) -> np.ndarray:
    """A ``mathutils.Matrix`` 4x4 -> ``(4, 4)`` float64 array."""
    return np.array([list(row) for row in matrix], dtype=np.float64)


def apply_matrix(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``(4, 4)`` affine matrix to points ``(..., 3)``; returns float64 ``(..., 3)``."""
    points = np.asarray(points, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


#: rows per block of :func:`affine_into` (a float32 input block and its float64 result, ~300 KB,
#: stay in the CPU cache: one pass over memory whatever the mesh size)
AFFINE_ROWS = 8192


def affine_into(matrix: np.ndarray, points: np.ndarray, out: np.ndarray, shift=None) -> np.ndarray:
    """``out[:] = points @ M[:3,:3].T + M[:3,3] - shift`` for points ``(n, 3)`` (float32 as read from
    Blender, or float64) into ``out`` ``(n, 3)`` (float64; or float32: each value rounded once from
    the float64 product when the translation is zero), block by block of :data:`AFFINE_ROWS` rows
    (vectorised within a block; a whole-array expression would stream three temporaries of the
    mesh's size through memory). ``shift`` ``(3,)``: an origin subtracted on the way. Returns ``out``."""
    R = np.ascontiguousarray(matrix[:3, :3].T, dtype=np.float64)
    t = np.asarray(matrix[:3, 3], dtype=np.float64) - (0.0 if shift is None else np.asarray(shift, np.float64))
    rows = min(AFFINE_ROWS, len(points))
    # the translation tiled over a block: added to the flattened block, a contiguous 1-D add
    # (broadcasting a (3,) row runs numpy's inner loop 3 elements at a time: twice the cost)
    tiled = np.tile(t, rows) if np.any(t) else None
    linear = not np.array_equal(R, np.eye(3))  # (an unrotated, unscaled object: a copy)
    for a in range(0, len(points), AFFINE_ROWS):
        block = out[a:a + AFFINE_ROWS]
        flat = block.reshape(-1)
        if linear:
            np.matmul(points[a:a + AFFINE_ROWS], R, out=block)
            if tiled is not None:
                flat += tiled[:len(flat)]
        elif tiled is not None:
            np.add(points[a:a + AFFINE_ROWS].reshape(-1), tiled[:len(flat)], out=flat)
        else:
            block[...] = points[a:a + AFFINE_ROWS]
    return out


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


def positions_into(mesh, out: np.ndarray) -> np.ndarray:
    """Vertex coordinates of a ``bpy.types.Mesh`` into ``out`` ``(n * 3,)`` float32; returns ``out``.

    Read from the ``position`` attribute, whose ``foreach_get`` is one copy of Blender's array
    (0.5 ns a vertex); ``vertices.foreach_get("co")`` goes vertex by vertex through RNA (30 ns a
    vertex: at 700,000 vertices and 48 frames, a second per transfer).
    """
    attr = mesh.attributes.get("position")
    if attr is not None and attr.domain == 'POINT' and attr.data_type == 'FLOAT_VECTOR':
        attr.data.foreach_get("vector", out)
    else:  # (every mesh of 4.2+ has the attribute; kept for a mesh without it)
        mesh.vertices.foreach_get("co", out)
    return out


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


def evaluated_vertices(obj, depsgraph, role: str = "source", out=None, shift=None, scratch=None) -> np.ndarray:
    """World-space vertices of the evaluated ``obj`` in ``depsgraph``, original vertex order.

    ``out`` ``(n, 3)`` float64: written in place (else a new array); ``shift`` ``(3,)``: subtracted
    (the origin a job solves relative to); ``scratch`` ``(n * 3,)`` float32: the buffer Blender's
    coordinates are copied into (reused across frames). The evaluated mesh is read where the
    depsgraph keeps it (``ob_eval.data``: "a mesh with all modifiers applied"), not through a copy
    made by ``to_mesh()``.

    Raises :class:`BlenderInputError` when the evaluated mesh does not have the original
    vertex count (for example under a Remesh or Decimate modifier).
    """
    ob_eval = obj.evaluated_get(depsgraph)
    if not ob_eval.is_evaluated:  # not in this depsgraph: we would read the undeformed mesh
        raise BlenderInputError(
            f"The {role} '{obj.name}' is not evaluated in this view layer (disabled in viewports, in an "
            "excluded collection or in another scene), so its animation cannot be read")
    mesh = ob_eval.data
    n = len(obj.data.vertices)
    if mesh is None or len(mesh.vertices) != n:
        got = 0 if mesh is None else len(mesh.vertices)
        raise BlenderInputError(
            f"The evaluated {role} '{obj.name}' has {got} vertices instead of {n}: "
            "a modifier changes the vertex count (e.g. Remesh, Decimate, Subdivision); disable it")
    buf = scratch if scratch is not None else np.empty(n * 3, dtype=np.float32)
    positions_into(mesh, buf)
    out = np.empty((n, 3)) if out is None else out
    return affine_into(matrix_to_numpy(ob_eval.matrix_world), buf.reshape(n, 3), out, shift)


#: fewest frames for which a reader of its own (``iter_frames`` without ``reader``) reads an
#: armature-deformed object through its pose (``skinned.py``): the first frame is checked against a
#: full evaluation, so reading one or two frames that way would cost more than it saves
SKIN_MIN_FRAMES = 8

#: fewest vertices for which an armature-deformed object is read through its pose: the skinning
#: costs ~40 ns a vertex and frame at any size plus its one-offs (the weights' bulk read, the first
#: frame's check: ~0.4 microseconds a vertex a job); Blender's Armature modifier costs ~30 at
#: 22,000 vertices, where its working set stays in the caches, and 55-65 at 700,000
#: (bench/bench_blender_scale.py)
SKIN_MIN_VERTICES = 100_000


class SceneReader:
    """Frames of ``obj`` read by Blender's full evaluation in a reader scene ``(scene, view_layer)``
    (``reading.reader_scene``): ``read(frame, out, shift)``; ``path`` = 'evaluation'."""
    path, note = "evaluation", ""

    def __init__(self, obj, role, scene, view_layer):
        self.obj, self.role, self.scene, self.view_layer = obj, role, scene, view_layer
        self._scratch = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)

    def read(self, frame, out, shift=None):
        self.scene.frame_set(int(frame))
        return evaluated_vertices(self.obj, self.view_layer.depsgraph, self.role, out=out, shift=shift,
                                  scratch=self._scratch)


@contextlib.contextmanager
def frame_reader(scene, view_layer, obj, role: str = "source", frames=None):
    """Context manager for a job that reads ``obj`` batch by batch: a reader (``read(frame, out,
    shift)``, made once for all the batches; its temporary scenes are removed on exit, error or
    cancel) when ``obj`` can be read apart, else None (read in the user's scene). Pass it to
    :func:`iter_frames` as ``reader``: a new reader scene per batch would build its depsgraph and
    evaluate the object from nothing again (at 700,000 vertices 70-130 ms a batch, 2-3 ms at
    22,000: the add-on's share of reading would grow with the mesh).

    An object of at least :data:`SKIN_MIN_VERTICES` vertices deformed by plain armature skinning is
    read through its pose (``skinned.SkinnedReader``, checked against Blender on its first frame)
    unless ``frames`` (the number the job reads; None: many) is below :data:`SKIN_MIN_FRAMES`;
    anything else by Blender's full evaluation (:class:`SceneReader`). The reader's ``path`` says
    which."""
    from . import reading, skinned
    if not reading.can_isolate(obj):
        yield None
        return
    _check_evaluated(obj, view_layer, role)

    def full_reader(stack):
        return SceneReader(obj, role, *stack.enter_context(reading.reader_scene(scene, obj)))
    with contextlib.ExitStack() as stack:
        reader = None
        if (frames is None or frames >= SKIN_MIN_FRAMES) and len(obj.data.vertices) >= SKIN_MIN_VERTICES:
            reader = skinned.skinned_reader(stack, scene, obj, role, full_reader)
        yield reader if reader is not None else full_reader(stack)


def _check_evaluated(obj, view_layer, role):
    import bpy
    depsgraph = view_layer.depsgraph if view_layer is not None else None
    if depsgraph is None:
        depsgraph = bpy.context.evaluated_depsgraph_get()
    if not obj.evaluated_get(depsgraph).is_evaluated:
        evaluated_vertices(obj, depsgraph, role)  # raises its clear message


def iter_frames(scene, view_layer, obj, frames, role: str = "source", out=None, shift=None, reader=None):
    """Generator: for every frame number in ``frames`` set the scene there and yield
    ``(index, world vertices (n,3))``.  The caller restores the scene frame afterwards
    (see :func:`read_frames`). ``out`` ``(len(frames), n, 3)`` float64: frame ``i`` is written into
    ``out[i]`` (and ``out[i]`` yielded); ``shift`` ``(3,)`` is subtracted from every frame;
    ``reader``: the job's :func:`frame_reader` (None: a reader of this call's own when the
    object can be read apart)."""
    from . import reading
    n = len(obj.data.vertices)
    if reader is None and reading.can_isolate(obj):  # only what the job reads is evaluated (reading.py)
        with frame_reader(scene, view_layer, obj, role, frames=len(frames)) as own:
            yield from iter_frames(scene, view_layer, obj, frames, role, out, shift, own)
        return
    if reader is not None:
        for i, f in enumerate(frames):
            yield i, reader.read(f, np.empty((n, 3)) if out is None else out[i], shift)
        return
    scratch = np.empty(n * 3, dtype=np.float32)
    for i, f in enumerate(frames):
        scene.frame_set(int(f))
        depsgraph = view_layer.depsgraph if view_layer is not None else None
        if depsgraph is None:
            import bpy
            depsgraph = bpy.context.evaluated_depsgraph_get()
        yield i, evaluated_vertices(obj, depsgraph, role, out=None if out is None else out[i], shift=shift,
                                    scratch=scratch)


def read_frames(scene, obj, frames, progress=None, view_layer=None, role: str = "source", out=None,
                reader=None) -> np.ndarray:
    """World-space evaluated vertices of ``obj`` at each frame: ``(k, n, 3)`` float64.

    ``progress(fraction, message)`` is called after each frame and may raise
    (:class:`~.errors.Cancelled`).  The scene's current frame is always restored. ``out``: a
    float64 buffer of at least ``(k, n, 3)`` to read into (its first k frames are returned);
    ``reader``: a :func:`frame_reader` kept for several calls (see :func:`iter_frames`).
    """
    frames = [int(f) for f in frames]
    if view_layer is None:
        import bpy
        view_layer = bpy.context.view_layer
    n = len(obj.data.vertices)
    out = np.empty((len(frames), n, 3), dtype=np.float64) if out is None else out[:len(frames)]
    old_frame, old_sub = scene.frame_current, scene.frame_subframe
    try:
        for i, _ in iter_frames(scene, view_layer, obj, frames, role, out=out, reader=reader):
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
