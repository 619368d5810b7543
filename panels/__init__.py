"""3D View sidebar panels, tab "Deformation Transfer" (layout only; no logic)."""
import bpy

from ..blender import colors, live, pipeline, pointcache, storage

CATEGORY = "Deformation Transfer"


class _Panel:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = CATEGORY


class DT_UL_markers(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.label(text=f"{index + 1}")
        row.prop(item, "source_vertex", text="", emboss=False)
        row.prop(item, "target_vertex", text="", emboss=False)


class DT_PT_objects(_Panel, bpy.types.Panel):
    bl_label = "Source & Target"
    bl_idname = "DT_PT_objects"

    def draw(self, context):
        s = context.scene.deformation_transfer
        col = self.layout.column()
        col.prop(s, "source")
        row = col.row()
        row.prop(s, "source_reference", text="Reference")
        if s.source_reference == 'FRAME':
            row.prop(s, "source_reference_frame", text="")
        col.separator()
        col.prop(s, "target")
        if s.target is not None and s.target.type == 'MESH':
            ref = "Basis shape key" if s.target.data.shape_keys else "undeformed mesh"
            col.label(text=f"Target reference: {ref}", icon='INFO')
        col.separator()
        col.prop(s, "source_kind", expand=True)
        if s.source_kind == 'SHAPE_KEYS':
            _setups.draw_shape_keys(col, s)
            return
        col.prop(s, "use_scene_range")
        row = col.row(align=True)
        row.enabled = not s.use_scene_range
        row.prop(s, "frame_start")
        row.prop(s, "frame_end")


class DT_PT_markers(_Panel, bpy.types.Panel):
    bl_label = "Markers"
    bl_idname = "DT_PT_markers"

    def draw(self, context):
        s = context.scene.deformation_transfer
        layout = self.layout
        head = layout.row(align=True)
        head.label(text="Pair")
        head.label(text="Source vertex")
        head.label(text="Target vertex")
        head.label(text="")  # above the buttons column
        row = layout.row()
        row.template_list("DT_UL_markers", "", s, "markers", s, "active_marker", rows=4)
        col = row.column(align=True)
        col.operator("deformation_transfer.marker_add_pair", icon='ADD', text="")
        col.operator("deformation_transfer.marker_remove", icon='REMOVE', text="")
        col.separator()
        col.operator("deformation_transfer.marker_select", icon='ZOOM_SELECTED', text="")
        col.operator("deformation_transfer.marker_clear", icon='X', text="")
        row = layout.row(align=True)
        row.operator("deformation_transfer.markers_import", icon='IMPORT', text="Import")
        row.operator("deformation_transfer.markers_export", icon='EXPORT', text="Export")
        row = layout.row(align=True)  # issue 12: mirrored pairs
        row.operator("deformation_transfer.markers_mirror", icon='MOD_MIRROR', text="Mirror")
        row.prop(s, "mirror_axis", text="")
        row.prop(s, "mirror_tolerance", text="Tol.")
        layout.prop(s, "show_overlay")
        hint = layout.column(align=True)
        hint.label(text="Add pair: Edit Mode on both objects,", icon='INFO')
        hint.label(text="one vertex selected on each", icon='BLANK1')


class DT_PT_correspondence(_Panel, bpy.types.Panel):
    bl_label = "Correspondence"
    bl_idname = "DT_PT_correspondence"

    def draw(self, context):
        s = context.scene.deformation_transfer
        layout = self.layout
        col = layout.column()
        col.prop(s, "w_smooth")
        col.prop(s, "w_identity")
        col.prop(s, "w_closest")
        col.prop(s, "pair_threshold")
        col.prop(s, "fitted")
        col.prop(s, "auto_orient")
        col.prop(s, "fit_settle")
        row = col.row(align=True)
        row.scale_y = 1.3
        row.operator("deformation_transfer.fit", icon='MOD_MESHDEFORM')
        row.operator("deformation_transfer.identity_correspondence", text="", icon='LINKED')
        state, msg = pipeline.correspondence_status(context.scene, cached=True)
        if state == 'STALE':
            box = col.box()
            box.alert = True
            box.label(text="Correspondence is stale", icon='ERROR')
            box.label(text=msg)
        elif state == 'NONE':
            col.label(text=msg, icon='INFO')
        if s.fit_stats and state != 'NONE':
            box = col.box()
            for part in s.fit_stats.split("; "):
                box.label(text=part)
            _draw_gap_legend(col, s)
        row = col.row(align=True)
        row.enabled = state != 'NONE'
        if colors.find_preview(context.scene) is None:
            row.operator("deformation_transfer.show_fitted", icon='HIDE_OFF')
        else:
            row.operator("deformation_transfer.remove_fitted", icon='HIDE_ON')
        row = col.row(align=True)
        row.enabled = state != 'NONE'
        row.operator("deformation_transfer.color_correspondence", icon='COLOR')
        row.operator("deformation_transfer.color_correspondence", text="", icon='X').remove = True
        if storage.has_correspondence(context.scene):
            col.operator("deformation_transfer.clear_correspondence", icon='TRASH')


def _draw_gap_legend(col, s):
    """Legend of the 'DT Fit Gaps' colour attribute and the worst regions (issue 12)."""
    from ..correspondence.quality import GAP_FULL_SCALE
    tgt = s.target
    if tgt is None or tgt.type != 'MESH' or tgt.data.color_attributes.get(colors.GAP_ATTRIBUTE) is None:
        return  # no gap map (an identity correspondence, or removed)
    box = col.box()
    box.label(text=f"Colour attribute '{colors.GAP_ATTRIBUTE}':", icon='COLOR')
    box.label(text=f"green on the surface, yellow {50 * GAP_FULL_SCALE:g} %, "
                   f"red {100 * GAP_FULL_SCALE:g} % of the size or more", icon='BLANK1')
    box.label(text="magenta: triangles without a partner", icon='BLANK1')
    if s.fit_regions:
        box.label(text="Worst regions (add markers there):")
        for line in s.fit_regions.split("; "):
            box.label(text=line, icon='DOT')


class DT_PT_transfer(_Panel, bpy.types.Panel):
    bl_label = "Transfer"
    bl_idname = "DT_PT_transfer"

    def draw(self, context):
        s = context.scene.deformation_transfer
        col = self.layout.column()
        if s.source_kind == 'SHAPE_KEYS':
            col.label(text="Output: one target shape key per chosen source key", icon='SHAPEKEY_DATA')
        else:
            col.prop(s, "output", expand=True)
        if s.output == 'POINT_CACHE' and s.source_kind != 'SHAPE_KEYS':
            col.prop(s, "cache_path")
        if s.target is not None and s.target.type == 'MESH':
            why = pointcache.other_deformers(s.target)
            if why:
                box = col.box()
                box.alert = True
                box.label(text=f"Target has deforming modifiers: {', '.join(why)}", icon='ERROR')
                box.label(text="The result would be deformed twice: disable them", icon='BLANK1')
        is_live = live.is_live(s.target)
        row = col.row(align=True)
        row.scale_y = 1.4
        row.operator("deformation_transfer.transfer", icon='PLAY', text="Bake" if is_live else "Transfer")
        row.operator("deformation_transfer.live", text="Live", icon='REC', depress=is_live).enable = not is_live
        if is_live:
            col.label(text=live.status_text(s.target), icon='INFO')
        if s.transfer_timings:
            col.label(text=s.transfer_timings)


from . import editing as _editing  # noqa: E402  (Animation Editing; its sub-panel needs DT_PT_transfer first)
from . import setups as _setups  # noqa: E402  (setup list, shape-key list)

classes = _setups.classes + (DT_UL_markers, DT_PT_objects, DT_PT_markers, DT_PT_correspondence, DT_PT_transfer) + _editing.classes
