"""Marker-pair operators: add from the edit-mode selection (or explicit indices), remove,
clear, select (highlight + frame), import/export marker files."""
from __future__ import annotations

import bpy
from bpy.props import IntProperty, StringProperty, BoolProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..blender import pipeline
from ..blender.errors import BlenderInputError
from ..fileio.markers import read_markers, write_markers
from . import polls, reports


def _selected_vertex(obj, role):
    """The single selected vertex of ``obj`` in edit mode."""
    import bmesh
    if obj.mode != 'EDIT':
        raise BlenderInputError(
            "Enter Edit Mode on both source and target (select both, Tab) and select one vertex on each, "
            "or give source_vertex/target_vertex")
    bm = bmesh.from_edit_mesh(obj.data)
    sel = [v.index for v in bm.verts if v.select]
    if len(sel) != 1:
        raise BlenderInputError(f"Select exactly one vertex on the {role} '{obj.name}' ({len(sel)} selected)")
    return sel[0]


def _vertex_count(obj):
    if obj.mode == 'EDIT':
        import bmesh
        return len(bmesh.from_edit_mesh(obj.data).verts)
    return len(obj.data.vertices)


class _PairOperator:
    """An operator on the chosen source and target (Edit Mode allowed): needs both."""

    @classmethod
    def poll(cls, context):
        return polls.source_and_target(cls, context)


class DT_OT_marker_add_pair(_PairOperator, bpy.types.Operator):
    """Add a marker pair: the selected vertex on the source and the selected vertex on the target
    (both in multi-object Edit Mode), or explicit vertex indices"""
    bl_idname = "deformation_transfer.marker_add_pair"
    bl_label = "Add Marker Pair"
    bl_options = {'REGISTER', 'UNDO'}

    source_vertex: IntProperty(name="Source vertex", default=-1, min=-1,
                               description="Source vertex index (-1: the edit-mode selection)")
    target_vertex: IntProperty(name="Target vertex", default=-1, min=-1,
                               description="Target vertex index (-1: the edit-mode selection)")

    def execute(self, context):
        s = context.scene.deformation_transfer
        try:
            src, tgt = pipeline.check_objects(s, allow_edit_mode=True)
            a = self.source_vertex if self.source_vertex >= 0 else _selected_vertex(src, "source")
            b = self.target_vertex if self.target_vertex >= 0 else _selected_vertex(tgt, "target")
            ns, nt = _vertex_count(src), _vertex_count(tgt)
            if a >= ns:
                raise BlenderInputError(f"Source vertex {a} does not exist on '{src.name}' ({ns} vertices)")
            if b >= nt:
                raise BlenderInputError(f"Target vertex {b} does not exist on '{tgt.name}' ({nt} vertices)")
            for i, m in enumerate(s.markers):
                if m.source_vertex == a and m.target_vertex == b:
                    raise BlenderInputError(f"The pair ({a}, {b}) is already marker {i + 1}")
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        m = s.markers.add()
        m.source_vertex, m.target_vertex = a, b
        s.active_marker = len(s.markers) - 1
        self.report({'INFO'}, f"Marker {len(s.markers)}: source {a} - target {b}")
        return {'FINISHED'}


class _OneMarkerOperator:
    """An operator on one marker pair: ``index`` (-1: the active one); ``apply(context, settings, i)``
    does the work once the pair is known to exist (else ``missing`` is reported)."""
    bl_options = {'REGISTER', 'UNDO'}
    missing = "No such marker pair"

    @classmethod
    def poll(cls, context):
        return polls.markers(cls, context)

    def execute(self, context):
        s = context.scene.deformation_transfer
        i = self.index if self.index >= 0 else s.active_marker
        if not 0 <= i < len(s.markers):
            self.report({'ERROR'}, self.missing)
            return {'CANCELLED'}
        return self.apply(context, s, i)


class DT_OT_marker_remove(_OneMarkerOperator, bpy.types.Operator):
    """Remove the active marker pair"""
    bl_idname = "deformation_transfer.marker_remove"
    bl_label = "Remove Marker Pair"
    missing = "No marker pair to remove"

    index: IntProperty(default=-1, min=-1, description="Marker to remove (-1: the active one)")

    def apply(self, context, s, i):
        s.markers.remove(i)
        s.active_marker = min(i, len(s.markers) - 1) if len(s.markers) else 0
        return {'FINISHED'}


class DT_OT_marker_clear(bpy.types.Operator):
    """Remove all marker pairs"""
    bl_idname = "deformation_transfer.marker_clear"
    bl_label = "Clear Markers"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return polls.markers(cls, context)

    def execute(self, context):
        s = context.scene.deformation_transfer
        s.markers.clear()
        s.active_marker = 0
        return {'FINISHED'}


