"""Properties of the named shape-key transfer (``scene.deformation_transfer.shape_keys``)."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, CollectionProperty, IntProperty, StringProperty


class DT_KeyChoice(bpy.types.PropertyGroup):
    """One source shape key in the list (``name`` is the key's name)."""
    use: BoolProperty(name="Transfer", default=True, description="Transfer this shape key")


class DT_ShapeKeyOptions(bpy.types.PropertyGroup):
    choices: CollectionProperty(type=DT_KeyChoice)
    active_key: IntProperty(name="Active key", default=0)
    key_filter: StringProperty(
        name="Filter", default="",
        description="Only keys whose names match: comma-separated patterns (* ? wildcards; without "
                    "wildcards, names containing the text); empty = all")
    overwrite_user_keys: BoolProperty(
        name="Overwrite user keys", default=False,
        description="Replace target shape keys of a chosen name that you made yourself (otherwise "
                    "they are left alone and listed in the report)")


classes = (DT_KeyChoice, DT_ShapeKeyOptions)

SOURCE_KINDS = [('ANIMATION', "Animation", "Transfer the source's animation over a frame range "
                 "(one shape key per frame, or a point cache)"),
                ('SHAPE_KEYS', "Shape keys", "Transfer the source's named shape keys (blendshapes) "
                 "with their names, slider ranges and drivers; reference: the source's Basis")]
