"""Viewport overlay: numbered marker points on source and target and a line per pair.

A ``gpu`` draw handler on the 3D View, added only in the UI (never in background mode) and
always removed by :func:`unregister`.
"""
from __future__ import annotations

import bpy

_handles = []

COLOR_SOURCE = (1.0, 0.45, 0.1, 1.0)
COLOR_TARGET = (0.15, 0.6, 1.0, 1.0)
COLOR_LINE = (0.8, 0.8, 0.8, 0.6)
COLOR_ACTIVE = (1.0, 1.0, 0.2, 1.0)


def _world_co(obj, depsgraph, index):
    """World position of vertex ``index`` of the evaluated ``obj`` (None if it does not exist)."""
    try:
        if obj.mode == 'EDIT':
            me, M = obj.data, obj.matrix_world
        else:
            ob = obj.evaluated_get(depsgraph) if depsgraph is not None else obj
            me, M = ob.data, ob.matrix_world
        if not 0 <= index < len(me.vertices):
            return None
        return M @ me.vertices[index].co
    except (ReferenceError, AttributeError):
        return None


def _drawn_depsgraph(context):
    """The view layer's depsgraph as it was last evaluated: draw callbacks must not force a
    re-evaluation (``evaluated_depsgraph_get`` would)."""
    view_layer = context.view_layer
    return view_layer.depsgraph if view_layer is not None else None


def marker_world_points(context, settings, indices):
    """``(source_point, target_point)`` of the first marker in ``indices``, or None."""
    src, tgt = settings.source, settings.target
    if src is None or tgt is None or src.type != 'MESH' or tgt.type != 'MESH':
        return None
    dg = _drawn_depsgraph(context)
    for i in indices:
        m = settings.markers[i]
        a, b = _world_co(src, dg, m.source_vertex), _world_co(tgt, dg, m.target_vertex)
        if a is not None and b is not None:
            return a, b
    return None


def _collect(context):
    scene = context.scene
    s = scene.deformation_transfer if scene is not None else None
    if s is None or not s.show_overlay or len(s.markers) == 0:
        return None
    src, tgt = s.source, s.target
    if src is None or tgt is None or src.type != 'MESH' or tgt.type != 'MESH':
        return None
    dg = _drawn_depsgraph(context)
    out = []
    for i, m in enumerate(s.markers):
        a, b = _world_co(src, dg, m.source_vertex), _world_co(tgt, dg, m.target_vertex)
        out.append((i, a, b, i == s.active_marker))
    return out


def _draw_view():
    import gpu
    from gpu_extras.batch import batch_for_shader
    data = _collect(bpy.context)
    if not data:
        return
    shader = gpu.shader.from_builtin('UNIFORM_COLOR')
    gpu.state.blend_set('ALPHA')
    gpu.state.depth_test_set('NONE')
    groups = {}
    for i, a, b, active in data:
        if a is not None:
            groups.setdefault(('P', COLOR_ACTIVE if active else COLOR_SOURCE), []).append(a[:])
        if b is not None:
            groups.setdefault(('P', COLOR_ACTIVE if active else COLOR_TARGET), []).append(b[:])
        if a is not None and b is not None:
            groups.setdefault(('L', COLOR_ACTIVE if active else COLOR_LINE), []).extend([a[:], b[:]])
    for (kind, color), pts in groups.items():
        if kind == 'P':
            gpu.state.point_size_set(10.0 if color == COLOR_ACTIVE else 7.0)
            batch = batch_for_shader(shader, 'POINTS', {"pos": pts})
        else:
            gpu.state.line_width_set(2.0 if color == COLOR_ACTIVE else 1.0)
            batch = batch_for_shader(shader, 'LINES', {"pos": pts})
        shader.uniform_float("color", color)
        batch.draw(shader)
    gpu.state.point_size_set(1.0)
    gpu.state.line_width_set(1.0)
    gpu.state.blend_set('NONE')


def _draw_pixel():
    import blf
    from bpy_extras.view3d_utils import location_3d_to_region_2d
    context = bpy.context
    data = _collect(context)
    if not data or context.region_data is None:
        return
    font = 0
    blf.size(font, 13)
    for i, a, b, active in data:
        for p, col in ((a, COLOR_SOURCE), (b, COLOR_TARGET)):
            if p is None:
                continue
            xy = location_3d_to_region_2d(context.region, context.region_data, p)
            if xy is None:
                continue
            c = COLOR_ACTIVE if active else col
            blf.color(font, *c)
            blf.position(font, xy[0] + 6, xy[1] + 6, 0)
            blf.draw(font, str(i + 1))


def register():
    if bpy.app.background or _handles:
        return
    _handles.append(bpy.types.SpaceView3D.draw_handler_add(_draw_view, (), 'WINDOW', 'POST_VIEW'))
    _handles.append(bpy.types.SpaceView3D.draw_handler_add(_draw_pixel, (), 'WINDOW', 'POST_PIXEL'))


def unregister():
    while _handles:
        bpy.types.SpaceView3D.draw_handler_remove(_handles.pop(), 'WINDOW')


def is_registered() -> bool:
    return bool(_handles)
