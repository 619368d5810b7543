"""Registration of the Blender side (called by the package's register()/unregister(), which also
registers the headless command of frontends/headless/)."""
import sys

import bpy

from . import live, overlay, properties
from .. import operators, panels

_classes = operators.classes + panels.classes


def register():
    properties.register()  # every PropertyGroup and scene property of the add-on
    for cls in _classes:
        bpy.utils.register_class(cls)
    overlay.register()  # no-op in background mode
    live.register()  # live preview handlers (blender/live.py)


def unregister():
    live.unregister()
    overlay.unregister()
    for cls in reversed(_classes):
        if cls.is_registered:
            bpy.utils.unregister_class(cls)
    properties.unregister()
    # the transfer's right-hand-side thread ends with the add-on (if a transfer ever made it)
    transfer = sys.modules.get(__name__.rsplit(".", 2)[0] + ".solver.transfer")
    if transfer is not None:
        transfer.release_worker_threads()


def ensure_registered() -> bool:
    """Register the Blender side (scene properties, operators, panels) if it is not, e.g. for a
    headless command or the demo run from the ``bpy`` module; True if done here (then call
    :func:`unregister` when done)."""
    if hasattr(bpy.types.Scene, "deformation_transfer"):
        return False
    register()
    return True
