"""Animation-editing benchmark (issue 5): a 100-frame walk of a procedural elephant of about
42,000 vertices / 84,000 triangles (the thesis's elephant), with one edited frame and with three
edited keyframes. Prints setup (gradients, edit / R, build, factor) and per-frame time.

Targets (2-core machine): setup <= 1 s and <= 10 ms per frame in both cases.
Run:  .venv/bin/python bench/bench_editing.py [--frames 100] [--triangles 84000] [--backend auto]
      [--global-edit]   (also time an edit that moves every vertex: the worst case of the folded path)
"""
import argparse
import time

import numpy as np

from deformation_transfer.editing import EditPropagator
from deformation_transfer.tooling.procedural import bump, make_creature, vertex_normals
from deformation_transfer.tooling.procedural.animation import skin, walk_cycle


def _line(name, ep, k, wall_setup, wall_prop):
    t = ep.timings
    print(f"{name:<28} n={len(ep.reference)} m={len(ep.triangles)} edited_tris={len(ep.subset):6d} "
          f"[{ep.formulation}, {ep.backend}]  setup {wall_setup:.3f} s (gradients {t['gradients']:.3f}, "
          f"edit {t['edit']:.3f}, build {t['build']:.3f}, factor {t['factor']:.3f})  per frame "
          f"{1000 * wall_prop / k:.2f} ms (rhs {1000 * t['rhs'] / k:.2f}, solve {1000 * t['solve'] / k:.2f}, "
          f"place {1000 * t['place'] / k:.2f})", flush=True)


def run_case(name, P, F, X, edits, backend):
    t0 = time.perf_counter()
    ep = EditPropagator(P, F, X, edits, backend=backend)
    t1 = time.perf_counter()
    Y = ep.propagate()
    t2 = time.perf_counter()
    assert np.isfinite(Y).all()
    _line(name, ep, len(X), t1 - t0, t2 - t1)
    return Y


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--triangles", type=int, default=84000)
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--global-edit", action="store_true")
    a = ap.parse_args()
    c = make_creature("elephant", a.triangles)
    X = skin(c, walk_cycle(c, a.frames, cycles=2.0))
    P, F, d = c.vertices, c.triangles, c.diagonal
    apex = c.landmarks["back"]
    k = a.frames
    print(f"elephant: {len(P)} vertices, {len(F)} triangles, {k} frames", flush=True)
    x = k // 2
    run_case("one edit (bump on back)", P, F, X, {x: bump(X[x], F, apex, 0.03 * d, 0.08 * d)}, a.backend)
    keys = [k // 10, k // 2, k - k // 10]
    edits = {y: bump(X[y], F, apex, h * d, 0.08 * d) for y, h in zip(keys, (0.02, 0.05, 0.03))}
    run_case("three keyframed edits", P, F, X, edits, a.backend)
    if a.global_edit:
        def inflate(y, s):
            return X[y] + s * d * vertex_normals(X[y], F)
        run_case("one global edit", P, F, X, {x: inflate(x, 0.01)}, a.backend)
        run_case("three global keyframed edits", P, F, X, {y: inflate(y, s) for y, s in
                                                           zip(keys, (0.005, 0.01, 0.02))}, a.backend)


if __name__ == "__main__":
    main()