class DT_OT_marker_select(_OneMarkerOperator, bpy.types.Operator):
    """Make a marker pair active (highlighted) and frame it in the viewport"""
    bl_idname = "deformation_transfer.marker_select"
    bl_label = "Select Marker Pair"

    index: IntProperty(default=-1, min=-1)
    frame: BoolProperty(name="Frame in view", default=True)

    def apply(self, context, s, i):
        s.active_marker = i
        if self.frame and context.area is not None and context.area.type == 'VIEW_3D':
            from ..blender import overlay
            pts = overlay.marker_world_points(context, s, [i])
            if pts is not None:
                a, b = pts
                rv3d = context.region_data
                if rv3d is not None:
                    from mathutils import Vector
                    mid = (Vector(a) + Vector(b)) * 0.5
                    rv3d.view_location = mid
                    rv3d.view_distance = max((Vector(a) - Vector(b)).length * 2.0, 0.5)
                context.area.tag_redraw()
        return {'FINISHED'}


class DT_OT_markers_mirror(bpy.types.Operator):
    """Add for every marker pair its mirror pair across each object's local symmetry plane
    (the nearest vertex to the mirrored position, within the tolerance)"""
    bl_idname = "deformation_transfer.markers_mirror"
    bl_label = "Mirror Markers"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return polls.markers(cls, context) and polls.source_and_target(cls, context)

    def execute(self, context):
        from ..blender.geometry import rest_vertices
        from ..correspondence.mirror import mirror_markers
        s = context.scene.deformation_transfer
        try:
            src, tgt = pipeline.check_objects(s)
            markers = pipeline.marker_array(s)
            pipeline.check_markers(markers, src, tgt)
            res = mirror_markers(rest_vertices(src), rest_vertices(tgt), markers, axis=s.mirror_axis,
                                 tolerance=s.mirror_tolerance)
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        # everything is decided above; the list changes only here, all pairs at once
        for a, b in res.added:
            m = s.markers.add()
            m.source_vertex, m.target_vertex = int(a), int(b)
        if len(res.added):
            s.active_marker = len(s.markers) - 1
        self.report({'WARNING'} if res.missing else {'INFO'}, f"{res.summary()} (plane {s.mirror_axis} = 0)")
        return {'FINISHED'}


class DT_OT_markers_import(_PairOperator, bpy.types.Operator, ImportHelper):
    """Read marker pairs from a text file (one 'source_vertex target_vertex' pair per line)"""
    bl_idname = "deformation_transfer.markers_import"
    bl_label = "Import Markers"
    bl_options = {'REGISTER', 'UNDO'}

    filename_ext = ".txt"
    filter_glob: StringProperty(default="*.txt;*.markers", options={'HIDDEN'})
    append: BoolProperty(name="Append", default=False, description="Keep the existing markers")

    def execute(self, context):
        s = context.scene.deformation_transfer
        try:
            src, tgt = pipeline.check_objects(s, allow_edit_mode=True)
            # always a path (never marker text); '//' is relative to the .blend
            path = bpy.path.abspath(self.filepath)
            pairs = read_markers(path, len(src.data.vertices), len(tgt.data.vertices))
        except reports.FILE_ERRORS as exc:
            return reports.cancelled(self, exc)
        if not self.append:
            s.markers.clear()
        for a, b in pairs:
            m = s.markers.add()
            m.source_vertex, m.target_vertex = int(a), int(b)
        s.active_marker = max(len(s.markers) - 1, 0)
        self.report({'INFO'}, f"Read {len(pairs)} marker pairs")
        return {'FINISHED'}


class DT_OT_markers_export(bpy.types.Operator, ExportHelper):
    """Write the marker pairs to a text file"""
    bl_idname = "deformation_transfer.markers_export"
    bl_label = "Export Markers"
    bl_options = {'REGISTER'}  # writes a file, changes nothing in the scene: no undo step

    filename_ext = ".txt"
    filter_glob: StringProperty(default="*.txt;*.markers", options={'HIDDEN'})

    @classmethod
    def poll(cls, context):
        return polls.markers(cls, context)

    def execute(self, context):
        s = context.scene.deformation_transfer
        pairs = pipeline.marker_array(s)
        try:
            comment = None
            if s.source is not None and s.target is not None:
                comment = f"source {s.source.name} -> target {s.target.name}"
            write_markers(self.filepath, pairs, comment)
        except reports.FILE_ERRORS as exc:
            return reports.cancelled(self, exc)
        self.report({'INFO'}, f"Wrote {len(pairs)} marker pairs to {self.filepath}")
        return {'FINISHED'}


classes = (DT_OT_marker_add_pair, DT_OT_marker_remove, DT_OT_marker_clear, DT_OT_marker_select,
           DT_OT_markers_mirror, DT_OT_markers_import, DT_OT_markers_export)
