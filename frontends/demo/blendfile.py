"""Writing ``demo.blend`` through bpy (the Blender module or a running Blender).

The current file is emptied (its objects, meshes, armatures, actions... are removed; the
preferences and registered add-ons are untouched), the demo scene is built, saved as a copy
(the session's own file path does not change) and the add-on is unregistered again if it was
registered here.
"""
from __future__ import annotations


import numpy as np

OBJ_SOURCE = "Horse"
OBJ_TARGET = "Camel"
OBJ_EDITED = "Camel Edited"
OBJ_SCULPT = "Camel Sculpt"
EDITED_OFFSET = (0.0, -3.2, 0.0)   # the edited camel stands beside the transferred one


def _empty_file(bpy):
    groups = ("objects", "meshes", "armatures", "actions", "materials", "cameras", "lights",
              "curves", "images", "textures", "node_groups", "collections", "shape_keys")
    ids = []
    for g in groups:
        coll = getattr(bpy.data, g, None)
        if coll is not None:
            ids.extend(i for i in coll if getattr(i, "library", None) is None)
    if ids:
        bpy.data.batch_remove(ids)
    scene = bpy.context.scene
    for k in list(scene.keys()):
        try:
            del scene[k]
        except Exception:
            pass
    return scene


def _material(bpy, name, rgb):
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = (*rgb, 1.0)
    return mat


def _smooth(mesh, mat):
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    mesh.materials.append(mat)
    mesh.update()


def ensure_registered():
    """Register the add-on (scene properties) if it is not; returns True if done here."""
    import bpy
    if hasattr(bpy.types.Scene, "deformation_transfer"):
        return False
    from ... import register
    register()
    return True


def write_blend(path, data, corr, transferred, edited, edit_index, sculpt):
    """Build the demo scene and save it to ``path``.

    data: :class:`~.pipeline.DemoData`; corr: the fitted Correspondence; transferred, edited
    ``(k, nt, 3)`` world; sculpt ``(nt, 3)`` world (the edited frame as sculpted).
    """
    import bpy

    from ...blender import build, geometry, pipeline, shapekeys
    from .pipeline import TARGET_LOCATION, TARGET_SCALE, world_to_target

    registered_here = ensure_registered()
    try:
        scene = _empty_file(bpy)
        k = len(transferred)
        scene.frame_start, scene.frame_end = 1, k
        scene.render.fps = 24
        frames = list(range(1, k + 1))

        src = build.mesh_object(OBJ_SOURCE, data.source.vertices, data.source.triangles,
                                collection=scene.collection)
        _smooth(src.data, _material(bpy, "Horse", (0.78, 0.66, 0.52)))
        arm, _ = build.rig_creature(src, data.source, data.animation, frame_start=1,
                                    weights='CREATURE')

        tgt = build.mesh_object(OBJ_TARGET, data.target.vertices, data.target.triangles,
                                collection=scene.collection, location=TARGET_LOCATION,
                                scale=(TARGET_SCALE,) * 3)
        _smooth(tgt.data, _material(bpy, "Camel", (0.62, 0.70, 0.80)))
        ed_loc = tuple(np.add(TARGET_LOCATION, EDITED_OFFSET))
        ed = build.mesh_object(OBJ_EDITED, data.target.vertices, data.target.triangles,
                               collection=scene.collection, location=ed_loc,
                               scale=(TARGET_SCALE,) * 3)
        _smooth(ed.data, _material(bpy, "Camel Edited", (0.85, 0.62, 0.55)))
        sc = build.mesh_object(f"{OBJ_SCULPT} (frame {edit_index + 1})", world_to_target(sculpt),
                               data.target.triangles, collection=scene.collection,
                               location=TARGET_LOCATION, scale=(TARGET_SCALE,) * 3)
        bpy.context.view_layer.update()
        for ob in (src, tgt, ed, sc):   # explicit: hidden objects are never evaluated
            ob.matrix_world = ob.matrix_basis.copy() if ob.parent is None else ob.matrix_world
        sc.hide_render = True
        sc.hide_set(True)

        shapekeys.write_shape_keys(tgt, world_to_target(transferred), frames)
        shapekeys.write_shape_keys(ed, world_to_target(edited), frames)

        # markers, settings and the correspondence, as the add-on's Fit stores them
        st = scene.deformation_transfer
        st.source, st.target = src, tgt
        st.source_reference = 'REST'
        st.use_scene_range = True
        st.markers.clear()
        for a, b in np.asarray(data.markers, dtype=np.int64):
            m = st.markers.add()
            m.source_vertex, m.target_vertex = int(a), int(b)
        Vs, Fs = geometry.read_rest(src)
        Vt, Ft = geometry.read_rest(tgt)
        corr.check(Vs, Fs, Vt, Ft)   # the stored correspondence matches the objects
        pipeline.store_correspondence(scene, st, src, tgt, corr, Vs, data.markers)
        st.fit_stats = pipeline.format_stats(getattr(corr, "stats", {}))

        cam_data = bpy.data.cameras.new("Camera")
        cam_data.type = 'ORTHO'
        cam_data.ortho_scale = 12.0
        cam = bpy.data.objects.new("Camera", cam_data)
        scene.collection.objects.link(cam)
        cam.location = (1.0, -18.0, 2.5)
        cam.rotation_euler = (np.radians(84.0), 0.0, 0.0)
        scene.camera = cam
        sun_data = bpy.data.lights.new("Sun", 'SUN')
        sun = bpy.data.objects.new("Sun", sun_data)
        scene.collection.objects.link(sun)
        sun.rotation_euler = (np.radians(40.0), 0.0, np.radians(-30.0))

        scene.frame_set(1)
        bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True, check_existing=False)
    finally:
        if registered_here:
            from ... import unregister
            unregister()
    return str(path)
