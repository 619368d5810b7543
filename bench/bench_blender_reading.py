"""Benchmark of issue 10 case 15: reading the source frames when the *target* has a Subdivision
Surface and is animated (a previous transfer's shape keys). The job reads the source in a temporary
scene holding only the source, so the target is not evaluated on every frame; for comparison the
same frames are read with ``scene.frame_set`` in the user's scene (what the job did before).

    .venv/bin/python bench/bench_blender_reading.py [--frames 48] [--levels 2]
    BLENDER_USER_RESOURCES=$(mktemp -d) blender -b --factory-startup --python-exit-code 1 \\
        --python bench/bench_blender_reading.py -- EXTENSION.zip [--frames 48]    (a real Blender)

(The bpy module evaluates the subdivision lazily, so there both take about as long; the real
executable subdivides the evaluated target on every frame_set.)
"""
import argparse
import importlib
import os
import sys
import time


def main(argv):
    ap = argparse.ArgumentParser()
    ap.add_argument("zip", nargs="?", help="install this extension zip first (inside a real Blender)")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--levels", type=int, default=2)
    ap.add_argument("--src-tris", type=int, default=16800)
    ap.add_argument("--tgt-tris", type=int, default=44000)
    args = ap.parse_args(argv)

    import bpy
    if args.zip:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
        import blender_smoke
        pkg = blender_smoke.install_and_enable(os.path.abspath(args.zip)).__name__
    else:
        pkg = "deformation_transfer"
        importlib.import_module(pkg).register()
        bpy.ops.wm.read_factory_settings(use_empty=True)
    P = importlib.import_module(pkg + ".tooling.procedural")
    build = importlib.import_module(pkg + ".blender.build")
    geometry = importlib.import_module(pkg + ".blender.geometry")
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    cs = P.make_creature("horse", target_triangles=args.src_tris)
    ct = P.make_creature("camel", target_triangles=args.tgt_tris, seed=1, triangulation="random")
    src = build.creature_object(cs, "Horse", location=(1, 2, 0))
    tgt = build.creature_object(ct, "Camel", polygons="triangles", location=(-3, 0, 1))
    bpy.context.view_layer.update()
    build.rig_creature(src, cs, P.walk_cycle(cs, n_frames=args.frames), frame_start=1, weights="CREATURE")
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, args.frames
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in P.marker_pairs(cs, ct):
        bpy.ops.deformation_transfer.marker_add_pair(source_vertex=int(a), target_vertex=int(b))
    bpy.ops.deformation_transfer.fit()
    bpy.ops.deformation_transfer.transfer()  # the target is now animated
    tgt.modifiers.new("Subdivision", 'SUBSURF').levels = args.levels
    bpy.context.view_layer.update()
    best = {}
    for _ in range(2):
        bpy.ops.deformation_transfer.transfer()
        t = s.transfer_timings  # "48 frames: read 0.12 s, ..."
        read = float(t.split("read ")[1].split(" s")[0])
        best["job"] = min(best.get("job", 1e9), read)
        t0 = time.perf_counter()
        for f in range(1, args.frames + 1):  # the old way: the whole scene is evaluated per frame
            scene.frame_set(f)
            geometry.evaluated_vertices(src, bpy.context.evaluated_depsgraph_get())
        scene.frame_set(1)
        best["frame_set"] = min(best.get("frame_set", 1e9), time.perf_counter() - t0)
    print(f"Blender {bpy.app.version_string}: read {args.frames} source frames ({len(cs.vertices)} v) with an "
          f"animated target under Subdivision level {args.levels} ({len(ct.vertices)} v): transfer job "
          f"{best['job']:.2f} s (temporary scene), scene.frame_set in the user's scene {best['frame_set']:.2f} s",
          flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
