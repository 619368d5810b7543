"""Benchmark: peak memory of ``deformation-transfer transfer --pc2`` against the number of poses
(issue 10 case 5: frames stream, so the peak must not grow with the shot's length).

A procedural horse (source, ~8,400 vertices) onto a camel (~22,000 vertices) through a fitted
correspondence; the poses are a walk cycle written as vertex-only OBJ files (repeated to make
long shots).  Each run is a child process; its peak resident memory (``ru_maxrss``) is printed
with the wall time and the default batch size.

    .venv/bin/python bench/bench_stream_memory.py [--frames 100 400] [--src-tris 16800]
        [--tgt-tris 44000] [--batch-frames N]

Expected: the peaks differ by less than one batch (about ``batch x 1.3 MB`` here), while the
old all-in-memory transfer grew by ~1.25 MB per pose (2.6 GB at 2,000 poses).
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time


_DRIVER = ("import resource, sys\n"
           "from deformation_transfer import cli\n"
           "code = cli.main(sys.argv[1:])\n"
           "print('PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
           "sys.exit(code)\n")


def _child(argv):
    """(peak RSS MiB, wall seconds) of one transfer in a fresh process."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _DRIVER, *argv], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(r.stderr[-2000:])
    kb = [int(line.split()[1]) for line in r.stderr.splitlines() if line.startswith("PEAK_KB")]
    return kb[-1] / 1024.0, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, nargs="+", default=[100, 400])
    ap.add_argument("--src-tris", type=int, default=16800)
    ap.add_argument("--tgt-tris", type=int, default=44000)
    ap.add_argument("--batch-frames", type=int, default=None)
    args = ap.parse_args()

    from deformation_transfer.frontends import cli
    from deformation_transfer.fileio import write_markers, write_obj
    from deformation_transfer.tooling.procedural import make_creature, marker_pairs, skin, walk_cycle

    with tempfile.TemporaryDirectory() as d:
        src = make_creature("horse", args.src_tris)
        tgt = make_creature("camel", args.tgt_tris)
        write_obj(os.path.join(d, "src.obj"), src.vertices, src.quads)
        write_obj(os.path.join(d, "tgt.obj"), tgt.vertices, tgt.quads)
        write_markers(os.path.join(d, "m.txt"), marker_pairs(src, tgt))
        X = skin(src, walk_cycle(src, 24))
        poses = []
        for i, x in enumerate(X):
            p = os.path.join(d, f"pose_{i:03d}.obj")
            write_obj(p, x)
            poses.append(p)
        corr = os.path.join(d, "corr.npz")
        assert cli.main(["correspond", "--source", os.path.join(d, "src.obj"), "--target",
                         os.path.join(d, "tgt.obj"), "--markers", os.path.join(d, "m.txt"),
                         "--out", corr, "-q"]) == 0
        batch = args.batch_frames or cli.stream_batch_frames(len(src.vertices), len(src.triangles),
                                                             len(tgt.vertices))
        per_frame_mb = 8 * 3 * (len(src.vertices) + len(tgt.vertices)) / 2 ** 20
        print(f"source {len(src.vertices)} vertices, target {len(tgt.vertices)} vertices; batch "
              f"{batch} frames (~{batch * per_frame_mb:.0f} MB of poses + results)")
        peaks = []
        for k in sorted(args.frames):
            argv = ["transfer", "--source", os.path.join(d, "src.obj"), "--target",
                    os.path.join(d, "tgt.obj"), "--correspondence", corr, "--pc2",
                    os.path.join(d, f"out_{k}.pc2"), "-q"]
            if args.batch_frames:
                argv += ["--batch-frames", str(args.batch_frames)]
            argv += [poses[i % len(poses)] for i in range(k)]
            peak, wall = _child(argv)
            peaks.append(peak)
            print(f"transfer --pc2, {k:5d} poses: peak RSS {peak:7.1f} MiB, {wall:6.1f} s "
                  f"({1000 * wall / k:.1f} ms per pose incl. reading)")
        print(f"peak growth {peaks[-1] - peaks[0]:+.1f} MiB from {min(args.frames)} to "
              f"{max(args.frames)} poses (one batch ~{batch * per_frame_mb:.0f} MB)")


if __name__ == "__main__":
    main()
