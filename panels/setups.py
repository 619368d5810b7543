"""The setup list panel and the shape-key list of the Source & Target panel (layout only)."""
import bpy

from ..blender import setups, shapekey_transfer

CATEGORY = "Deformation Transfer"


class DT_UL_setups(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        layout.prop(item, "name", text="", emboss=False, icon='OBJECT_DATA')


class DT_UL_shape_keys(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "use", text="")
        row.label(text=item.name, icon='SHAPEKEY_DATA')

    def filter_items(self, context, data, propname):
        coll = getattr(data, propname)
        pattern = data.key_filter
        flags = [self.bitflag_filter_item if shapekey_transfer.matches_filter(it.name, pattern) else 0
                 for it in coll]
        return flags, []


def draw_shape_keys(col, s):
    """Source kind 'Shape keys': the source's keys with checkboxes, filter, all/none."""
    opts = s.shape_keys
    src = s.source
    names = [kb.name for kb in shapekey_transfer.source_key_blocks(src)] if src is not None else []
    if src is None:
        col.label(text="Choose a source with shape keys", icon='INFO')
        return
    if not names:
        col.label(text=f"'{src.name}' has no shape keys besides its Basis", icon='ERROR')
        return
    col.prop(opts, "key_filter", icon='VIEWZOOM')
    if [k.name for k in opts.choices] != names:
        col.operator("deformation_transfer.shape_keys_refresh", icon='FILE_REFRESH',
                     text=f"List the {len(names)} shape keys")
    else:
        col.template_list("DT_UL_shape_keys", "", opts, "choices", opts, "active_key", rows=5)
    row = col.row(align=True)
    row.operator("deformation_transfer.shape_keys_select", text="All", icon='CHECKBOX_HLT').use = True
    row.operator("deformation_transfer.shape_keys_select", text="None", icon='CHECKBOX_DEHLT').use = False
    col.prop(opts, "overwrite_user_keys")
    if s.source_reference != 'REST':
        box = col.box()
        box.alert = True
        box.label(text="Shape keys need Reference: Undeformed mesh", icon='ERROR')
        box.label(text="(the source's Basis), then Fit again", icon='BLANK1')
    else:
        col.label(text="Source reference: its Basis shape key", icon='INFO')


class DT_PT_setups(bpy.types.Panel):
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = CATEGORY
    bl_label = "Setups"
    bl_idname = "DT_PT_setups"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        scene = context.scene
        layout = self.layout
        row = layout.row()
        if len(setups.items(scene)) == 0:
            row.label(text="One setup (the panels below)", icon='INFO')
        else:
            row.template_list("DT_UL_setups", "", scene, setups.SETUPS, scene, setups.INDEX, rows=3)
        col = row.column(align=True)
        col.operator("deformation_transfer.setup_add", icon='ADD', text="").duplicate = False
        col.operator("deformation_transfer.setup_remove", icon='REMOVE', text="")
        col.operator("deformation_transfer.setup_add", icon='DUPLICATE', text="").duplicate = True
        r = layout.row()
        r.scale_y = 1.2
        r.operator("deformation_transfer.transfer_all", icon='PLAY')


classes = (DT_UL_setups, DT_UL_shape_keys, DT_PT_setups)
