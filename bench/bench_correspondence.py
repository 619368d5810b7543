"""Correspondence benchmark (issue 3): marker-driven fitting + pairing on procedural creatures
of the thesis's sizes. Prints the whole correspondence time and its parts.

    .venv/bin/python bench/bench_correspondence.py [--repeat N] [--backend auto|multifrontal|superlu|cholespy]
        [--meshes scanlike|procedural] [--thesis-schedule]

--meshes scanlike (default, issue 12): the creatures re-triangulated irregularly and noisily
(procedural/scanlike.py: slivers next to large triangles, varying density, duplicate faces, a thin
tail), at the sizes of the real meshes (cat 7,207 v -> lion 5,000 v; horse 8,431 -> camel 21,887),
so that closest points cost per vertex what they cost on real meshes; "procedural" is the even
triangulation of issue 3. The default fit settles (FitSettings.settle); --thesis-schedule stops
after the fixed schedule.

Prints the best of --repeat runs (default 3; the machine is shared). "factor" of
iteration 0 is the multifrontal symbolic analysis (done once per fit: SuperLU's minimum degree
ordering, the elimination tree, column counts and the fronts' structures) plus that step's
numeric factorization.

Targets on the 2-core development machine: horse (8,400 v / 16,800 t) -> camel
(22,000 / 44,000) <= 3 s; cat (7,200 / 14,400) -> lion (5,000 / 10,000) <= 1.5 s.
"""
import argparse
import time

import numpy as np

from deformation_transfer.correspondence import FitSettings, fit_correspondence
from deformation_transfer.tooling.procedural import make_creature, marker_pairs

CASES = [
    ("horse->camel", ("horse", 16800, 8431), ("camel", 44000, 21887), 3.0),
    ("cat->lion", ("cat", 14400, 7207), ("lion", 10000, 5000), 1.5),
]
PLACEMENT = dict(scale=1.3, rotation_z=20.0, location=(0.5, 0.2, 0.0))


def case_meshes(src, tgt, meshes="scanlike"):
    """((Vs, Fs), (Vt, Ft), markers) of a benchmark case (also used by bench_blender_fit.py)."""
    if meshes == "scanlike":
        from deformation_transfer.tooling.procedural.scanlike import scanlike_creature
        a, Vs, Fs = scanlike_creature(src[0], src[2], seed=0)
        b, Vt, Ft = scanlike_creature(tgt[0], tgt[2], seed=1, **PLACEMENT)
    else:
        a = make_creature(src[0], target_triangles=src[1], seed=0)
        b = make_creature(tgt[0], target_triangles=tgt[1], seed=1, triangulation="random",
                          **PLACEMENT)
        Vs, Fs, Vt, Ft = a.vertices, a.triangles, b.vertices, b.triangles
    return (Vs, Fs), (Vt, Ft), marker_pairs(a, b)


def run_case(name, src, tgt, target_s, repeat, backend, meshes="scanlike", settle=True):
    (Vs, Fs), (Vt, Ft), M = case_meshes(src, tgt, meshes)

    class a:  # noqa: N801  (the old names below)
        vertices, triangles = Vs, Fs

    class b:  # noqa: N801
        vertices, triangles = Vt, Ft
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        c = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M,
                               FitSettings(backend=backend, settle=settle))
        wall = time.perf_counter() - t0
        if best is None or wall < best[0]:
            best = (wall, c)
    wall, c = best
    t = c.timings
    iters = sorted(k for k in t if k.startswith("iteration_"))
    print(f"{name} ({meshes}): source {len(a.vertices)} v / {len(a.triangles)} t, target "
          f"{len(b.vertices)} v / {len(b.triangles)} t, {len(M)} markers, fitted={c.fitted}, "
          f"unknowns={c.stats['n_unknowns']}")
    print(f"  total {wall:.3f} s (target <= {target_s} s: {'OK' if wall <= target_s else 'MISSED'})")
    print(f"  setup: validate {t['validate']:.3f}  align {t['align']:.3f}  build {t['build']:.3f}  "
          f"surface index {t['surface_index']:.3f}")
    for k in iters:
        i = k.split("_")[1]
        print(f"  iteration {i}: {t[k]:.3f} s (closest points {t['closest_points_' + i]:.3f}, "
              f"factor {t['factor_' + i]:.3f}, solve {t['solve_' + i]:.3f})")
    settles = sorted(k for k in t if k.startswith("settle_") and k.split("_")[1].isdigit())
    for k in settles:
        i = k.split("_")[1]
        print(f"  settle pass {i}: {t[k]:.3f} s (closest points {t['settle_closest_points_' + i]:.3f}, "
              f"factor {t['settle_factor_' + i]:.3f}, solve {t['settle_solve_' + i]:.3f})")
    cps = [v for k, v in t.items() if (k.startswith("closest_points_") or k.startswith("settle_closest"))
           and v > 0]
    n_q = len(c.fitted_vertices)
    print(f"  closest points total {t['closest_points']:.3f}  pairing {t['pairing']:.3f}  "
          f"stats {t['stats']:.3f}; per pass {np.mean(cps):.3f} s = {np.mean(cps) * 5000 / n_q:.3f} s "
          f"per 5,000 fitted vertices; settle passes {c.stats.get('settle_passes', 0)}")
    s = c.stats
    print(f"  coverage: target paired {s['target_paired_fraction']:.2%}, source paired "
          f"{s['source_paired_fraction']:.2%}, {s['n_pairs']} pairs; distance mean "
          f"{s['mean_distance_relative']:.4%} / max {s['max_distance_relative']:.3%} of the diagonal")
    return wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--backend", default="auto",
                    choices=("auto", "multifrontal", "superlu", "cholespy"))
    ap.add_argument("--case", default=None, help="run only the case with this name")
    ap.add_argument("--meshes", default="scanlike", choices=("scanlike", "procedural"))
    ap.add_argument("--thesis-schedule", action="store_true", help="no settling passes")
    args = ap.parse_args()
    for name, src, tgt, target_s in CASES:
        if args.case and args.case != name:
            continue
        run_case(name, src, tgt, target_s, args.repeat, args.backend, args.meshes,
                 not args.thesis_schedule)


if __name__ == "__main__":
    main()
