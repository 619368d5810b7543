"""The closest-point index of correspondence/closest.py (issue 12: scan-like meshes) against
brute force: slivers next to big triangles, duplicate faces, points on the surface (ties), the
warm start between passes (cached candidate sets) and subset queries."""
import numpy as np

from deformation_transfer.correspondence.closest import (
    SurfaceIndex, closest_points_fast, closest_points_on_triangles)
from deformation_transfer.solver.mesh import triangle_normals
from deformation_transfer.correspondence._shapes import icosphere, blob
from deformation_transfer.tooling.procedural.scanlike import scanlike


def _brute(P, V, F, N=None):
    """(dist (p,), tri (p,)): exact minimum over every non-degenerate triangle, ties to the
    smallest triangle id; tri = -1 / dist = inf where the normal test leaves none."""
    m = F.shape[0]
    Pr = np.repeat(P, m, axis=0)
    t = np.tile(np.arange(m), P.shape[0])
    Q = closest_points_on_triangles(Pr, V[F[t, 0]], V[F[t, 1]], V[F[t, 2]])
    d = np.sqrt(((Pr - Q) ** 2).sum(1)).reshape(P.shape[0], m)
    tn = triangle_normals(V, F)
    d[:, ~np.any(tn != 0, axis=1)] = np.inf                     # zero-area: never answers
    if N is not None:
        d[(N @ tn.T) <= 0] = np.inf
    dmin = d.min(axis=1)
    tri = np.where(np.isfinite(dmin), np.argmax(d == dmin[:, None], axis=1), -1)
    return dmin, tri


def _scan_sphere(seed=0):
    D, F = icosphere(3)
    V = blob(D)
    V2, F2 = scanlike(V, F, seed=seed, duplicates=0.02)      # slivers, big ones, duplicates
    return V2, F2


def test_scanlike_surface_matches_brute_force_with_ties_to_the_smallest_id():
    V, F = _scan_sphere()
    rng = np.random.default_rng(0)
    P = np.vstack([rng.normal(size=(150, 3)) * 1.1,
                   V[rng.integers(0, len(V), 40)],                        # on the surface
                   V[F[:30]].mean(axis=1)])                               # (duplicate) faces
    N = np.vstack([P[:150] + rng.normal(size=(150, 3)) * 0.3, P[150:]])
    idx = SurfaceIndex(V, F)
    for normals in (None, N):
        Q, tri, d = idx.query(P, normals)
        d0, t0 = _brute(P, V, F, normals)
        np.testing.assert_array_equal(tri, t0)
        np.testing.assert_allclose(d, d0, rtol=0, atol=1e-13)
        ok = tri >= 0
        np.testing.assert_allclose(np.linalg.norm(P[ok] - Q[ok], axis=1), d[ok], atol=1e-13)


def test_warm_start_between_passes_changes_no_answer():
    """Points that move a little (and some a lot) between queries: every pass equals a fresh
    index's answer bit for bit and the brute force; a subset query (same positions, fewer
    points) too. The warm passes reuse the cached candidate sets (fewer tree searches)."""
    V, F = _scan_sphere(1)
    rng = np.random.default_rng(2)
    P = rng.normal(size=(200, 3))
    P *= (rng.uniform(0.8, 1.3, 200) / np.linalg.norm(P, axis=1))[:, None]
    N = P.copy()
    warm = SurfaceIndex(V, F)
    tri = None
    for step in (0.0, 1e-3, 1e-2, 0.2, 1e-4, 0.0):
        P = P + rng.normal(size=P.shape) * step
        N = N + rng.normal(size=N.shape) * step
        before = warm.n_neighbours
        Qw, tw, dw = warm.query(P, N, hint=tri)
        Qf, tf, df = SurfaceIndex(V, F).query(P, N)
        np.testing.assert_array_equal(tw, tf)
        np.testing.assert_array_equal(dw, df)
        np.testing.assert_array_equal(Qw, Qf)
        d0, t0 = _brute(P, V, F, N)
        np.testing.assert_array_equal(tw, t0)
        tri = tw
    assert warm.n_neighbours == before           # the last pass did not move: no tree search
    sub = np.arange(0, 200, 3)
    Qs, ts, ds = warm.query(P[sub], None, hint=tri[sub])
    Qf, tf, df = SurfaceIndex(V, F).query(P[sub], None)
    np.testing.assert_array_equal(ts, tf)
    np.testing.assert_array_equal(ds, df)


def test_cached_lower_bounds_over_many_small_passes_change_no_answer():
    """Issue 12: each cached (point, triangle) pair carries a lower bound of its distance (exact
    where evaluated), lowered by each move; a pair beyond the best distance is skipped. Many small
    moves (the bounds decay pass after pass), the normal test switched on and off between passes
    (the bounds are geometric), points jumping onto the surface and a subset query followed by
    the full set again: every pass equals a fresh index's answer and the brute force, and the
    settled passes evaluate fewer pairs than the first warm one."""
    from deformation_transfer.correspondence import closest
    V, F = _scan_sphere(2)
    rng = np.random.default_rng(5)
    P = rng.normal(size=(160, 3))
    P *= (rng.uniform(0.9, 1.1, 160) / np.linalg.norm(P, axis=1))[:, None]
    N = P + rng.normal(size=P.shape) * 0.2
    warm = SurfaceIndex(V, F)
    evaluated = []                                    # pairs evaluated by each warm query
    real = closest.closest_points_fast
    counting_on = [False]

    def counting(Pq, A, B, C):
        if counting_on[0]:
            evaluated[-1] += len(Pq)
        return real(Pq, A, B, C)

    closest.closest_points_fast = counting
    try:
        tri = None
        for k in range(12):
            step = 3e-3 if k < 10 else 0.0
            P = P + rng.normal(size=P.shape) * step
            if k == 6:
                P[:10] = V[F[:10]].mean(axis=1)               # onto the surface: ties
            normals = N if k % 3 != 2 else None
            evaluated.append(0)
            counting_on[0] = True
            Qw, tw, dw = warm.query(P, normals, hint=tri)
            counting_on[0] = False
            Qf, tf, df = SurfaceIndex(V, F).query(P, normals)
            np.testing.assert_array_equal(tw, tf)
            np.testing.assert_array_equal(dw, df)
            np.testing.assert_array_equal(Qw, Qf)
            np.testing.assert_array_equal(tw, _brute(P, V, F, normals)[1])
            tri = tw
            if k == 8:                                        # a subset, then all points again
                sub = np.arange(0, 160, 4)
                ts = warm.query(P[sub], None, hint=tri[sub])[1]
                np.testing.assert_array_equal(ts, _brute(P[sub], V, F)[1])
    finally:
        closest.closest_points_fast = real
    assert evaluated[10] < evaluated[1]               # both with the normal test


def test_fast_evaluation_is_bit_identical_to_the_reference():
    rng = np.random.default_rng(3)
    k = 3000
    P, A, B, C = rng.normal(size=(4, k, 3))
    B[:50] = A[:50]                                             # degenerate triangles
    C[50:100] = A[50:100] + 2.0 * (B[50:100] - A[50:100])
    A[100:150] = B[100:150] = C[100:150]
    P[150:200] = A[150:200]                                     # on a corner
    np.testing.assert_array_equal(closest_points_fast(P, A, B, C),
                                  closest_points_on_triangles(P, A, B, C))
