"""Operators of the shape-key list and of the setup list (thin: blender/setups.py and
blender/shapekey_transfer.py do the work)."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty

from ..blender import setups, shapekey_transfer
from . import polls, reports
from .jobs import JobOperator


class _ShapeKeyListOperator:
    """An operator on the source's shape-key list (needs a source mesh)."""
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return polls.source_mesh(cls, context)


class DT_OT_shape_keys_refresh(_ShapeKeyListOperator, bpy.types.Operator):
    """List the source's shape keys (new keys are checked; your choices are kept)"""
    bl_idname = "deformation_transfer.shape_keys_refresh"
    bl_label = "Refresh Shape Keys"

    def execute(self, context):
        s = polls.transfer_settings(context)
        shapekey_transfer.sync_key_list(s.shape_keys, s.source)
        if len(s.shape_keys.choices) == 0:
            self.report({'WARNING'}, f"'{s.source.name}' has no shape keys besides its Basis")
        return {'FINISHED'}


class DT_OT_shape_keys_select(_ShapeKeyListOperator, bpy.types.Operator):
    """Check or uncheck every listed shape key that matches the filter"""
    bl_idname = "deformation_transfer.shape_keys_select"
    bl_label = "Select Shape Keys"

    use: BoolProperty(name="Check", default=True)

    def execute(self, context):
        s = polls.transfer_settings(context)
        opts = s.shape_keys
        shapekey_transfer.sync_key_list(opts, s.source)
        for item in opts.choices:
            if shapekey_transfer.matches_filter(item.name, opts.key_filter):
                item.use = self.use
        return {'FINISHED'}


class DT_OT_setup_add(bpy.types.Operator):
    """Add a transfer setup (a copy of the active one with Duplicate) and make it active"""
    bl_idname = "deformation_transfer.setup_add"
    bl_label = "Add Setup"
    bl_options = {'REGISTER', 'UNDO'}

    duplicate: BoolProperty(name="Duplicate", default=False)

    @classmethod
    def poll(cls, context):
        return polls.has_scene(cls, context)

    def execute(self, context):
        i = setups.add(context.scene, duplicate=self.duplicate)
        self.report({'INFO'}, f"Setup '{setups.items(context.scene)[i].name}' added")
        return {'FINISHED'}


class DT_OT_setup_remove(bpy.types.Operator):
    """Remove the active setup (its objects and their keys stay as they are)"""
    bl_idname = "deformation_transfer.setup_remove"
    bl_label = "Remove Setup"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if not polls.has_scene(cls, context):
            return False
        if len(setups.items(context.scene)) <= 1:
            cls.poll_message_set("The last setup cannot be removed")
            return False
        return True

    def execute(self, context):
        try:
            setups.remove(context.scene)
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        return {'FINISHED'}


class DT_OT_transfer_all(JobOperator, bpy.types.Operator):
    """Run the transfer of every setup in turn (one progress bar, one undo step)"""
    bl_idname = "deformation_transfer.transfer_all"
    bl_label = "Transfer All"
    _done = ()  # the setups written so far (make_job starts the list)

    def make_job(self, context):
        self._done = []
        return setups.transfer_all_job(context.scene, context.view_layer, bpy.data.filepath,
                                       done=self._done)

    def done_message(self, result):
        return (f"Transfer all: {len(result['done'])} setup(s) done"
                + (f", {len(result['failed'])} failed" if result["failed"] else ""))

    def warnings(self, context, result):
        out = [f"Setup '{name}' not done: {msg}" for name, msg in result["failed"]]
        for name, res in result["done"]:
            if res.get("shape_keys"):
                out += [f"Setup '{name}': {w}" for w in shapekey_transfer.warnings(res)]
        return out

    def _cancelled(self, message):
        done = self._done
        if done:  # keep one undo step for what was written
            self.report({'WARNING'}, f"Cancelled after {len(done)} setup(s) ({', '.join(done)}): "
                                     "Ctrl Z undoes them")
            return {'FINISHED'}
        self.report({'WARNING'}, "Cancelled: nothing was changed")
        return {'CANCELLED'}


classes = (DT_OT_shape_keys_refresh, DT_OT_shape_keys_select, DT_OT_setup_add, DT_OT_setup_remove,
           DT_OT_transfer_all)
