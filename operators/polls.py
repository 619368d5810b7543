"""Cheap ``poll()`` checks shared by the operators (no mesh reads, no decoding of stored data).

Each ``check(cls, context)`` returns a bool and, when False for a reason the user can fix, sets
the poll message. The settings exist whenever the add-on is registered; only the scene can be
missing (no scene in the context).
"""
from __future__ import annotations

from ..blender import storage


def transfer_settings(context):
    """The scene's Deformation Transfer settings (``scene.deformation_transfer``), or None without a scene."""
    return context.scene.deformation_transfer if context.scene is not None else None


def editing_settings(context):
    """The scene's animation-editing settings (``scene.deformation_editing``), or None without a scene."""
    return context.scene.deformation_editing if context.scene is not None else None


def has_scene(cls, context):
    """There is a scene (and so the add-on's settings)."""
    return context.scene is not None


def source_and_target(cls, context):
    """The settings exist and a source and a target are chosen."""
    s = transfer_settings(context)
    if s is None:
        return False
    if s.source is None or s.target is None:
        cls.poll_message_set("Choose a source and a target object first")
        return False
    return True


def source_mesh(cls, context):
    """A source mesh is chosen."""
    s = transfer_settings(context)
    if s is None or s.source is None or s.source.type != 'MESH':
        cls.poll_message_set("Choose a source mesh first")
        return False
    return True


def _listed(cls, items, message):
    """``items`` (a collection, None without a scene) is not empty; else ``message``."""
    if items is None:
        return False
    if len(items) == 0:
        cls.poll_message_set(message)
        return False
    return True


def markers(cls, context):
    """There is at least one marker pair."""
    s = transfer_settings(context)
    return _listed(cls, s.markers if s is not None else None, "No marker pairs")


def stored_correspondence(cls, context):
    """Source and target are chosen and a correspondence is stored."""
    if not source_and_target(cls, context):
        return False
    if not storage.has_correspondence(context.scene):
        cls.poll_message_set("No correspondence yet: set markers and run Fit first")
        return False
    return True


def any_correspondence(cls, context):
    """A correspondence is stored (whatever the objects)."""
    if context.scene is None:
        return False
    if not storage.has_correspondence(context.scene):
        cls.poll_message_set("No correspondence is stored")
        return False
    return True


def edited_frames(cls, context):
    """The animation-editing settings list at least one edited frame."""
    e = editing_settings(context)
    return _listed(cls, e.edits if e is not None else None, "No edited frames")
