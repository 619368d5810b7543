"""Benchmark of the live preview (issue 15, bpy module): a procedural horse of ~8,400 vertices
with an armature walk drives a procedural camel of ~22,000 vertices. Prints the time from
turning Live on to the first live frame, and the median / 95th percentile of one
``scene.frame_set`` with Live on minus the same with Live off over 200 frame changes (random
frames of the walk), split into read (source vertices, foreach_get) / solve / write (the live
shape key, foreach_set).

    .venv/bin/python bench/bench_live.py [--changes 200] [--src-tris 16800] [--tgt-tris 44000]

Targets on the 2-core development machine: <= 16 ms median, <= 25 ms 95th percentile, first
live frame <= 0.5 s.
"""
import argparse
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--changes", type=int, default=200)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--src-tris", type=int, default=16800)
    ap.add_argument("--tgt-tris", type=int, default=44000)
    args = ap.parse_args()

    import bpy
    import deformation_transfer as ext
    from deformation_transfer.tooling import procedural as P
    from deformation_transfer.blender import build, jobs, live, pipeline

    ext.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    cs = P.make_creature("horse", target_triangles=args.src_tris)
    ct = P.make_creature("camel", target_triangles=args.tgt_tris, seed=1, triangulation="random")
    anim = P.walk_cycle(cs, n_frames=args.frames)
    src = build.creature_object(cs, "Horse", location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, "Camel", polygons="triangles", location=(-3, 0, 1),
                                rotation=(0.1, 0, -0.8), scale=(2, 2, 2))
    bpy.context.view_layer.update()
    build.rig_creature(src, cs, anim, frame_start=1, weights="CREATURE")
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, args.frames
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in P.marker_pairs(cs, ct):
        m = s.markers.add()
        m.source_vertex, m.target_vertex = int(a), int(b)
    jobs.run_sync(pipeline.fit_job(scene))
    print(f"scene: source {len(src.data.vertices)} vertices (armature walk, {args.frames} frames), target "
          f"{len(tgt.data.vertices)} vertices / {len(ct.triangles)} triangles")

    rng = np.random.default_rng(0)
    order = rng.integers(1, args.frames + 1, size=args.changes)
    order[1:][order[1:] == order[:-1]] += 1  # every call changes the frame
    order = np.where(order > args.frames, 1, order)

    def frame_changes():
        out = np.empty(len(order))
        for i, f in enumerate(order):
            t0 = time.perf_counter()
            scene.frame_set(int(f))
            out[i] = time.perf_counter() - t0
        return out

    scene.frame_set(1)
    frame_changes()  # warm-up (evaluation caches)
    off = frame_changes()

    t0 = time.perf_counter()
    entry = live.start(scene, src, tgt)
    t_first = time.perf_counter() - t0
    parts = []
    on = np.empty(len(order))
    for i, f in enumerate(order):
        t0 = time.perf_counter()
        scene.frame_set(int(f))
        on[i] = time.perf_counter() - t0
        parts.append((entry.timings["read_s"], entry.timings["solve_s"], entry.timings["write_s"]))
    parts = np.array(parts) * 1000.0
    assert entry.solves == len(order) + 1
    live.stop(tgt)

    extra = (on - off) * 1000.0
    print(f"live on -> first live frame: {t_first:.3f} s (prepare/factorize {entry.prepare_s:.3f} s) "
          f"[target <= 0.5 s]")
    print(f"frame_set, live on minus off, {len(order)} frame changes: median {np.median(extra):.2f} ms, "
          f"95th percentile {np.percentile(extra, 95):.2f} ms [targets <= 16 / <= 25 ms]")
    print(f"  frame_set alone (live off): median {1000 * np.median(off):.2f} ms; with live on: median "
          f"{1000 * np.median(on):.2f} ms, 95th {1000 * np.percentile(on, 95):.2f} ms")
    for j, name in enumerate(("read", "solve", "write")):
        print(f"  {name:5s}: median {np.median(parts[:, j]):.2f} ms, 95th percentile "
              f"{np.percentile(parts[:, j], 95):.2f} ms")


if __name__ == "__main__":
    main()
