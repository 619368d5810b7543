"""Benchmark of the Blender layer at production sizes (issue 14, bpy module): reading the frames of an
armature-deformed source and writing one shape key per frame on the target, per vertex and frame,
at ~22,000, ~175,000 and ~700,000 vertices.

What it builds, per size (one child process per size, so each peak memory is the size's own):
- the source: a procedural horse (``tooling.procedural.make_creature``, ``2 x size`` triangles),
  skinned with the creature's own weights (vertex groups + an Armature modifier; ``blender.build
  .rig_creature``) and a 48-frame walk cycle keyframed on the armature;
- the target: the procedural camel of the same size, which shares the horse's topology (same cage,
  seed and refinement), placed elsewhere, turned and scaled by 2. Their correspondence is the
  identity (``pipeline.identity_job``: cheap at any size; this bench measures reading and writing,
  not fitting), so the transfer is a real horse -> camel deformation transfer of the walk.

What it runs: ``pipeline.transfer_job`` with shape-key output over the 48 frames, through
``jobs.run_sync`` -- the code path of the Transfer operator and of the headless ``transfer``
command. In pairs, ``--runs`` (3) times: the "first" run writes the keys on a target without any
(its keys are cleared before each pair after the first); the "re-run" finds the first run's keys
by their mark and replaces them (what pressing Transfer again does). One job run on this shared
VM varies by up to a third from the next, so the ratios use each phase's minimum over the runs of
its kind (every run is printed).

What it prints, per size and run: the job's phases in seconds and in ns per vertex per frame --
read (the source frames: frame change, armature evaluation, ``foreach_get``; per source vertex;
split into Blender's own evaluation -- ``frame_set`` over the same frames in the job's reader
scene, timed apart after the runs -- and the add-on's part, the rest; the path the reader took is
printed: 'skinning' when the source is read through its pose, ``blender/skinned.py``, where
Blender's part is the rig's evaluation and the add-on's the skinning, the weights' bulk read and
the first frame's check; 'evaluation' otherwise, where Blender's part is the Armature modifier's),
inputs (reference meshes, stored correspondence and its checks; once per job), solve (factor +
48 back-substitutions; per target vertex), write (removing the previous keys, creating the keys,
their data, the ownership mark, the F-curves; per target vertex) -- and the peak resident memory
of the job (``VmHWM`` reset just before it) and of the whole process. Last, the ratios of the
largest to the smallest size for read (whole, and the add-on's part) and write, per kind of run
(the minimum over its runs), with the target line of issue 14: "no more per vertex" is OK when the
ratio is <= 1.1, else MISSED; then the same ratios from the read and write phases repeated alone (the job's own functions and
batches, no solve; min of 3 each), which are steadier than one job run on a shared machine.

    .venv/bin/python bench/bench_blender_scale.py [--sizes 22000,175000,700000] [--frames 48]
        [--runs 3] [--profile SIZE]   (cProfile of the first run at SIZE, top functions by
        cumulative time)

Memory: at 700,000 vertices the 48 keys alone are 48 x 700,000 x 12 bytes = 400 MB in Blender;
run the largest size under the machine's lock (``flock /tmp/bench.lock ...``).
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _vm(field):
    """``VmHWM`` / ``VmRSS`` of this process in bytes (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _reset_peak():
    """Reset this process's peak RSS (``VmHWM``) to the current RSS (Linux 4.0+)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def _scene(size, frames):
    import bpy

    import deformation_transfer as ext
    from deformation_transfer.blender import build, jobs, pipeline
    from deformation_transfer.tooling import procedural as P

    ext.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    cs = P.make_creature("horse", target_triangles=2 * size)
    ct = P.make_creature("camel", target_triangles=2 * size)  # same topology as the horse
    src = build.creature_object(cs, "Horse", polygons="triangles", location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, "Camel", polygons="triangles", location=(-3, 0, 1),
                                rotation=(0.1, 0, -0.8), scale=(2, 2, 2))
    bpy.context.view_layer.update()
    build.rig_creature(src, cs, P.walk_cycle(cs, n_frames=frames), frame_start=1, weights="CREATURE")
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, frames
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    s.output = 'SHAPE_KEYS'
    jobs.run_sync(pipeline.identity_job(scene))
    return scene, src, tgt


def _blender_evaluation(scene, src, frames, repeats=2):
    """Seconds Blender itself takes over the frames in the job's reader (``frame_set`` in its
    temporary scene, nothing read out) and the reader's path: 'evaluation' (the scene holds the
    source: the Armature modifier's work) or 'skinning' (it holds the armature: the pose's
    evaluation only; ``blender/skinned.py``). Best of ``repeats``."""
    import bpy
    import numpy as np

    from deformation_transfer.blender import geometry
    best = float("inf")
    with geometry.frame_reader(scene, bpy.context.view_layer, src) as reader:
        reader.read(1, np.empty((len(src.data.vertices), 3)))  # (the skinning path checks its first frame)
        reader.scene.frame_set(frames)
        for _ in range(repeats):
            t0 = time.perf_counter()
            for f in range(1, frames + 1):
                reader.scene.frame_set(f)
            best = min(best, time.perf_counter() - t0)
        return best, reader.path


def _phase_repeats(scene, src, tgt, frames, result, repeats=3):
    """The read and write phases again, alone, with the job's own functions and batches (min of
    ``repeats``; no solve): read = ``jobs.read_frames_stepwise`` over the job's batches into one
    buffer; write = the batches' world -> local conversion into a ``FrameSink`` plus
    ``pointcache.write_result`` (the written keys replaced: "re-run"; or removed first: "first")."""
    import bpy
    import numpy as np

    from deformation_transfer.blender import geometry, jobs, pipeline, pointcache, shapekeys
    ns, nt = len(src.data.vertices), len(tgt.data.vertices)
    numbers = list(range(1, frames + 1))
    step = pipeline.batch_frames(ns, nt, frames)
    buffer = np.empty((min(step, frames), ns, 3))
    M = geometry.matrix_to_numpy(tgt.matrix_world)
    origin = M[:3, 3].copy()
    to_local = np.eye(4)
    to_local[:3, :3] = np.linalg.inv(M[:3, :3])
    world_rel = pipeline.world_frames(result, tgt) - origin
    best = {"read": float("inf"), "write_first": float("inf"), "write_rerun": float("inf")}
    for _ in range(repeats):
        t0 = time.perf_counter()
        with geometry.frame_reader(scene, bpy.context.view_layer, src) as reader:  # (as the job: one reader)
            for b0 in range(0, frames, step):
                jobs.run_sync(jobs.read_frames_stepwise(scene, bpy.context.view_layer, src, numbers[b0:b0 + step],
                                                        "source", out=buffer, shift=origin, reader=reader))
        best["read"] = min(best["read"], time.perf_counter() - t0)
        for kind in ("write_rerun", "write_first"):
            if kind == "write_first":
                shapekeys.remove_transfer_keys(tgt)
            t0 = time.perf_counter()
            with pointcache.FrameSink(None, frames, nt, 1) as sink:
                for b0 in range(0, frames, step):
                    sink.write(world_rel[b0:b0 + step], to_local)
            pointcache.write_result(tgt, sink.take_frames(), numbers, 'SHAPE_KEYS', None, warnings=[])
            best[kind] = min(best[kind], time.perf_counter() - t0)
            del sink
    return best


def child(size, frames, profile, runs=3):
    from deformation_transfer.blender import jobs, pipeline
    t0 = time.perf_counter()
    scene, src, tgt = _scene(size, frames)
    out = {"size": size, "n_src": len(src.data.vertices), "n_tgt": len(tgt.data.vertices),
           "frames": frames, "build_s": time.perf_counter() - t0, "runs": []}
    for rep, run in [(i, kind) for i in range(runs) for kind in ("first", "re-run")]:
        if run == "first" and rep:
            tgt.shape_key_clear()  # (the bench's own target back to no keys: a first run again)
        _reset_peak()
        base = _vm("VmRSS")
        prof = None
        if profile and run == "first" and not rep:
            import cProfile
            prof = cProfile.Profile()
            prof.enable()
        t1 = time.perf_counter()
        res = jobs.run_sync(pipeline.transfer_job(scene))
        wall = time.perf_counter() - t1
        if prof is not None:
            prof.disable()
        t = res["timings"]
        last = res
        del res
        keys = [kb for kb in tgt.data.shape_keys.key_blocks if kb.name.startswith("DT ")]
        out["runs"].append({"run": run, "rep": rep, "wall_s": wall, "timings": t, "keys": len(keys),
                            "job_peak": _vm("VmHWM") - base, "base": base})
        if prof is not None:
            import io
            import pstats
            buf = io.StringIO()
            pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(35)
            print(buf.getvalue(), file=sys.stderr)
    out["eval_s"], out["path"] = _blender_evaluation(scene, src, frames)
    out["repeats"] = _phase_repeats(scene, src, tgt, frames, last)
    del last
    out["process_peak"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print("RESULT " + json.dumps(out), flush=True)


def _phases(t):
    """(read frames, inputs, solve, write) seconds of a job's timings."""
    if "read_frames_s" not in t:  # (jobs before the split: read_s held both)
        return t["read_s"], 0.0, t["factor_s"] + t["solve_s"], t["write_s"]
    return t["read_frames_s"], t["inputs_s"], t["factor_s"] + t["solve_s"], t["write_s"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="22000,175000,700000", help="vertex counts (comma-separated)")
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--profile", type=int, default=None, help="profile the first run of this size")
    ap.add_argument("--runs", type=int, default=3, help="job runs of each kind per size (the ratios use the minimum)")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child, args.frames, args.profile == args.child, args.runs)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)  # (bpy 4.2 crashes in its own teardown at interpreter exit: the figures are out)

    import bpy
    print(f"bpy {bpy.app.version_string}; {args.frames} frames; source armature-deformed horse, target "
          "camel of the same topology (identity correspondence), shape-key output", flush=True)
    results = []
    for size in [int(s) for s in args.sizes.split(",")]:
        argv = [sys.executable, os.path.abspath(__file__), "--child", str(size), "--frames", str(args.frames),
                "--runs", str(args.runs)]
        if args.profile is not None:
            argv += ["--profile", str(args.profile)]
        r = subprocess.run(argv, capture_output=True, text=True)
        if args.profile == size or r.returncode != 0:
            sys.stderr.write(r.stderr[-20000:])
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        if r.returncode != 0 or not lines:
            print(f"{size}: FAILED (exit {r.returncode})", flush=True)
            continue
        res = json.loads(lines[-1][7:])
        results.append(res)
        ns, nt, k = res["n_src"], res["n_tgt"], res["frames"]
        print(f"{ns:,} source / {nt:,} target vertices (scene built in {res['build_s']:.1f} s; "
              f"process peak {res['process_peak'] / 2 ** 30:.2f} GiB); source read by "
              f"{res.get('path', 'evaluation')}", flush=True)
        ev = 1e9 * res["eval_s"] / (ns * k)
        for run in res["runs"]:
            rd, inp, sv, wr = _phases(run["timings"])
            per = lambda s, n: 1e9 * s / (n * k)  # noqa: E731
            print(f"  {run['run'] + ' ' + str(run.get('rep', 0) + 1):9s}: read frames {rd:7.3f} s = {per(rd, ns):6.1f} ns/v/f (Blender's evaluation "
                  f"{ev:5.1f} + add-on {per(rd, ns) - ev:5.1f}) | inputs {inp:6.3f} s | solve {sv:7.3f} s = "
                  f"{per(sv, nt):6.1f} | write {wr:7.3f} s = {per(wr, nt):6.1f} ns/v/f | total {run['wall_s']:7.3f} s"
                  f" | {run['keys']} keys | job peak +{run['job_peak'] / 2 ** 20:,.0f} MiB", flush=True)
        r = res["repeats"]
        print(f"  alone (min of 3): read frames {1e9 * r['read'] / (ns * k):6.1f} | write keys first "
              f"{1e9 * r['write_first'] / (nt * k):6.1f}, re-run {1e9 * r['write_rerun'] / (nt * k):6.1f} ns/v/f",
              flush=True)
    if len(results) >= 2:
        lo, hi = results[0], results[-1]

        def per_vf(res, i, key, run):  # the phase's minimum over the job runs of this kind
            best = min(_phases(r["timings"])[i] for r in res["runs"] if r["run"] == run)
            return 1e9 * best / (res[key] * res["frames"])

        def line(name, a, b, n_lo, n_hi):
            ratio = b / a
            print(f"{name}: {b:.1f} ns/vertex/frame at {n_hi:,} vs {a:.1f} at {n_lo:,}: ratio {ratio:.2f}x "
                  f"(target <= 1.1x: {'OK' if ratio <= 1.1 else 'MISSED'})", flush=True)
        # (the add-on's share is comparable only when both sizes took the same path: on the
        # skinning path it holds the work that Blender's Armature modifier does on the other)
        same_path = lo.get("path", "evaluation") == hi.get("path", "evaluation")
        print(f"in the job (each phase's minimum over {args.runs} job run(s) of each kind):", flush=True)
        for run in ("first", "re-run"):
            a, b = per_vf(lo, 0, "n_src", run), per_vf(hi, 0, "n_src", run)
            line(f"read frames ({run})", a, b, lo["n_src"], hi["n_src"])
            ea = 1e9 * lo["eval_s"] / (lo["n_src"] * lo["frames"])
            eb = 1e9 * hi["eval_s"] / (hi["n_src"] * hi["frames"])
            if same_path:
                line(f"  of which the add-on's reading ({run})", a - ea, b - eb, lo["n_src"], hi["n_src"])
        if not same_path:
            print("  (the add-on's share is not compared: the sizes took different paths)", flush=True)
        print(f"  (Blender's own evaluation in the reader ({hi.get('path', 'evaluation')} at {hi['n_src']:,}, "
              f"{lo.get('path', 'evaluation')} at {lo['n_src']:,}): {eb:.1f} vs {ea:.1f} ns/vertex/frame, "
              f"{eb / ea:.2f}x)", flush=True)
        for run in ("first", "re-run"):
            line(f"write keys ({run})", per_vf(lo, 3, "n_tgt", run), per_vf(hi, 3, "n_tgt", run),
                 lo["n_tgt"], hi["n_tgt"])
        print("phases repeated alone (the job's functions, min of 3):", flush=True)

        def rep(res, name, key):
            return 1e9 * res["repeats"][name] / (res[key] * res["frames"])
        line("  read frames", rep(lo, "read", "n_src"), rep(hi, "read", "n_src"), lo["n_src"], hi["n_src"])
        if same_path:
            line("    of which the add-on's reading", rep(lo, "read", "n_src") - ea, rep(hi, "read", "n_src") - eb,
                 lo["n_src"], hi["n_src"])
        line("  write keys (first)", rep(lo, "write_first", "n_tgt"), rep(hi, "write_first", "n_tgt"),
             lo["n_tgt"], hi["n_tgt"])
        line("  write keys (re-run)", rep(lo, "write_rerun", "n_tgt"), rep(hi, "write_rerun", "n_tgt"),
             lo["n_tgt"], hi["n_tgt"])


if __name__ == "__main__":
    main()
