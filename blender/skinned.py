"""Reading an armature-deformed source without Blender's per-vertex Armature evaluation (issue 14).

When an object's whole deformation is one Armature modifier that the core's linear blend skinning
reproduces (:func:`skinning_armature`), a job's frames are read from the *pose* instead of the
evaluated mesh: the temporary reader scene links only the armature object, ``frame_set`` there
evaluates the rig (its actions, constraints and drivers are still Blender's), and the vertices are
computed by ``solver.skinning.skin`` from the evaluated pose-bone matrices. Blender's own Armature
modifier costs more per vertex on a large mesh than on a small one (its working set leaves the CPU
caches); the skinning works block by block and does not.

Safety net: on the first frame a reader reads, the mesh is also evaluated the usual way (in a
reader scene of its own) and both results are compared; on a difference beyond float32 round-off
(:data:`CHECK_TOLERANCE` of the bounding-box diagonal) the reader falls back to the full evaluation
for the whole job. The weights are read once per reader through a temporary geometry-nodes
evaluation (:func:`vertex_group_weights`: vertex groups have no bulk accessor; a loop over
``mesh.vertices[i].groups`` costs 2 microseconds a vertex, 1.5 s at 700,000 vertices).
"""
from __future__ import annotations

import contextlib

import numpy as np

#: largest difference from Blender's result on the checked frame, relative to the bounding-box
#: diagonal (float32 round-off is ~1e-7 of it)
CHECK_TOLERANCE = 1e-5

#: vertex groups read per geometry-nodes evaluation (bounds the dense float32 attributes it holds:
#: 16 x 4 bytes a vertex)
GROUPS_PER_PASS = 16

#: name of the temporary object and node group of :func:`vertex_group_weights`
WEIGHTS_NAME = ".DT weights"
_ATTRIBUTE = "dt_w"  # prefix of the point attributes it stores


def _matrix(m) -> np.ndarray:
    """A ``mathutils.Matrix`` 4x4 -> ``(4, 4)`` float64 (rows)."""
    return np.array(m, dtype=np.float64)


def _rest_positions(mesh) -> np.ndarray:
    """The mesh's own vertex coordinates ``(n, 3)`` float32 (its ``position`` attribute)."""
    buf = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    attr = mesh.attributes.get("position")
    if attr is not None and attr.domain == 'POINT' and attr.data_type == 'FLOAT_VECTOR':
        attr.data.foreach_get("vector", buf)
    else:
        mesh.vertices.foreach_get("co", buf)
    return buf.reshape(-1, 3)


def _animated(idb) -> bool:
    adt = idb.animation_data
    return adt is not None and (adt.action is not None or len(adt.drivers) > 0 or len(adt.nla_tracks) > 0)


def skinning_armature(obj):
    """The armature object when ``obj``'s deformation is exactly what ``solver.skinning`` computes,
    else None (read by Blender's full evaluation). Conservative: one Armature modifier, shown in
    viewports, with an armature, vertex groups on, envelopes, preserve volume, multi-modifier and
    a vertex-group mask off; no shape keys; no B-bones and no envelope-multiplied weights among the
    deforming bones its groups name; the object's world matrix follows from its parent chain
    without evaluation (no constraints, no animation or drivers; no parent, or the armature object
    itself as an 'OBJECT' parent); neither the mesh nor the armature's data animated or driven
    (what is checked here then holds at every frame); the object and the armature can be read in
    a reader scene (``reading.can_isolate``) and neither is in edit mode."""
    from . import reading
    if obj is None or obj.type != 'MESH' or obj.data.shape_keys is not None or len(obj.modifiers) != 1:
        return None
    mod = obj.modifiers[0]
    if mod.type != 'ARMATURE' or not mod.show_viewport:
        return None
    arm = mod.object
    if arm is None or arm.type != 'ARMATURE' or arm.data is None or arm.pose is None:
        return None
    if (not mod.use_vertex_groups or mod.use_bone_envelopes or mod.use_deform_preserve_volume
            or mod.use_multi_modifier or mod.vertex_group):
        return None
    if len(obj.constraints) or _animated(obj) or obj.mode != 'OBJECT' or arm.mode == 'EDIT':
        return None
    # bone flags and B-bone segments live on the armature's data: animated there, they could change
    # after the one frame the reader checks (the pose itself is animated on the armature object)
    if _animated(arm.data) or _animated(obj.data):
        return None
    if obj.parent is not None and not (obj.parent == arm and obj.parent_type == 'OBJECT'):
        return None
    if not reading.can_isolate(obj):
        return None
    if (arm.rigid_body is not None or len(arm.modifiers) or reading.reads_a_scene(arm)
            or reading.reads_a_scene(arm.data)):
        return None
    names = {g.name for g in obj.vertex_groups}
    if any(nm.startswith(_ATTRIBUTE) for nm in names):  # (the weights' read stores such names)
        return None
    for pb in arm.pose.bones:
        bone = pb.bone
        if pb.name in names and bone.use_deform and (bone.bbone_segments > 1 or bone.use_envelope_multiply):
            return None
    return arm


