"""Scenes the Blender-layer benchmarks share (bpy module; imported by bench/bench_*.py, which run
with bench/ on sys.path): the add-on registered in an empty scene, a procedural horse (source)
and camel (target) placed apart, their marker pairs, and a walk cycle on the source."""


def creature_pair(src_tris, tgt_tris, names=("Horse", "Camel")):
    """Register the add-on, empty the scene and build the two creature objects.

    Returns ``(cs, ct, src, tgt)``: the procedural creatures and their objects (the target in
    triangles, turned, scaled by 2 and away from the source).
    """
    import bpy

    import deformation_transfer as ext
    from deformation_transfer.blender import build
    from deformation_transfer.tooling import procedural as P

    ext.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    cs = P.make_creature("horse", target_triangles=src_tris)
    ct = P.make_creature("camel", target_triangles=tgt_tris, seed=1, triangulation="random")
    src = build.creature_object(cs, names[0], location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, names[1], polygons="triangles", location=(-3, 0, 1),
                                rotation=(0.1, 0, -0.8), scale=(2, 2, 2))
    return cs, ct, src, tgt


def walking(cs, src, frames, weights="CREATURE"):
    """Rig ``src`` with a walk cycle of ``frames`` frames (scene range 1..frames); returns the weights used."""
    import bpy

    from deformation_transfer.blender import build
    from deformation_transfer.tooling import procedural as P

    anim = P.walk_cycle(cs, n_frames=frames)
    bpy.context.view_layer.update()
    _, used = build.rig_creature(src, cs, anim, frame_start=1, weights=weights)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    return used


def set_pair(scene, cs, ct, src, tgt):
    """The scene's source and target, and the creatures' marker pairs as its markers."""
    from deformation_transfer.tooling import procedural as P

    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in P.marker_pairs(cs, ct):
        m = s.markers.add()
        m.source_vertex, m.target_vertex = int(a), int(b)
    return s
