"""Closest points on triangles / surfaces against brute force (correspondence.geometry)."""
import numpy as np
import pytest

from deformation_transfer.correspondence import closest_points, SurfaceIndex
from deformation_transfer.correspondence.geometry import closest_points_on_triangles
from deformation_transfer.solver.mesh import triangle_normals, vertex_normals
from deformation_transfer.correspondence._shapes import icosphere, uv_sphere, blob


def _sampled_min_distance(P, A, B, C, n=60):
    """Independent truth: min distance over a dense barycentric grid (an upper bound that
    converges to the exact distance)."""
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    u, v = i[keep] / n, j[keep] / n
    S = A[:, None] + (B - A)[:, None] * u[None, :, None] + (C - A)[:, None] * v[None, :, None]
    return np.sqrt(((S - P[:, None]) ** 2).sum(-1)).min(axis=1), (1.5 / n) * np.linalg.norm(
        np.stack([B - A, C - A], 1), axis=2).max(1)


def test_point_triangle_matches_dense_sampling_in_every_region():
    rng = np.random.default_rng(1)
    k = 400
    A, B, C = rng.normal(size=(3, k, 3))
    P = rng.normal(size=(k, 3)) * 2.0
    Q = closest_points_on_triangles(P, A, B, C)
    d = np.linalg.norm(P - Q, axis=1)
    ds, tol = _sampled_min_distance(P, A, B, C)
    assert np.all(d <= ds + 1e-12)              # never worse than any sample
    assert np.all(ds - d <= tol)                # and as good as the grid can resolve
    # Q lies on the triangle: barycentric coordinates in [0, 1]
    M = np.stack([B - A, C - A], axis=2)
    uv = np.linalg.lstsq(M[0], (Q - A)[0], rcond=None)[0]
    assert uv.min() >= -1e-9 and uv.sum() <= 1 + 1e-9


def test_point_triangle_degenerate_is_finite_and_on_segment():
    A = np.array([[0.0, 0, 0], [0, 0, 0]])
    B = np.array([[1.0, 0, 0], [0, 0, 0]])
    C = np.array([[2.0, 0, 0], [0, 0, 0]])       # collinear, and a point triangle
    P = np.array([[0.5, 1.0, 0], [1.0, 1.0, 1.0]])
    Q = closest_points_on_triangles(P, A, B, C)
    assert np.all(np.isfinite(Q))
    np.testing.assert_allclose(Q, [[0.5, 0, 0], [0, 0, 0]], atol=1e-12)


def _brute(P, V, F, N=None):
    m = F.shape[0]
    Pr = np.repeat(P, m, axis=0)
    t = np.tile(np.arange(m), P.shape[0])
    Q = closest_points_on_triangles(Pr, V[F[t, 0]], V[F[t, 1]], V[F[t, 2]])
    d = np.linalg.norm(Pr - Q, axis=1).reshape(P.shape[0], m)
    if N is not None:
        tn = triangle_normals(V, F)
        d[(N @ tn.T) <= 0] = np.inf
    return d.min(axis=1)


def test_surface_index_exact_against_brute_force_with_mixed_triangle_sizes():
    D, F = uv_sphere(10, 16)                    # poles: thin triangles; equator: big ones
    V = blob(D)
    # add a huge triangle far away so the size bound matters
    V = np.vstack([V, [[5, 0, 0], [5, 4, 0], [5, 0, 4]]])
    F = np.vstack([F, [[V.shape[0] - 3, V.shape[0] - 2, V.shape[0] - 1]]])
    rng = np.random.default_rng(0)
    P = rng.uniform(-3, 6, size=(300, 3))
    idx = SurfaceIndex(V, F)
    Q, tri, d = idx.query(P)
    np.testing.assert_allclose(d, _brute(P, V, F), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(P - Q, axis=1), d, atol=1e-12)
    assert np.all(tri >= 0)


