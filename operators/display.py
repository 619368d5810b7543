"""Fitted-mesh preview and correspondence colours."""
from __future__ import annotations

import bpy

from ..blender import colors, geometry, pipeline, storage
from ..blender.errors import BlenderInputError
from . import polls, reports


def _stored(context):
    from ..correspondence import Correspondence
    data, meta = storage.load(context.scene)
    if data is None:
        raise BlenderInputError("No correspondence yet: set markers and run Fit first")
    return Correspondence.from_dict(data), meta


def _has_colors(obj):
    return obj is not None and obj.type == 'MESH' and colors.ATTRIBUTE in obj.data.color_attributes


class DT_OT_show_fitted(bpy.types.Operator):
    """Show the fitted mesh of the last fit as a wireframe preview object"""
    bl_idname = "deformation_transfer.show_fitted"
    bl_label = "Show Fitted Mesh"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return polls.stored_correspondence(cls, context)

    def execute(self, context):
        s = context.scene.deformation_transfer
        try:
            src, tgt = pipeline.check_objects(s)
            corr, meta = _stored(context)
            like = src if corr.fitted == "source" else tgt
            if len(like.data.vertices) != len(corr.fitted_vertices):
                raise BlenderInputError("The stored fitted mesh no longer matches the "
                                 f"{corr.fitted} object: Fit again")
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        ob = colors.make_preview(context.scene.collection, like, corr.fitted_vertices, scene=context.scene)
        self.report({'INFO'}, f"Preview object '{ob.name}' ({corr.fitted} fitted onto the other mesh)")
        return {'FINISHED'}


class DT_OT_remove_fitted(bpy.types.Operator):
    """Remove the fitted-mesh preview object"""
    bl_idname = "deformation_transfer.remove_fitted"
    bl_label = "Remove Fitted Preview"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if context.scene is None or colors.find_preview(context.scene) is None:
            cls.poll_message_set("No fitted-mesh preview object")
            return False
        return True

    def execute(self, context):
        if not colors.remove_preview(context.scene):
            self.report({'WARNING'}, "No preview object")
            return {'CANCELLED'}
        return {'FINISHED'}


class DT_OT_color_correspondence(bpy.types.Operator):
    """Colour source and target by the correspondence (source by position, target triangles
    by the colour of a paired source triangle)"""
    bl_idname = "deformation_transfer.color_correspondence"
    bl_label = "Color Correspondence"
    bl_options = {'REGISTER', 'UNDO'}

    remove: bpy.props.BoolProperty(name="Remove", default=False, description="Remove the colours instead")

    @classmethod
    def poll(cls, context):
        # (poll cannot see ``remove``: removing is possible while either object has the colours)
        s = polls.transfer_settings(context)
        if s is not None and (_has_colors(s.source) or _has_colors(s.target)):
            return True
        return polls.stored_correspondence(cls, context)

    def execute(self, context):
        s = context.scene.deformation_transfer
        try:
            src, tgt = pipeline.check_objects(s)
            from ..blender import safety
            for role, ob in (("source", src), ("target", tgt)):  # colours on linked data are lost
                safety.check_output_object(ob, 'MESH_DATA', role)
            if self.remove:
                colors.remove_colors(src)
                colors.remove_colors(tgt)
                return {'FINISHED'}
            corr, meta = _stored(context)
            why = pipeline.stale_reason(meta, src, tgt, s)
            if why and "reference pose" not in why:
                raise BlenderInputError("Stale correspondence: " + why)
            Vs = geometry.apply_matrix(geometry.matrix_to_numpy(src.matrix_world), geometry.rest_vertices(src))
            Fs, src_t2p = geometry.mesh_triangles(src.data)
            Ft, tgt_t2p = geometry.mesh_triangles(tgt.data)
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        st = colors.source_triangle_colors(Vs, Fs)
        tt = colors.target_triangle_colors(st, corr.pairs, len(Ft))
        colors.write_corner_colors(src, colors.polygon_colors(st, src_t2p, len(src.data.polygons)))
        colors.write_corner_colors(tgt, colors.polygon_colors(tt, tgt_t2p, len(tgt.data.polygons)))
        if context.space_data is not None and context.space_data.type == 'VIEW_3D':
            shading = context.space_data.shading
            if shading.type == 'SOLID':
                shading.color_type = 'VERTEX'
        return {'FINISHED'}


classes = (DT_OT_show_fitted, DT_OT_remove_fitted, DT_OT_color_correspondence)
