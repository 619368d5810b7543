"""Animation-editing operators (thin: blender/editing.py does the I/O, editing/ the math)."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, IntProperty

from ..blender import editing
from . import polls, reports
from .jobs import JobOperator


def _settings(context):
    return editing.settings_of(context.scene)


class DT_OT_edit_make_copy(bpy.types.Operator):
    """Duplicate the animated object's evaluated mesh at the current frame (no modifiers, no armature)
    as a new object to sculpt, and register it as the edit of this frame"""
    bl_idname = "deformation_transfer.edit_make_copy"
    bl_label = "Make Editable Copy of This Frame"
    bl_options = {'REGISTER', 'UNDO'}

    for_transfer: BoolProperty(name="For the transfer", default=False, options={'SKIP_SAVE'},
                               description="Copy the transfer source and use it as the transfer's edit")

    @classmethod
    def poll(cls, context):
        return polls.has_scene(cls, context)

    def execute(self, context):
        s = _settings(context)
        try:
            if self.for_transfer:
                src = context.scene.deformation_transfer.source
                if src is None:
                    raise editing.BlenderInputError("No source object is set")
                copy = editing.make_editable_copy(context, src, register=False)
                s.transfer_use_edit = True
                s.transfer_edit_frame = context.scene.frame_current
                s.transfer_edit_object = copy
            else:
                if s.obj is None:
                    raise editing.BlenderInputError("Choose the animated object first")
                copy = editing.make_editable_copy(context, s.obj)
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        for ob in context.view_layer.objects:
            ob.select_set(False)
        copy.select_set(True)
        context.view_layer.objects.active = copy
        step = "Transfer" if self.for_transfer else "Propagate"
        self.report({'INFO'}, f"'{copy.name}': sculpt it, then {step}")
        return {'FINISHED'}


class DT_OT_edit_add(bpy.types.Operator):
    """Add an edited-frame slot (frame = the current frame; choose its edited object)"""
    bl_idname = "deformation_transfer.edit_add"
    bl_label = "Add Edited Frame"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return polls.has_scene(cls, context)

    def execute(self, context):
        s = _settings(context)
        e = s.edits.add()
        e.frame = context.scene.frame_current
        s.active_edit = len(s.edits) - 1
        return {'FINISHED'}


class DT_OT_edit_remove(bpy.types.Operator):
    """Remove the selected edited frame (its edited object is kept)"""
    bl_idname = "deformation_transfer.edit_remove"
    bl_label = "Remove Edited Frame"
    bl_options = {'REGISTER', 'UNDO'}

    index: IntProperty(name="Index", default=-1, options={'SKIP_SAVE'})

    @classmethod
    def poll(cls, context):
        return polls.edited_frames(cls, context)

    def execute(self, context):
        s = _settings(context)
        i = self.index if self.index >= 0 else s.active_edit
        if not 0 <= i < len(s.edits):
            self.report({'ERROR'}, "No edited frame selected")
            return {'CANCELLED'}
        s.edits.remove(i)
        s.active_edit = max(0, min(s.active_edit, len(s.edits) - 1))
        return {'FINISHED'}


class DT_OT_edit_propagate(JobOperator, bpy.types.Operator):
    """Rebuild every frame of the animated object with the edits, onto a new object (the original
    is left untouched); Esc cancels"""
    bl_idname = "deformation_transfer.edit_propagate"
    bl_label = "Propagate"

    def make_job(self, context):
        return editing.propagate_job(context.scene, context.view_layer, bpy.data.filepath)

    def warnings(self, context, result):
        return list(result.get("warnings", []))

    def done_message(self, result):
        t = result["timings"]
        where = f" ({result['path']})" if result.get("path") else ""
        return (f"Propagated onto '{result['result'].name}'{where}: {t['frames']} frames, setup "
                f"{t['setup_s']:.2f} s, solve {t['solve_s']:.2f} s")


classes = (DT_OT_edit_make_copy, DT_OT_edit_add, DT_OT_edit_remove, DT_OT_edit_propagate)
