"""Benchmark of the named shape-key transfer (issue 13, bpy module): a procedural source of
~8,400 vertices (head-sized; the procedural horse) carrying 52 named shape keys (smooth bumps
of different sizes, a few relative to another key, like correctives) transferred to a
procedural camel of ~22,000 vertices, after the correspondence exists (Fit is run first and not
timed).

    .venv/bin/python bench/bench_shapekeys.py [--keys 52] [--src-tris 16800] [--tgt-tris 44000]
                                              [--first-runs 5] [--reruns 3]
    (a production-size target: --tgt-tris 700000 --first-runs 2 --reruns 1, about 40 s)

What is measured, per Transfer (one ``shapekey_transfer.transfer_job`` run to completion on this
thread, wall clock):
- read: the chosen keys, both reference meshes, the stored correspondence and its checks, the
  plan of what to write (Blender -> numpy);
- solve: building the target's transfer system, then ``TransferSolver.transfer`` of the 52
  poses (waiting for the factorization, the source operators, right-hand sides,
  back-substitutions, placement).  Its phases are the solver's own seconds; they overlap: the
  job factors on a worker thread while its own thread reads the keys and makes the source
  operators, see solver/sparse.py (BackgroundFactor; the backend is one that releases the GIL:
  CHOLMOD through ctypes where it checks out, else SuperLU, whose worker thread then also
  back-substitutes batch after batch beside the right-hand sides).  The overlap needs a free
  second core: on a loaded machine the figures grow towards the sum;
- write: the 52 target keys (each pose to the target's local space, numpy -> Blender); other:
  the rest of the job (checks); total: the whole Transfer.

"first" runs build and factor the system and create the keys: the process's first Transfer
after Fit, then ``--first-runs - 1`` fresh setups (the kept solver forgotten and the target's
keys removed, so each is again a first run).  "re-run" runs update the keys in place with the
factorization kept from the run before.  The summary line gives the minimum of each kind.
Target on the 2-core development machine: <= 0.5 s in all for the 52 keys, first run.
"""
import argparse
import time

import numpy as np


def _line(kind, t, wall, keys):
    other = wall - t["read_s"] - t["solve_s"] - t["write_s"]
    ph = t["phases"]
    if t["factor_cached"]:
        phases = "factor kept"
    else:
        phases = f"build {ph.get('build', 0):.3f}, factor {ph.get('factor', 0):.3f}, prepare {ph.get('prepare', 0):.3f}"
    phases += f", rhs {ph.get('rhs', 0):.3f}, solve {ph.get('solve', 0):.3f}, place {ph.get('place', 0):.3f}"
    return (f"shape keys ({keys}, {kind}): read {t['read_s']:.3f} s | solve {t['solve_s']:.3f} s "
            f"({phases}) | write {t['write_s']:.3f} s | other {other:.3f} s | total {wall:.3f} s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--keys", type=int, default=52)
    ap.add_argument("--src-tris", type=int, default=16800)
    ap.add_argument("--tgt-tris", type=int, default=44000)
    ap.add_argument("--first-runs", type=int, default=5)
    ap.add_argument("--reruns", type=int, default=3)
    args = ap.parse_args()

    import bpy
    from deformation_transfer.blender import jobs, pipeline, shapekey_transfer
    from deformation_transfer.tooling import procedural as P
    from scenes import creature_pair, set_pair

    t0 = time.perf_counter()
    cs, ct, src, tgt = creature_pair(args.src_tris, args.tgt_tris, names=("Template", "Hero"))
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
    s = set_pair(scene, cs, ct, src, tgt)
    s.source_kind = 'SHAPE_KEYS'
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    jobs.run_sync(pipeline.fit_job(scene))
    t_fit = time.perf_counter() - t0
    print(f"scene: source {len(V)} vertices / {len(F)} triangles with {args.keys} shape keys, target "
          f"{len(ct.vertices)} vertices / {len(ct.triangles)} triangles; built in {t_scene:.2f} s, "
          f"fit (not timed below) {t_fit:.2f} s")
    totals = {"first": [], "re-run": []}
    runs = ["first"] * max(args.first_runs, 0) + ["re-run"] * max(args.reruns, 0)
    for i, kind in enumerate(runs):
        if kind == "first" and i > 0:  # a fresh setup: no kept solver, no target keys
            shapekey_transfer.clear_solver_cache()
            tgt.shape_key_clear()
        t0 = time.perf_counter()
        res = jobs.run_sync(shapekey_transfer.transfer_job(scene))
        wall = time.perf_counter() - t0
        t = res["timings"]
        assert bool(res["created"]) == (kind == "first") and t["factor_cached"] == (kind != "first")
        assert len(tgt.data.shape_keys.key_blocks) == args.keys + 1
        totals[kind].append(wall)
        print(_line(kind + (" (process's first)" if i == 0 else ""), t, wall, args.keys))
    print("summary: " + "; ".join(f"{k} run total min {min(v):.3f} s of {len(v)}"
                                  for k, v in totals.items() if v))


if __name__ == "__main__":
    main()
