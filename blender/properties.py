"""Every PropertyGroup of the add-on and the scene properties that hold them, saved in the .blend:

- ``scene.deformation_transfer`` (:class:`DT_Settings`): the active transfer setup;
- ``scene.deformation_editing`` (:class:`DT_EditSettings`): animation editing (issue 5);
- ``scene.deformation_transfer_setups`` (:class:`DT_Setup` items), its index and the loaded
  setup (``blender/setups.py`` holds the logic).

Properties two groups share (the reference pose, the frame range, the output) are written once
(:func:`_reference_property`, :class:`_FrameRange`, :class:`_Output`); their names inside each
group are the ones files were saved with, so older .blend files open with their values.
"""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..correspondence import FitSettings
from . import frames, pointcache

_D = FitSettings()  # the panel's defaults are the core's
EDIT_MODES = [('POSED', "Posed", "The edit is made in the posed frame: that frame is reproduced exactly"),
              ('REFERENCE', "Reference", "The thesis as written: the edit acts in the reference pose's space")]
SOURCE_KINDS = [('ANIMATION', "Animation", "Transfer the source's animation over a frame range "
                 "(one shape key per frame, or a point cache)"),
                ('SHAPE_KEYS', "Shape keys", "Transfer the source's named shape keys (blendshapes) "
                 "with their names, slider ranges and drivers; reference: the source's Basis")]


def _mesh_poll(self, obj):
    return obj.type == 'MESH'


def _redraw(self, context):
    """Redraw the 3D views (the marker overlay); no window manager in background mode."""
    wm = context.window_manager
    for window in (wm.windows if wm is not None else ()):
        for area in window.screen.areas:
            if area.type == 'VIEW_3D':
                area.tag_redraw()


def _reference_property(what):
    """The reference-pose choice of ``what`` ("source mesh", "mesh")."""
    return EnumProperty(
        name="Reference", default='REST',
        items=[('REST', "Undeformed mesh", f"The {what} without modifiers, armature or shape keys"),
               ('FRAME', "Frame", f"The evaluated {what.split()[0]} at a chosen frame")])


def _reference_frame_property():
    return IntProperty(name="Reference frame", default=1)


class _FrameRange:
    """The frame range of a job: the scene's, or its own ``frame_start``..``frame_end``."""
    use_scene_range: BoolProperty(name="Scene frame range", default=True)
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)

    def frame_numbers(self, scene):
        """The frames of the job (a list of ints); raises BlenderInputError on an empty range."""
        own = (None, None) if self.use_scene_range else (self.frame_start, self.frame_end)
        return frames.frame_numbers((scene.frame_start, scene.frame_end), *own)


class _Output:
    """Where a job writes its frames: shape keys on the object, or a PC2 point cache."""
    output: EnumProperty(name="Output", default='SHAPE_KEYS',
                         items=[('SHAPE_KEYS', "Shape keys", "One shape key per frame"),
                                ('POINT_CACHE', "Point cache", "A PC2 file and a Mesh Cache modifier")])
    cache_path: StringProperty(name="Cache file", subtype='FILE_PATH', default="",
                               description="PC2 file; empty = next to the .blend",
                               **pointcache.path_property_options())


# ---------------------------------------------------------------- named shape keys (issue 13)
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


# ---------------------------------------------------------------- transfer
class DT_Marker(bpy.types.PropertyGroup):
    source_vertex: IntProperty(name="Source vertex", min=0, description="0-based source vertex index")
    target_vertex: IntProperty(name="Target vertex", min=0, description="0-based target vertex index")


class DT_Settings(_FrameRange, _Output, bpy.types.PropertyGroup):
    source: PointerProperty(name="Source", type=bpy.types.Object, poll=_mesh_poll,
                            description="Animated mesh whose deformation is transferred")
    source_reference: _reference_property("source mesh")
    source_reference_frame: _reference_frame_property()
    target: PointerProperty(name="Target", type=bpy.types.Object, poll=_mesh_poll,
                            description="Mesh that receives the animation (reference: its undeformed "
                                        "mesh, or its Basis shape key)")
    markers: CollectionProperty(type=DT_Marker)
    active_marker: IntProperty(name="Active marker", default=0, update=_redraw)
    show_overlay: BoolProperty(name="Show markers", default=True, update=_redraw)

    w_smooth: FloatProperty(name="Smoothness", default=float(_D.w_smooth), min=0.0,
                            description="w_S: keeps neighbouring triangles' deformations alike")
    w_identity: FloatProperty(name="Identity", default=float(_D.w_identity), min=0.0, precision=4,
                              description="w_I: keeps triangles close to undeformed")
    w_closest: StringProperty(name="Closest schedule",
                              default=", ".join(f"{float(w):g}" for w in _D.w_closest),
                              description="w_C per solve, comma separated (closest points "
                                          "recomputed before each)")
    pair_threshold: FloatProperty(name="Pair threshold", default=float(_D.pair_threshold), min=0.0,
                                  precision=4, description="Max centroid distance for a triangle "
                                  "pair, relative to the source bounding-box diagonal")
    fitted: EnumProperty(name="Deform", default='AUTO',
                         items=[('AUTO', "Auto", "Deform the mesh with fewer triangles"),
                                ('SOURCE', "Source", "Deform the source onto the target"),
                                ('TARGET', "Target", "Deform the target onto the source")])
    fit_stats: StringProperty(name="Last fit", default="")
    # issue 12: orientation, settling, the gap map and mirrored markers
    auto_orient: BoolProperty(
        name="Automatic orientation", default=True,
        description="Turn and scale the source's motion into the target's frame using the markers "
                    "(needs at least 3 pairs not on one line); off: the two already face the same way")
    fit_settle: BoolProperty(
        name="Settle", default=True,
        description="After the schedule, repeat its last weight until the closest points stop moving "
                    "(off: exactly the thesis's schedule)")
    fit_regions: StringProperty(name="Worst regions", default="",
                                description="Where the last fit is weakest ('; '-separated)")
    mirror_axis: EnumProperty(name="Mirror axis", default='X',
                              items=[('X', "X", "Symmetry plane x = 0 (object space)"),
                                     ('Y', "Y", "Symmetry plane y = 0 (object space)"),
                                     ('Z', "Z", "Symmetry plane z = 0 (object space)")])
    mirror_tolerance: FloatProperty(
        name="Mirror tolerance", default=0.01, min=1e-6, max=0.5, precision=4,
        description="Largest distance of a mirror vertex from the mirrored position, relative to "
                    "the mesh's bounding-box diagonal")

    transfer_timings: StringProperty(name="Last transfer", default="")

    # named shape-key transfer (issue 13; blender/shapekey_transfer.py)
    source_kind: EnumProperty(name="Source kind", default='ANIMATION', items=SOURCE_KINDS)
    shape_keys: PointerProperty(type=DT_ShapeKeyOptions)



