"""Deformation Transfer: reuse mesh animation in Blender (Sumner & Popovic 2004).

The numerical core (solver/, correspondence/, editing/, fileio/) never imports bpy; Blender is only
touched from register() onwards (blender/addon.py).  Layout and dependency rule: docs/ARCHITECTURE.md.
"""


def register():
    from .blender import addon
    addon.register()


def unregister():
    from .blender import addon
    addon.unregister()