@contextlib.contextmanager
def _temporary_weights_evaluator(scene, obj):
    """A temporary object sharing ``obj``'s mesh (its vertex groups with it) with a geometry-nodes
    modifier, in a reader scene of its own: yields ``(node group, object, view layer)``; all removed
    on exit."""
    import bpy

    from . import reading
    ng = bpy.data.node_groups.new(WEIGHTS_NAME, 'GeometryNodeTree')
    tmp_obj = None
    try:
        ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
        ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
        tmp_obj = bpy.data.objects.new(WEIGHTS_NAME, obj.data)
        tmp_obj.modifiers.new(WEIGHTS_NAME, 'NODES').node_group = ng
        with reading.reader_scene(scene, tmp_obj) as (_tmp, layer):
            yield ng, tmp_obj, layer
    finally:
        if tmp_obj is not None:
            bpy.data.objects.remove(tmp_obj)
        bpy.data.node_groups.remove(ng)


def _store_groups(ng, names):
    """Make ``ng`` copy the vertex groups ``names`` into float point attributes ``dt_w<i>``
    (:data:`_ATTRIBUTE`)."""
    ng.nodes.clear()
    gi, go = ng.nodes.new('NodeGroupInput'), ng.nodes.new('NodeGroupOutput')
    sock = gi.outputs[0]
    for i, name in enumerate(names):
        na = ng.nodes.new('GeometryNodeInputNamedAttribute')
        na.data_type = 'FLOAT'
        na.inputs["Name"].default_value = name
        st = ng.nodes.new('GeometryNodeStoreNamedAttribute')
        st.data_type, st.domain = 'FLOAT', 'POINT'
        st.inputs["Name"].default_value = f"{_ATTRIBUTE}{i}"
        ng.links.new(sock, st.inputs["Geometry"])
        ng.links.new(na.outputs["Attribute"], st.inputs["Value"])
        sock = st.outputs["Geometry"]
    ng.links.new(sock, go.inputs[0])


def vertex_group_weights(scene, obj, groups):
    """Weights of ``obj``'s vertex groups named ``groups`` (list of names): ``(vertices (e,) int64,
    group (e,) int64 = position in ``groups``, weights (e,) float64)``, the non-zero weights only.

    Read in bulk from a temporary geometry-nodes evaluation (a Named Attribute per group stored as
    a point attribute, read with ``foreach_get``), :data:`GROUPS_PER_PASS` groups at a time; the
    temporary object, node group and scene are removed on exit. The user's data is not changed."""
    n = len(obj.data.vertices)
    vs, gs, ws = [], [], []
    buf = np.empty(n, dtype=np.float32)
    with _temporary_weights_evaluator(scene, obj) as (ng, tmp_obj, layer):
        for g0 in range(0, len(groups), GROUPS_PER_PASS):
            part = groups[g0:g0 + GROUPS_PER_PASS]
            _store_groups(ng, part)
            layer.update()
            mesh = tmp_obj.evaluated_get(layer.depsgraph).data
            if mesh is None or len(mesh.vertices) != n:
                raise RuntimeError("the weights' evaluation changed the vertex count")
            for i in range(len(part)):
                mesh.attributes[f"{_ATTRIBUTE}{i}"].data.foreach_get("value", buf)
                nz = np.flatnonzero(buf)
                vs.append(nz)
                gs.append(np.full(len(nz), g0 + i, dtype=np.int64))
                ws.append(buf[nz].astype(np.float64))
    if not vs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(vs), np.concatenate(gs), np.concatenate(ws)


