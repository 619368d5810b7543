"""Benchmark of the named shape-key transfer (issue 13, bpy module): a procedural source of
~8,400 vertices (head-sized; the procedural horse) carrying 52 named shape keys (smooth bumps
of different sizes, a few relative to another key, like correctives) transferred to a
procedural camel of ~22,000 vertices, after the correspondence exists.  Prints read (the keys
from Blender), solve (factor + the 52 poses), write (the 52 target keys) and the total.

    .venv/bin/python bench/bench_shapekeys.py [--keys 52] [--src-tris 16800] [--tgt-tris 44000]

Target on the 2-core development machine: <= 0.5 s in all for the 52 keys.  The first run
factors the target's system and creates the keys; later runs of the same setup update the keys
in place and reuse the factorization (kept in memory for the last setup solved).
"""
import argparse
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--keys", type=int, default=52)
    ap.add_argument("--src-tris", type=int, default=16800)
    ap.add_argument("--tgt-tris", type=int, default=44000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import bpy
    import deformation_transfer as ext
    from deformation_transfer.tooling import procedural as P
    from deformation_transfer.blender import build, jobs, pipeline, shapekey_transfer

    ext.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    t0 = time.perf_counter()
    cs = P.make_creature("horse", target_triangles=args.src_tris)
    ct = P.make_creature("camel", target_triangles=args.tgt_tris, seed=1, triangulation="random")
    src = build.creature_object(cs, "Template", location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, "Hero", polygons="triangles", location=(-3, 0, 1),
                                rotation=(0.1, 0, -0.8), scale=(2, 2, 2))
    src.shape_key_add(name="Basis", from_mix=False)
    V, F = cs.vertices, cs.triangles
    rng = np.random.default_rng(7)
    centers = rng.choice(cs.n_level1, size=args.keys, replace=False)
    names = []
    for i, c in enumerate(centers):
        name = f"shape.{i:02d} {'LR'[i % 2]}"
        kb = src.shape_key_add(name=name, from_mix=False)
        X = P.bump(V, F, int(c), height=0.02 * cs.diagonal * (1 + i % 3), radius=0.08 * cs.diagonal)
        if i % 13 == 12:  # a corrective: relative to the previous key
            prev = src.data.shape_keys.key_blocks[names[-1]]
            base = np.empty(len(V) * 3, np.float32)
            prev.data.foreach_get("co", base)
            X = X - V + base.reshape(-1, 3)
            kb.relative_key = prev
        kb.data.foreach_set("co", X.astype(np.float32).ravel())
        names.append(name)
    bpy.context.view_layer.update()
    scene = bpy.context.scene
    s = scene.deformation_transfer
    s.source, s.target, s.source_kind = src, tgt, 'SHAPE_KEYS'
    for a, b in P.marker_pairs(cs, ct):
        m = s.markers.add()
        m.source_vertex, m.target_vertex = int(a), int(b)
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    jobs.run_sync(pipeline.fit_job(scene))
    t_fit = time.perf_counter() - t0
    print(f"scene: source {len(V)} vertices / {len(F)} triangles with {args.keys} shape keys, target "
          f"{len(ct.vertices)} vertices / {len(ct.triangles)} triangles; built in {t_scene:.2f} s, "
          f"fit (not timed below) {t_fit:.2f} s")
    for run in range(args.repeat):  # run 1 creates the keys, later runs update them in place
        t0 = time.perf_counter()
        res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
        wall = time.perf_counter() - t0
        t = res["timings"]
        other = wall - t["read_s"] - t["solve_s"] - t["write_s"]
        what = "create" if res["created"] else "update"
        fac = "factor kept from the last run" if t["factor_cached"] else f"factor {t['factor_s']:.3f}"
        print(f"shape keys ({args.keys}, {what}): read {t['read_s']:.3f} s | solve {t['solve_s']:.3f} s "
              f"({fac} + {args.keys} poses) | write {t['write_s']:.3f} s | other {other:.3f} s | "
              f"total {wall:.3f} s")
    if args.repeat:
        assert len(tgt.data.shape_keys.key_blocks) == args.keys + 1


if __name__ == "__main__":
    main()
