"""Benchmark (issue 12): the same correspondence Fit from the command line and inside Blender
(bpy module), on the scan-like creatures of bench_correspondence.py (irregular, noisy
triangulations at the real meshes' sizes). Inside Blender the Fit includes reading both meshes
from the objects, storing the correspondence in the scene and writing the gap map.

    .venv/bin/python bench/bench_blender_fit.py [--repeat 2] [--case cat->lion] [--meshes scanlike]
    .venv/bin/python bench/bench_blender_fit.py --dense 2800000 [--repeat 2]

Targets on the 2-core development machine: command line <= 1.5 s (cat -> lion) and <= 3.0 s
(horse -> camel); Blender within 0.3 s of the command line.

``--dense TRIANGLES`` (issue 14) runs the Fit in Blender alone on bench_scale.py's one-dense case
instead (a procedural camel of about that many triangles, the 17,000-triangle horse, 70 markers):
its phases beside the core fit, and the process's peak memory (the meshes Blender holds included;
bench_scale.py gives the core fit's own). About a minute at 2.8M triangles.
"""
import argparse
import contextlib
import io
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
from bench_correspondence import CASES, case_meshes  # noqa: E402


def _best(fn, repeat):
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = fn()
        wall = time.perf_counter() - t0
        if best is None or wall < best[0]:
            best = (wall, res)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--case", default=None)
    ap.add_argument("--meshes", default="scanlike", choices=("scanlike", "procedural"))
    ap.add_argument("--dense", type=int, default=None, metavar="TRIANGLES",
                    help="the Fit in Blender on bench_scale.py's one-dense case of this size")
    args = ap.parse_args()
    if args.dense is not None:
        return dense_fit(args.dense, args.repeat)

    import deformation_transfer as ext
    from deformation_transfer.frontends import cli
    from deformation_transfer.fileio import write_markers, write_obj

    ext.register()
    for name, src, tgt, target_s in CASES:
        if args.case and args.case != name:
            continue
        (Vs, Fs), (Vt, Ft), M = case_meshes(src, tgt, args.meshes)
        tmp = tempfile.mkdtemp(prefix="dt_bench_fit_")
        write_obj(os.path.join(tmp, "s.obj"), Vs, Fs)
        write_obj(os.path.join(tmp, "t.obj"), Vt, Ft)
        write_markers(os.path.join(tmp, "m.txt"), M)
        argv = ["correspond", "--source", os.path.join(tmp, "s.obj"), "--target",
                os.path.join(tmp, "t.obj"), "--markers", os.path.join(tmp, "m.txt"), "--out",
                os.path.join(tmp, "c.npz"), "-q"]
        def run_cli():
            with contextlib.redirect_stdout(io.StringIO()):  # its one summary line
                return cli.main(argv)
        t_cli, code = _best(run_cli, args.repeat)
        assert code == 0

        t_bl, res = _blender_fit(Vs, Fs, Vt, Ft, M, args.repeat)
        corr = res["correspondence"]
        core = corr.timings["total"]
        print(f"{name} ({args.meshes}): source {len(Vs)} v / {len(Fs)} t, target {len(Vt)} v / "
              f"{len(Ft)} t, {len(M)} markers, settle passes {corr.stats.get('settle_passes', 0)}")
        print(f"  command line {t_cli:.3f} s (target <= {target_s} s: "
              f"{'OK' if t_cli <= target_s else 'MISSED'}); Blender Fit {t_bl:.3f} s "
              f"(read {res['read_s']:.3f}, core fit {core:.3f}, gap measure {res['quality_s']:.3f}, "
              f"store + gap map {res['gap_map_s']:.3f}); "
              f"Blender - command line {t_bl - t_cli:+.3f} s (target <= +0.3 s: "
              f"{'OK' if t_bl - t_cli <= 0.3 else 'MISSED'})")
        if res.get("quality") is not None:
            print("  worst regions: " + "; ".join(
                f"{100 * r['gap']:.2f} % near marker {r['marker'] + 1}" for r in res["quality"].regions))
    ext.unregister()


def _blender_fit(Vs, Fs, Vt, Ft, M, repeat):
    """``(best wall seconds, its fit_job result)`` of the Fit in a fresh scene of the two meshes."""
    import bpy
    from deformation_transfer.blender import build, jobs, pipeline
    bpy.ops.wm.read_factory_settings(use_empty=True)
    so = build.mesh_object("Src", Vs, Fs)
    to = build.mesh_object("Tgt", Vt, Ft)
    bpy.context.view_layer.update()
    scene = bpy.context.scene
    s = scene.deformation_transfer
    s.source, s.target = so, to
    for a, b in M:
        m = s.markers.add()
        m.source_vertex, m.target_vertex = int(a), int(b)
    return _best(lambda: jobs.run_sync(pipeline.fit_job(scene)), repeat)


def dense_fit(size, repeat):
    import resource
    import deformation_transfer as ext
    from bench_scale import _creatures
    src, tgt, M = _creatures(size, "one")
    ext.register()
    t_bl, res = _blender_fit(src.vertices, src.triangles, tgt.vertices, tgt.triangles, M, repeat)
    corr = res["correspondence"]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (1 if sys.platform == "darwin" else 1024)
    print(f"dense (bench_scale one-dense): source {len(src.vertices)} v / {len(src.triangles)} t, target "
          f"{len(tgt.vertices)} v / {len(tgt.triangles)} t, {len(M)} markers, fitted {corr.fitted}")
    print(f"  Blender Fit {t_bl:.2f} s (best of {repeat}: read {res['read_s']:.2f}, core fit "
          f"{corr.timings['total']:.2f}, gap measure {res['quality_s']:.2f}, store + gap map "
          f"{res['gap_map_s']:.2f}); process peak {peak / 2 ** 30:.2f} GiB")
    ext.unregister()


if __name__ == "__main__":
    main()