class SkinnedReader:
    """A job's frame reader through the pose (see the module's docstring): ``read(frame, out,
    shift)`` writes the world-space vertices minus ``shift`` into ``out`` ``(n, 3)`` float64.
    Made by :func:`skinned_reader`; ``path`` says which path reads ('skinning', or 'evaluation'
    after a failed check, ``note`` then says why)."""

    def __init__(self, stack, scene, obj, arm, role, full_reader):
        from ..solver import skinning

        from . import reading
        self.obj, self.arm, self.role = obj, arm, role
        self._scene, self._stack, self._full_reader = scene, stack, full_reader
        self.path, self.note, self.fallback = "skinning", "", None
        names = [pb.name for pb in arm.pose.bones]
        bones = arm.data.bones
        deforming = [i for i, nm in enumerate(names) if bones[nm].use_deform]
        index = {names[i]: k for k, i in enumerate(deforming)}
        groups = [g.name for g in obj.vertex_groups if g.name in index]
        v, g, w = vertex_group_weights(scene, obj, groups)
        gb = np.array([index[nm] for nm in groups], dtype=np.int64)
        n = len(obj.data.vertices)
        self.weights = skinning.SkinningWeights(n, v, gb[g] if len(g) else g, w, len(deforming))
        self._pose_index = np.array(deforming, dtype=np.int64)
        rest = np.stack([_matrix(bones[names[i]].matrix_local) for i in deforming]) \
            if deforming else np.zeros((0, 4, 4))
        self._rest_inv = np.linalg.inv(rest) if len(rest) else rest
        self._pose_buf = np.empty(len(names) * 16, dtype=np.float32)
        self._n_pose = len(names)
        self.rest = _rest_positions(obj.data)
        self._parented = obj.parent is not None
        basis = _matrix(obj.matrix_basis)
        self._basis = _matrix(obj.matrix_parent_inverse) @ basis if self._parented else basis
        self._tmp, self._layer = stack.enter_context(reading.reader_scene(scene, arm))
        self.scene = self._tmp  # (the reader scene: only the armature)
        self._checked = False

    def _matrices(self, shift):
        """Bone matrices ``(nb, 4, 4)`` from the mesh's local space to world space minus ``shift``,
        and the matrix of the unmoved vertices; None when the reader did not evaluate the pose."""
        arm_eval = self.arm.evaluated_get(self._layer.depsgraph)
        if not arm_eval.is_evaluated or arm_eval.pose is None or len(arm_eval.pose.bones) != self._n_pose:
            return None  # (e.g. an armature disabled in viewports: only evaluated as a dependency)
        A = _matrix(arm_eval.matrix_world)
        arm_eval.pose.bones.foreach_get("matrix", self._pose_buf)
        pose = self._pose_buf.reshape(-1, 4, 4).transpose(0, 2, 1)[self._pose_index].astype(np.float64)
        Mo = A @ self._basis if self._parented else self._basis  # the mesh's world matrix
        premat = np.linalg.solve(A, Mo)  # mesh local -> armature space
        G = A @ (pose @ self._rest_inv) @ premat
        R = Mo.copy()
        if shift is not None:
            G[:, :3, 3] -= shift
            R[:3, 3] -= shift
        return G, R

    def read(self, frame, out, shift=None):
        from ..solver import skinning
        if self.fallback is not None:
            return self.fallback.read(frame, out, shift)
        self._tmp.frame_set(int(frame))
        matrices = self._matrices(shift)
        if matrices is None:
            self._use_full(self._open_full(), "the armature was not evaluated in the reader scene")
            return self.fallback.read(frame, out, shift)
        skinning.skin(self.rest, self.weights, matrices[0], out, rest_matrix=matrices[1])
        if not self._checked:
            self._checked = True
            self._check(frame, out, shift)
        return out

    def _open_full(self):
        """``(exit stack, reader)``: a full-evaluation reader of the object."""
        full = contextlib.ExitStack()
        try:
            return full, self._full_reader(full)
        except BaseException:
            full.close()
            raise

    def _use_full(self, opened, note):
        """Read by full evaluation from now on (``opened``: :meth:`_open_full`'s), with ``note``."""
        full, reader = opened
        self._stack.push(full)  # (kept open until the job's reader closes)
        self.fallback, self.path, self.note = reader, "evaluation", note

    def _check(self, frame, out, shift):
        """Blender's own result at ``frame`` against ``out``; on a difference, the full path from
        here on (``out`` then holds Blender's result)."""
        from ..solver.mesh import bounding_box_diagonal
        full, reader = opened = self._open_full()
        try:
            blender = reader.read(frame, np.empty_like(out), shift)
        except BaseException:
            full.close()
            raise
        diff = float(np.abs(blender - out).max()) if len(out) else 0.0
        # (the box of every 8th vertex: within the whole box, so the tolerance only gets stricter;
        # the whole box's min/max over (n, 3) cost as much as the rest of the check)
        tol = CHECK_TOLERANCE * max(bounding_box_diagonal(blender[::8]), 1e-12)
        if diff <= tol:
            full.close()
            return
        self._use_full(opened, f"skinning differed from Blender's Armature by {diff:.3g} (tolerance {tol:.3g})")
        out[...] = blender


def skinned_reader(stack, scene, obj, role, full_reader):
    """A :class:`SkinnedReader` for ``obj`` entered on ``stack`` (an ``ExitStack``), or None when
    its deformation is not plain skinning (:func:`skinning_armature`) or its weights cannot be read
    in bulk. ``full_reader(stack)``: makes the full-evaluation reader of the same object (for the
    check and the fallback)."""
    arm = skinning_armature(obj)
    if arm is None:
        return None
    try:
        return SkinnedReader(stack, scene, obj, arm, role, full_reader)
    except (RuntimeError, KeyError, AttributeError, TypeError, ValueError):
        return None  # (the weights' bulk read failed, e.g. a node API of another release: Blender's path)