def test_closest_points_with_normal_test_against_brute_force():
    D, F = icosphere(2)
    V = blob(D)
    rng = np.random.default_rng(2)
    P = rng.normal(size=(200, 3)) * 1.2
    N = rng.normal(size=(200, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    Q, tri, d = closest_points(P, V, F, normals=N)
    truth = _brute(P, V, F, N)
    np.testing.assert_allclose(d, truth, atol=1e-12)
    tn = triangle_normals(V, F)
    assert np.all(np.einsum("ij,ij->i", tn[tri], N) > 0)


def test_no_valid_triangle_gives_minus_one_and_no_nan():
    # a single flat square facing +z; query normals facing -z: nothing is valid
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    P = np.array([[0.5, 0.5, 1.0], [2, 2, 2.0]])
    N = np.array([[0, 0, -1.0], [0, 0, 1.0]])
    Q, tri, d = closest_points(P, V, F, normals=N)
    assert tri[0] == -1 and np.isinf(d[0]) and np.all(np.isfinite(Q))
    assert tri[1] >= 0
    np.testing.assert_allclose(Q[1], [1, 1, 0], atol=1e-12)


def test_vertex_normals_of_sphere_point_outwards():
    V, F = icosphere(2)
    n = vertex_normals(V, F)
    assert np.all(np.einsum("ij,ij->i", n, V) > 0.99)


def test_hint_does_not_change_the_answer():
    D, F = icosphere(3)
    V = blob(D)
    rng = np.random.default_rng(5)
    P = rng.normal(size=(300, 3)) * 1.1
    N = rng.normal(size=(300, 3))
    idx = SurfaceIndex(V, F)
    _, t0, d0 = idx.query(P, N)
    hint = rng.integers(-1, len(F), size=300)          # random, mostly poor hints
    _, t1, d1 = idx.query(P, N, hint=hint)
    np.testing.assert_allclose(d1, d0, atol=1e-13)
    _, t2, d2 = idx.query(P, N, hint=t0)
    np.testing.assert_allclose(d2, d0, atol=1e-13)


def test_zero_or_nonfinite_normals_get_no_point_and_no_query():
    D, F = icosphere(3)
    V = blob(D)
    idx = SurfaceIndex(V, F)
    rng = np.random.default_rng(4)
    P = rng.normal(size=(40, 3)) * 0.5
    N = np.zeros_like(P)
    N[10] = [np.nan, 0.0, 1.0]
    N[11] = [np.inf, 0.0, 0.0]
    Q, tri, dist = idx.query(P, N)
    assert np.all(tri == -1) and np.all(np.isinf(dist)) and np.array_equal(Q, P)
    assert idx.n_tree_queries == 0 and idx.n_neighbours == 0
    # with a hint too, and mixed with valid normals: the valid ones match the brute force
    N[:20] = rng.normal(size=(20, 3))
    N[10] = [np.nan, 0.0, 1.0]
    Q2, tri2, d2 = idx.query(P, N, hint=np.zeros(len(P), dtype=np.int64))
    assert np.all(tri2[20:] == -1) and tri2[10] == -1
    ok = np.setdiff1d(np.arange(20), [10])
    Qb, tb, db = closest_points(P[ok], V, F, normals=N[ok])
    np.testing.assert_allclose(d2[ok], db, atol=1e-12)


def test_k_growth_is_capped_when_no_triangle_is_compatible():
    """A point whose normal agrees with no triangle gives up after max_k samples (instead
    of querying every sample); with a large enough max_k the answer is the exact one."""
    # many small upward triangles (a grid), queried with a downward normal: none qualifies
    n = 40
    g = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    V = np.c_[g / n, np.zeros(len(g))]
    a = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    F = np.vstack([np.c_[a, a + n + 1, a + 1], np.c_[a + 1, a + n + 1, a + n + 2]])
    idx = SurfaceIndex(V, F)
    assert idx.n_samples > 512
    P = np.array([[0.5, 0.5, 0.1]])
    _, tri, _ = idx.query(P, np.array([[0.0, 0.0, -1.0]]), max_k=128)
    assert tri[0] == -1
    assert idx.n_neighbours <= 8 + 32 + 128
    # an upward normal finds the point below it
    Q, tri, d = idx.query(P, np.array([[0.0, 0.0, 1.0]]), max_k=128)
    assert tri[0] >= 0 and abs(d[0] - 0.1) < 1e-12


def test_small_memory_blocks_and_far_points_stay_exact(monkeypatch):
    """Memory is bounded by blocks of (point, sample) entries (issue 14): with tiny blocks,
    points far from a fine surface (many samples inside their search radius, k grown
    several times) still get the brute-force distance, and the triangle is canonical (ties:
    the smallest id), so hints or block sizes never change the answer."""
    D, F = icosphere(3)
    V = blob(D)
    rng = np.random.default_rng(7)
    P = rng.normal(size=(120, 3))
    P *= (rng.uniform(1.2, 3.0, size=120) / np.linalg.norm(P, axis=1))[:, None]
    P[:3] = 0.0                                        # equidistant from many triangles
    N = P + rng.normal(size=P.shape) * 0.3
    idx = SurfaceIndex(V, F)
    Q0, t0, d0 = idx.query(P, N)
    monkeypatch.setattr(SurfaceIndex, "_BLOCK", 40)
    idx2 = SurfaceIndex(V, F)
    Q1, t1, d1 = idx2.query(P, N, hint=np.roll(t0, 5))
    np.testing.assert_allclose(d0, _brute(P, V, F, N), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(d1, d0)
    np.testing.assert_array_equal(t1, t0)
    np.testing.assert_array_equal(Q1, Q0)
    assert idx2.n_tree_queries > idx.n_tree_queries     # the blocks really were small
