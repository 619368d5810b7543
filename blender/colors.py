""""Color correspondence" (as in the thesis's figures) and the fitted-mesh preview object.

Colours: each source vertex by its position normalised to the source bounding box (RGB = xyz
from the box's minimum corner), each source triangle by the mean of its vertices, each target
triangle by the colour of a source triangle it is paired with (grey when unpaired).  Written as
a face-corner FLOAT_COLOR attribute ``DT Correspondence`` (every corner of a polygon gets the
mean colour of the polygon's loop triangles).
"""
from __future__ import annotations

import numpy as np

# The colour maths lives in the core (no bpy); re-exported here for the operators.
from ..correspondence.colors import (UNPAIRED, polygon_colors, source_triangle_colors,  # noqa: F401
                                     target_triangle_colors)

ATTRIBUTE = "DT Correspondence"
PREVIEW_NAME = "DT Fitted Preview"
PREVIEW_TAG = "deformation_transfer_preview"  # ID property on the preview object
PREVIEW_KEY = "deformation_transfer_preview_name"  # ID property on the scene: the preview's name


def write_corner_colors(obj, poly_rgb):
    """Write per-polygon colours as the ``DT Correspondence`` corner colour attribute."""
    mesh = obj.data
    n_loops = len(mesh.loops)
    totals = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    starts = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_start", starts)
    order = np.argsort(starts, kind="stable")  # polygon loop ranges partition the loops
    loop_poly = np.repeat(order, totals[order])
    rgba = np.ones((n_loops, 4), dtype=np.float32)
    rgba[:, :3] = poly_rgb[loop_poly]
    attr = mesh.color_attributes.get(ATTRIBUTE)
    if attr is not None and (attr.domain != 'CORNER' or attr.data_type != 'FLOAT_COLOR'):
        mesh.color_attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.color_attributes.new(ATTRIBUTE, 'FLOAT_COLOR', 'CORNER')
    attr.data.foreach_set("color", rgba.ravel())
    mesh.color_attributes.active_color = attr
    mesh.update()
    return attr


def remove_colors(obj) -> bool:
    attr = obj.data.color_attributes.get(ATTRIBUTE)
    if attr is None:
        return False
    obj.data.color_attributes.remove(attr)
    return True


def make_preview(context_collection, like_obj, world_vertices, name=PREVIEW_NAME, scene=None):
    """A new (or replaced) object showing ``world_vertices`` with the polygons of ``like_obj``;
    its name is recorded on ``scene`` for :func:`find_preview`."""
    import bpy
    remove_preview(scene)
    mesh = like_obj.data
    totals = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    corner = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corner)
    starts = np.concatenate([[0], np.cumsum(totals)[:-1]])
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(world_vertices))
    me.vertices.foreach_set("co", np.asarray(world_vertices, dtype=np.float32).ravel())
    me.loops.add(len(corner))
    me.loops.foreach_set("vertex_index", corner)
    me.polygons.add(len(totals))
    me.polygons.foreach_set("loop_start", starts.astype(np.int32))
    me.update()
    me.validate()
    ob = bpy.data.objects.new(name, me)
    ob[PREVIEW_TAG] = 1
    if scene is not None:
        scene[PREVIEW_KEY] = ob.name
    context_collection.objects.link(ob)
    ob.display_type = 'WIRE'
    ob.show_in_front = True
    return ob


def find_preview(scene=None):
    """The fitted-mesh preview object, or None. Cheap (panel redraws): a name look-up of the name
    recorded on ``scene`` when the preview was made, then of :data:`PREVIEW_NAME`."""
    import bpy
    names = [PREVIEW_NAME]
    if scene is not None:
        stored = scene.get(PREVIEW_KEY)
        if isinstance(stored, str) and stored != PREVIEW_NAME:
            names.insert(0, stored)
    for name in names:
        ob = bpy.data.objects.get(name)
        if ob is not None and ob.get(PREVIEW_TAG):
            return ob
    return None


def remove_preview(scene=None) -> bool:
    """Remove every preview object (a full scan: operators only, never per redraw)."""
    import bpy
    found = [ob for ob in bpy.data.objects if ob.get(PREVIEW_TAG)]
    if scene is not None and PREVIEW_KEY in scene.keys():
        del scene[PREVIEW_KEY]
    for ob in found:
        me = ob.data
        bpy.data.objects.remove(ob)
        if me is not None and me.users == 0:
            bpy.data.meshes.remove(me)
    return bool(found)


# ------------------------------------------------------------------ the gap map (issue 12)
GAP_ATTRIBUTE = "DT Fit Gaps"
GAP_TAG = "deformation_transfer_gap_map"  # ID property on the mesh: the add-on made its gap map


def write_gap_colors(obj, gap, tri_paired) -> bool:
    """Write the ``DT Fit Gaps`` corner colour attribute: each corner coloured by its vertex's gap
    (``correspondence.quality.gap_colors``), every corner of a polygon with an unpaired loop
    triangle in ``UNPAIRED_COLOR``. gap (n,) fractions of the size; tri_paired (m,) bool per loop
    triangle. Returns False (and changes nothing) when an attribute of that name exists that the
    add-on did not make."""
    from ..correspondence.quality import UNPAIRED_COLOR, gap_colors
    from .geometry import mesh_triangles
    mesh = obj.data
    attr = mesh.color_attributes.get(GAP_ATTRIBUTE)
    if attr is not None and not mesh.get(GAP_TAG):
        return False
    _, tri_to_poly = mesh_triangles(mesh)
    n_polys = len(mesh.polygons)
    poly_unpaired = np.zeros(n_polys, dtype=bool)
    poly_unpaired[tri_to_poly[~np.asarray(tri_paired, dtype=bool)]] = True
    corner = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corner)
    totals = np.empty(n_polys, dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", totals)
    starts = np.empty(n_polys, dtype=np.int32)
    mesh.polygons.foreach_get("loop_start", starts)
    order = np.argsort(starts, kind="stable")
    loop_poly = np.repeat(order, totals[order])
    rgba = np.ones((len(corner), 4), dtype=np.float32)
    rgba[:, :3] = gap_colors(gap)[corner]
    rgba[poly_unpaired[loop_poly], :3] = UNPAIRED_COLOR
    if attr is not None and (attr.domain != 'CORNER' or attr.data_type != 'FLOAT_COLOR'):
        mesh.color_attributes.remove(attr)
        attr = None
    if attr is None:
        attr = mesh.color_attributes.new(GAP_ATTRIBUTE, 'FLOAT_COLOR', 'CORNER')
        mesh[GAP_TAG] = 1
    attr.data.foreach_set("color", rgba.ravel())
    mesh.update()
    return True


def remove_gap_colors(obj) -> bool:
    """Remove the gap map the add-on made (never an attribute of that name it did not make)."""
    mesh = obj.data
    attr = mesh.color_attributes.get(GAP_ATTRIBUTE)
    if attr is None or not mesh.get(GAP_TAG):
        return False
    mesh.color_attributes.remove(attr)
    del mesh[GAP_TAG]
    return True
