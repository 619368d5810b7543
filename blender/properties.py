"""Scene-level settings of the add-on (``scene.deformation_transfer``), saved in the .blend."""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from . import pointcache, shapekey_props


def _fit_defaults():
    """Defaults of the correspondence fit, taken from the core's FitSettings when it exists."""
    d = {"w_smooth": 1.0, "w_identity": 0.001, "w_closest": (0.0, 1.0, 50.0, 500.0, 5000.0),
         "pair_threshold": 0.05}
    try:
        import dataclasses

        from ..correspondence import FitSettings
        fs = FitSettings()
        for name in d:
            if hasattr(fs, name):
                d[name] = getattr(fs, name)
        del dataclasses
    except Exception:
        pass
    return d


_D = _fit_defaults()


def _mesh_poll(self, obj):
    return obj.type == 'MESH'


def _redraw(self, context):
    for window in getattr(context.window_manager, "windows", []):
        for area in window.screen.areas:
            if area.type == 'VIEW_3D':
                area.tag_redraw()


class DT_Marker(bpy.types.PropertyGroup):
    source_vertex: IntProperty(name="Source vertex", min=0, description="0-based source vertex index")
    target_vertex: IntProperty(name="Target vertex", min=0, description="0-based target vertex index")


class DT_Settings(bpy.types.PropertyGroup):
    source: PointerProperty(name="Source", type=bpy.types.Object, poll=_mesh_poll,
                            description="Animated mesh whose deformation is transferred")
    source_reference: EnumProperty(
        name="Reference", default='REST',
        items=[('REST', "Undeformed mesh", "The source mesh without modifiers, armature or shape keys"),
               ('FRAME', "Frame", "The evaluated source at a chosen frame")])
    source_reference_frame: IntProperty(name="Reference frame", default=1)
    target: PointerProperty(name="Target", type=bpy.types.Object, poll=_mesh_poll,
                            description="Mesh that receives the animation (reference: its undeformed "
                                        "mesh, or its Basis shape key)")
    use_scene_range: BoolProperty(name="Scene frame range", default=True)
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)

    markers: CollectionProperty(type=DT_Marker)
    active_marker: IntProperty(name="Active marker", default=0, update=_redraw)
    show_overlay: BoolProperty(name="Show markers", default=True, update=_redraw)

    w_smooth: FloatProperty(name="Smoothness", default=float(_D["w_smooth"]), min=0.0,
                            description="w_S: keeps neighbouring triangles' deformations alike")
    w_identity: FloatProperty(name="Identity", default=float(_D["w_identity"]), min=0.0, precision=4,
                              description="w_I: keeps triangles close to undeformed")
    w_closest: StringProperty(name="Closest schedule",
                              default=", ".join(f"{float(w):g}" for w in _D["w_closest"]),
                              description="w_C per solve, comma separated (closest points "
                                          "recomputed before each)")
    pair_threshold: FloatProperty(name="Pair threshold", default=float(_D["pair_threshold"]), min=0.0,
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

    output: EnumProperty(name="Output", default='SHAPE_KEYS',
                         items=[('SHAPE_KEYS', "Shape keys", "One shape key per frame"),
                                ('POINT_CACHE', "Point cache", "A PC2 file and a Mesh Cache modifier")])
    cache_path: StringProperty(name="Cache file", subtype='FILE_PATH', default="",
                               description="PC2 file; empty = next to the .blend",
                               **pointcache.path_property_options())
    transfer_timings: StringProperty(name="Last transfer", default="")

    # named shape-key transfer (issue 13; blender/shapekey_transfer.py)
    source_kind: EnumProperty(name="Source kind", default='ANIMATION', items=shapekey_props.SOURCE_KINDS)
    shape_keys: PointerProperty(type=shapekey_props.DT_ShapeKeyOptions)

    def frame_range(self, scene):
        if self.use_scene_range:
            return scene.frame_start, scene.frame_end
        return self.frame_start, self.frame_end


classes = shapekey_props.classes + (DT_Marker, DT_Settings)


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
    bpy.types.Scene.deformation_transfer = PointerProperty(type=DT_Settings)
    for name, fn in _handlers():
        if fn not in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).append(fn)
    from . import setups
    setups.register()  # scene.deformation_transfer_setups (several setups per .blend)


def unregister():
    from . import setups
    setups.unregister()
    for name, fn in _handlers():
        if fn in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).remove(fn)
    if hasattr(bpy.types.Scene, "deformation_transfer"):
        del bpy.types.Scene.deformation_transfer
    for cls in reversed(classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
