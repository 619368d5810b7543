"""Solver benchmark (issue 2): build+factor and per-frame time, reduced vs full system, per backend.

Targets are procedural creatures of the thesis's lion (5k vertices / 10k triangles) and camel
(22k / 44k) sizes, sources a cat (7.2k / 14.4k) and a horse (8.4k / 16.8k) walking; each target
triangle is paired with its 1-3 nearest source triangles (a realistic many-to-many density).
``--torus`` uses tori instead (genus 1: more fill-in, a harder case for the factorization).
Prints one line per case; run:  .venv/bin/python bench/bench_solver.py [--frames 48] [--no-full]
"""
import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from deformation_transfer.solver import (FullTransferSolver, TransferSolver, cholespy_available,
                                         resolve_backend, triangle_centroids)


def torus(nu, nv, R=1.0, r=0.35, flip=False):
    """Torus grid mesh: (nu*nv, 3) vertices, (2*nu*nv, 3) triangles."""
    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(0, 2 * np.pi, nv, endpoint=False)
    U, W = np.meshgrid(u, v, indexing="ij")
    V = np.stack([(R + r * np.cos(W)) * np.cos(U), (R + r * np.cos(W)) * np.sin(U), r * np.sin(W)], -1)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    if flip:
        F = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    else:
        F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return V.reshape(-1, 3), F


def animate(V, k):
    """A wave travelling round the torus plus a global drift: (k, n, 3)."""
    t = np.arange(k)[:, None]
    ang = np.arctan2(V[:, 1], V[:, 0])[None]
    bump = 0.08 * np.sin(3 * ang - 0.4 * t)
    out = V[None] * (1 + bump)[..., None]
    out[..., 2] += 0.1 * np.cos(2 * ang - 0.3 * t)
    out += np.stack([0.05 * t[:, 0], np.zeros(k), np.zeros(k)], -1)[:, None]
    return out


def pairs_by_nearest(Vs, Fs, Vt, Ft, rng):
    """Each target triangle paired with its 1-3 nearest source triangles (by centroid)."""
    tree = cKDTree(triangle_centroids(Vs, Fs))
    _, idx = tree.query(triangle_centroids(Vt, Ft), k=3)
    kk = rng.integers(1, 4, size=len(Ft))
    mask = np.arange(3)[None] < kk[:, None]
    t = np.repeat(np.arange(len(Ft))[:, None], 3, 1)
    return np.stack([idx[mask], t[mask]], 1)


def creature_case(target_kind, target_tris, source_kind, source_tris, frames):
    from deformation_transfer.tooling.procedural import make_creature, skin, walk_cycle
    tgt = make_creature(target_kind, target_triangles=target_tris, seed=1, triangulation="random")
    src = make_creature(source_kind, target_triangles=source_tris, seed=2)
    return tgt.vertices, tgt.triangles, src.vertices, src.triangles, skin(src, walk_cycle(src, frames))


def bench_case(name, case, frames, backends, full, reps=3):
    Vt, Ft, Vs, Fs, Xs = case
    rng = np.random.default_rng(0)
    pairs = pairs_by_nearest(Vs, Fs, Vt, Ft, rng)
    for cls, label in [(TransferSolver, "reduced")] + ([(FullTransferSolver, "full")] if full else []):
        for backend in backends:
            best_build, best_frame = np.inf, np.inf
            for _ in range(reps if cls is TransferSolver else 1):
                t0 = time.perf_counter()
                solver = cls(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs, backend=backend)
                solver._prepare_source_rhs()
                t1 = time.perf_counter()
                X = solver.transfer(Xs)
                t2 = time.perf_counter()
                best_build, best_frame = min(best_build, t1 - t0), min(best_frame, (t2 - t1) / frames)
            assert np.isfinite(X).all()
            print(f"{name}: target {len(Vt)} v / {len(Ft)} t, source {len(Vs)} v, {len(pairs)} pairs, "
                  f"{label} system {solver.system_size} unknowns, backend {solver.backend}"
                  f"{' (default)' if backend == resolve_backend('auto') else ''}: "
                  f"build+factor {best_build:.3f} s, per frame {1e3 * best_frame:.2f} ms ({frames}-frame batch)",
                  flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--no-full", action="store_true", help="skip the slow full (n+m) system")
    ap.add_argument("--sizes", default="lion,camel")
    ap.add_argument("--torus", action="store_true", help="tori instead of creatures")
    args = ap.parse_args(argv)
    backends = ["superlu"] + (["cholespy"] if cholespy_available() else [])
    for name in args.sizes.split(","):
        if args.torus:
            tgt, src = {"lion": ((100, 50), (84, 50)), "camel": ((200, 110), (120, 70))}[name]
            Vt, Ft = torus(*tgt, flip=True)
            Vs, Fs = torus(*src)
            case = (Vt, Ft, Vs, Fs, animate(Vs, args.frames))
        else:
            case = {"lion": lambda: creature_case("lion", 10000, "cat", 14400, args.frames),
                    "camel": lambda: creature_case("camel", 44000, "horse", 16800, args.frames)}[name]()
        bench_case(name, case, args.frames, backends, not args.no_full)


if __name__ == "__main__":
    main()
