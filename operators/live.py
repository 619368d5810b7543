"""Live preview operators (thin: blender/live.py does the work)."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..blender import live, pipeline
from . import polls, reports


class DT_OT_live(bpy.types.Operator):
    """Live preview: the target shows the transferred pose of the current frame while you scrub,
    play or pose the source (no shape key per frame). Off restores the target exactly"""
    bl_idname = "deformation_transfer.live"
    bl_label = "Live"
    bl_options = {'REGISTER', 'UNDO'}

    enable: BoolProperty(name="Enable", default=True, options={'SKIP_SAVE'},
                         description="Turn Live on (off: restore the target)")
    target: StringProperty(name="Target", default="", options={'SKIP_SAVE'},
                           description="Live target to turn off (default: the Transfer panel's target)")

    @classmethod
    def poll(cls, context):
        s = polls.transfer_settings(context)
        if s is not None and live.is_live(s.target):
            return True  # it can always be turned off
        return polls.source_and_target(cls, context)

    def execute(self, context):
        s = pipeline.settings_of(context.scene)
        tgt = bpy.data.objects.get(self.target) if self.target else s.target
        try:
            if self.enable:
                src, tgt = pipeline.check_objects(s)
                entry = live.start(context.scene, src, tgt, context.view_layer)
                self.report({'INFO'}, f"Live on: '{tgt.name}' follows '{src.name}' (first frame in "
                                      f"{entry.first_frame_s:.2f} s)")
            else:
                if tgt is None or not live.stop(tgt):
                    self.report({'WARNING'}, "Live is not on for this target")
                    return {'CANCELLED'}
                self.report({'INFO'}, f"Live off: '{tgt.name}' restored")
        except reports.USER_ERRORS as exc:
            return reports.cancelled(self, exc)
        return {'FINISHED'}


class DT_OT_live_report(bpy.types.Operator):
    """Shows a message of the live preview (internal: called from its handlers)"""
    bl_idname = "deformation_transfer.live_report"
    bl_label = "Live Preview Report"
    bl_options = {'INTERNAL'}

    level: EnumProperty(items=[('INFO', "Info", ""), ('WARNING', "Warning", ""), ('ERROR', "Error", "")],
                        default='INFO')
    message: StringProperty(default="")

    @classmethod
    def poll(cls, context):
        return True  # a message can always be shown

    def execute(self, context):
        self.report({self.level}, self.message)
        return {'FINISHED'}


classes = (DT_OT_live, DT_OT_live_report)