# ---------------------------------------------------------------- animation editing (issue 5)
class DT_EditedFrame(bpy.types.PropertyGroup):
    frame: IntProperty(name="Frame", default=1, description="Frame of the animation that was edited")
    edited: PointerProperty(name="Edited", type=bpy.types.Object, poll=_mesh_poll,
                            description="Edited copy of that frame (same vertices, same order)")


class DT_EditSettings(_FrameRange, _Output, bpy.types.PropertyGroup):
    obj: PointerProperty(name="Animated", type=bpy.types.Object, poll=_mesh_poll,
                         description="Animated mesh whose frames are rebuilt with the edits")
    reference: _reference_property("mesh")
    reference_frame: _reference_frame_property()
    edits: CollectionProperty(type=DT_EditedFrame)
    active_edit: IntProperty(name="Active edit", default=0)
    mode: EnumProperty(name="Edit space", default='POSED', items=EDIT_MODES)
    result: PointerProperty(name="Result", type=bpy.types.Object,
                            description="Object holding the last propagated animation")
    timings: StringProperty(name="Last propagation", default="")
    # transfer with an edit (thesis 4.4.4), used by the Transfer panel
    transfer_use_edit: BoolProperty(name="Include an edit", default=False,
                                    description="Carry an edit of one source frame onto the target")
    transfer_edit_frame: IntProperty(name="Source frame", default=1,
                                     description="Source frame that was edited")
    transfer_edit_object: PointerProperty(name="Edited source", type=bpy.types.Object, poll=_mesh_poll,
                                          description="Edited copy of that source frame")
    transfer_edit_mode: EnumProperty(name="Edit space", default='POSED', items=EDIT_MODES)


# ---------------------------------------------------------------- several setups per .blend
class DT_Setup(bpy.types.PropertyGroup):
    """One source -> target setup (``name``; its state; its correspondence as an ID property)."""
    state: PointerProperty(type=DT_Settings)


def _on_setup_index(scene, context):
    from . import setups
    setups.on_index(scene, context)


classes = (DT_KeyChoice, DT_ShapeKeyOptions, DT_Marker, DT_Settings, DT_EditedFrame, DT_EditSettings,
           DT_Setup)


def scene_properties():
    """``(name, property)`` of every scene property the add-on registers."""
    from .setups import INDEX, LOADED, SETUPS
    return (("deformation_transfer", PointerProperty(type=DT_Settings)),
            ("deformation_editing", PointerProperty(type=DT_EditSettings)),
            (SETUPS, CollectionProperty(type=DT_Setup)),
            (INDEX, IntProperty(name="Active setup", default=0, min=0, update=_on_setup_index)),
            (LOADED, IntProperty(name="Setup in the panels", default=0, options={'HIDDEN'})))


@bpy.app.handlers.persistent
def _on_depsgraph_update(scene, depsgraph=None):
    """A mesh datablock was updated (edit, sculpt, a script): the panel's cached shape checks of
    the correspondence are invalidated (``pipeline.note_geometry_update``)."""
    from . import pipeline
    if depsgraph is None:
        pipeline.note_geometry_update()
        return
    for update in depsgraph.updates:
        if isinstance(update.id, bpy.types.Mesh):
            pipeline.note_geometry_update()
            return


@bpy.app.handlers.persistent
def _on_reload(*_args):
    from . import pipeline
    pipeline.note_geometry_update()


def _handlers():
    return (("depsgraph_update_post", _on_depsgraph_update), ("undo_post", _on_reload),
            ("redo_post", _on_reload), ("load_post", _on_reload))


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    for name, prop in scene_properties():
        setattr(bpy.types.Scene, name, prop)
    for name, fn in _handlers():
        if fn not in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).append(fn)


def unregister():
    from . import shapekey_transfer
    shapekey_transfer.clear_solver_cache()
    for name, fn in _handlers():
        if fn in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).remove(fn)
    for name, _prop in reversed(scene_properties()):
        if hasattr(bpy.types.Scene, name):  # (a failed register() leaves some unset)
            delattr(bpy.types.Scene, name)
    for cls in reversed(classes):
        if cls.is_registered:
            bpy.utils.unregister_class(cls)
