"""Benchmark of the Blender layer (bpy module): a 48-frame armature walk on a procedural
horse of ~8,400 vertices transferred to a procedural camel of ~22,000 vertices, after the
correspondence exists.  Prints the time for reading the source frames from Blender, solving,
and writing the output, for shape keys and for a PC2 point cache.

    .venv/bin/python bench/bench_blender.py [--frames 48] [--src-tris 16800] [--tgt-tris 44000]

Target on the 2-core development machine: <= 2 s in all for shape keys.
"""
import argparse
import os
import tempfile
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--src-tris", type=int, default=16800)
    ap.add_argument("--tgt-tris", type=int, default=44000)
    ap.add_argument("--weights", default="CREATURE", choices=["AUTO", "CREATURE"])
    args = ap.parse_args()

    import bpy
    import deformation_transfer as ext
    from deformation_transfer.tooling import procedural as P
    from deformation_transfer.blender import build, geometry, jobs, pipeline

    ext.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    cs = P.make_creature("horse", target_triangles=args.src_tris)
    ct = P.make_creature("camel", target_triangles=args.tgt_tris, seed=1, triangulation="random")
    anim = P.walk_cycle(cs, n_frames=args.frames)
    src = build.creature_object(cs, "Horse", location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, "Camel", polygons="triangles", location=(-3, 0, 1),
                                rotation=(0.1, 0, -0.8), scale=(2, 2, 2))
    bpy.context.view_layer.update()
    _, used = build.rig_creature(src, cs, anim, frame_start=1, weights=args.weights)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, args.frames
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in P.marker_pairs(cs, ct):
        m = s.markers.add()
        m.source_vertex, m.target_vertex = int(a), int(b)
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    jobs.run_sync(pipeline.fit_job(scene))
    t_fit = time.perf_counter() - t0
    print(f"scene: source {len(cs.vertices)} vertices / {len(cs.triangles)} triangles "
          f"(armature, {used.lower()} weights), target {len(ct.vertices)} vertices / "
          f"{len(ct.triangles)} triangles, {args.frames} frames; built in {t_scene:.2f} s, "
          f"fit (not timed below) {t_fit:.2f} s")

    for output in ("SHAPE_KEYS", "POINT_CACHE"):
        s.output = output
        s.cache_path = os.path.join(tempfile.mkdtemp(prefix="dt_bench_"), "camel.pc2")
        best = None
        for _ in range(2):  # second run: warm caches, replaces the first run's output
            t0 = time.perf_counter()
            res = jobs.run_sync(pipeline.transfer_job(scene))
            wall = time.perf_counter() - t0
            t = res["timings"]
            if best is None or wall < best[0]:
                best = (wall, t)
        wall, t = best
        other = wall - t["read_s"] - t["factor_s"] - t["solve_s"] - t["write_s"]
        print(f"{output.lower():11s}: read frames {t['read_s']:.3f} s | solve {t['factor_s'] + t['solve_s']:.3f} s "
              f"(factor {t['factor_s']:.3f} + {args.frames} frames {t['solve_s']:.3f}) | write "
              f"{t['write_s']:.3f} s | other {other:.3f} s | total {wall:.3f} s")
    n_keys = sum(1 for kb in (tgt.data.shape_keys.key_blocks if tgt.data.shape_keys else [])
                 if kb.name.startswith("DT "))
    print(f"(after the point-cache run the target has {n_keys} DT keys and modifiers "
          f"{[m.name for m in tgt.modifiers]})")
    del geometry


if __name__ == "__main__":
    main()
