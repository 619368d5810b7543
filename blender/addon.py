"""Registration of the Blender side (called by the package's register()/unregister())."""
import bpy

from . import editing as editing_properties, live, overlay, properties
from .. import operators, panels
from ..frontends.headless import commands as headless_commands

_classes = operators.classes + panels.classes


def register():
    properties.register()
    editing_properties.register()  # scene.deformation_editing (animation editing)
    for cls in _classes:
        bpy.utils.register_class(cls)
    overlay.register()  # no-op in background mode
    live.register()  # live preview handlers (blender/live.py)
    headless_commands.register()  # blender --command deformation_transfer ...


def unregister():
    headless_commands.unregister()
    live.unregister()
    overlay.unregister()
    for cls in reversed(_classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
    properties.unregister()
    editing_properties.unregister()
