"""Benchmark: OBJ and PC2 reading speed (issue 14: "input at disk speed", >= 200 MB/s).

Files are made by code at ~350,000 and ~1,400,000 vertices (a wavy closed grid, every coordinate
with all its digits):

* ``ours``: what ``fileio.write_obj`` writes (``v %.17g %.17g %.17g``, ``f 1 2 3`` triangles);
* ``blender``: what Blender's OBJ exporter writes (``v -0.123456 0.654321 1.000000``, ``vn``
  and ``vt`` lines, ``s``/``o``/``usemtl`` lines, ``f 1/1/1 2/2/2 3/3/3 4/4/4`` quads);
* a PC2 cache of ``--poses`` frames (48; an existing file in ``--dir`` is reused as it is).

Printed per file: MB/s of ``read_obj`` (mesh), of the pose path (``fileio.read_obj_pose``: vertices
plus the faces checked against the reference), of the front ends' ``read_poses`` over 48 poses
(what ``transfer`` reads; the CLI's streamed ``PoseSequence`` too), and of ``read_pc2``.  Each figure
is the file size over the minimum of 3 timed reads after one warm-up read (the page cache holds the
file: this measures the parser, not the disk).  Target: 200 MB/s (OK / MISSED).

    .venv/bin/python bench/bench_io.py [--sizes 350000 1400000] [--dir DIR] [--repeat 3]

``--dir``: keep the generated files there (reused when present).
"""
import argparse
import os
import sys
import tempfile
import time

import numpy as np

TARGET_MB_S = 200.0


def grid(n_vertices):
    """(V (n,3), quads (q,4)) of a wavy torus-like closed grid with about n_vertices vertices."""
    side = int(round(np.sqrt(n_vertices)))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, side, endpoint=False),
                       np.linspace(0, 2 * np.pi, side, endpoint=False), indexing="ij")
    r = 1.0 + 0.3 * np.cos(v) + 0.01 * np.sin(7 * u) * np.cos(5 * v)
    V = np.stack([r * np.cos(u), r * np.sin(u), 0.3 * np.sin(v) + 0.05], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    a = i * side + j
    b = ((i + 1) % side) * side + j
    c = ((i + 1) % side) * side + (j + 1) % side
    d = i * side + (j + 1) % side
    quads = np.stack([a, b, c, d], axis=-1).reshape(-1, 4)
    return V, quads


def write_blender_style(path, V, quads):
    """An OBJ laid out like Blender's exporter: %.6f vertices, vn/vt lines, v/vt/vn quads."""
    n = V.shape[0]
    N = V / np.linalg.norm(V, axis=1, keepdims=True)
    uv = (V[:, :2] - V[:, :2].min(0)) / np.ptp(V[:, :2], axis=0)
    q1 = (quads + 1).ravel().tolist()
    with open(path, "w") as fh:
        fh.write("# Blender 4.2.0\n# www.blender.org\nmtllib creature.mtl\no Creature\n")
        fh.write(("v %.6f %.6f %.6f\n" * n) % tuple(V.ravel().tolist()))
        fh.write(("vn %.4f %.4f %.4f\n" * n) % tuple(N.ravel().tolist()))
        fh.write(("vt %.6f %.6f\n" * n) % tuple(uv.ravel().tolist()))
        fh.write("s 1\nusemtl Material\n")
        fh.write(("f %d/%d/%d %d/%d/%d %d/%d/%d %d/%d/%d\n" * len(quads))
                 % tuple(np.repeat(q1, 3)))


def best_of(fn, repeat):
    fn()                                           # warm: page cache, imports
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def line(label, nbytes, seconds):
    mbs = nbytes / 1e6 / seconds
    verdict = "OK" if mbs >= TARGET_MB_S else "MISSED"
    print(f"  {label:<44s} {nbytes / 1e6:8.1f} MB {seconds * 1000:9.1f} ms "
          f"{mbs:8.0f} MB/s  (target {TARGET_MB_S:.0f}: {verdict})", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[350000, 1400000])
    ap.add_argument("--dir", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--poses", type=int, default=48)
    args = ap.parse_args()

    from deformation_transfer import fileio
    from deformation_transfer.frontends import common

    tmp = None
    d = args.dir
    if d is None:
        tmp = tempfile.TemporaryDirectory()
        d = tmp.name
    os.makedirs(d, exist_ok=True)
    try:
        for n in args.sizes:
            V, quads = grid(n)
            tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
            ours = os.path.join(d, f"ours_{n}.obj")
            blend = os.path.join(d, f"blender_{n}.obj")
            pc2 = os.path.join(d, f"cache_{n}.pc2")
            if not os.path.exists(ours):
                fileio.write_obj(ours, V, tris)
            if not os.path.exists(blend):
                write_blender_style(blend, V, quads)
            if not os.path.exists(pc2):
                rng = np.random.default_rng(0)
                fileio.write_pc2(pc2, V[None] + 0.01 * rng.standard_normal((args.poses, 1, 3)))
            print(f"{V.shape[0]:,} vertices, {len(tris):,} triangles / {len(quads):,} quads "
                  f"(min of {args.repeat} after a warm read)", flush=True)
            for name, path in (("ours", ours), ("blender", blend)):
                size = os.path.getsize(path)
                ref = fileio.read_obj(path)
                line(f"{name}: read_obj (mesh)", size,
                     best_of(lambda: fileio.read_obj(path), args.repeat))
                pose = getattr(fileio, "read_obj_pose", None)
                if pose is not None:
                    line(f"{name}: read_obj_pose (vertices + face check)", size,
                         best_of(lambda: pose(path, ref), args.repeat))
                k = args.poses
                line(f"{name}: read_poses x{k} (front ends)", size * k,
                     best_of(lambda: common.read_poses([path] * k, ref), 1))
                seq = common.PoseSequence([path] * k, ref)
                line(f"{name}: PoseSequence x{k} (streamed)", size * k,
                     best_of(lambda: common.PoseSequence([path] * k, ref)[0:k], 1))
                del seq, ref
            size = os.path.getsize(pc2)
            frames = fileio.read_pc2_header(pc2).num_samples
            line(f"pc2: read_pc2 ({frames} frames)", size,
                 best_of(lambda: fileio.read_pc2(pc2), args.repeat))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
