"""Marker-driven fitting (thesis ch. 3): accuracy, identity, markers, robustness, errors."""

import numpy as np
import pytest

from deformation_transfer.correspondence import (
    FitSettings, fit_correspondence, closest_points, MarkerError, CorrespondenceError,
    Correspondence)
from deformation_transfer.correspondence.fitting import similarity_from_markers
from deformation_transfer.correspondence.geometry import vertex_normals
from deformation_transfer.correspondence._shapes import blob_pair, icosphere, blob
from deformation_transfer.tooling.procedural import make_creature, marker_pairs


def _diag(V):
    return float(np.linalg.norm(V.max(0) - V.min(0)))


@pytest.fixture(scope="module")
def horses():
    a = make_creature("horse", target_triangles=1800, seed=1, triangulation="alternate")
    b = make_creature("horse", target_triangles=4200, seed=5, triangulation="random",
                      scale=2.5, rotation_z=35.0, location=(3.0, -2.0, 1.0))
    return a, b, marker_pairs(a, b)


def _smooth_normal_offset(V, F, amount):
    """V displaced along its vertex normals by a low-frequency field (one half-wave of
    cos along x) of amplitude ``amount`` x its bounding-box diagonal."""
    lo, hi = V.min(0), V.max(0)
    u = (V[:, 0] - lo[0]) / (hi[0] - lo[0])
    return V + (amount * _diag(V) * np.cos(np.pi * u))[:, None] * vertex_normals(V, F)


@pytest.mark.parametrize("fitted", ["source", "target"])
def test_creature_resolutions_fit_either_way(horses, fitted):
    """The fitted mesh's reference is pushed off the shared shape (smooth 1.5% normal
    offset, markers included), so the fit has real work: before > 0.5% of the diagonal,
    markers alone (no E_C) still > 0.5%, the full schedule < 0.5%."""
    a, b, _ = horses
    M = marker_pairs(a, b, count=20)
    Vs, Vt = a.vertices, b.vertices
    if fitted == "source":
        Vs = _smooth_normal_offset(Vs, a.triangles, 0.015)
        Vf, fcol, other_V, other_F = Vs, 0, b.vertices, b.triangles
    else:
        Vt = _smooth_normal_offset(Vt, b.triangles, 0.015)
        Vf, fcol, other_V, other_F = Vt, 1, a.vertices, a.triangles
    dg = _diag(other_V)
    s, R, t = similarity_from_markers(Vf[M[:, fcol]], other_V[M[:, 1 - fcol]])
    _, _, d0 = closest_points(s * Vf @ R.T + t, other_V, other_F)
    assert d0.mean() > 0.005 * dg                       # "before", as placed by the markers
    c0 = fit_correspondence(Vs, a.triangles, Vt, b.triangles, M,
                            FitSettings(fitted=fitted, w_closest=(0.0,)))
    _, _, dm = closest_points(c0.fitted_vertices, other_V, other_F)
    assert dm.mean() > 0.005 * dg                       # markers alone do not do it
    c = fit_correspondence(Vs, a.triangles, Vt, b.triangles, M, FitSettings(fitted=fitted))
    assert c.fitted == fitted
    # independent distance check of the fitted vertices to the other surface
    _, _, d = closest_points(c.fitted_vertices, other_V, other_F)
    assert d.mean() < 0.005 * dg
    assert abs(c.stats["mean_distance"] - d.mean()) <= 1e-9 * dg
    assert c.stats["target_paired_fraction"] >= 0.98
    assert c.stats["source_paired_fraction"] >= 0.9
    assert np.all(np.isfinite(c.fitted_vertices))


def test_motion_scale_is_the_marker_size_ratio(horses):
    a, b, M = horses                                    # b is a scaled 2.5, rotated, moved
    for fitted in ("source", "target"):
        for align in (True, False):
            c = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M,
                                   FitSettings(fitted=fitted, align=align, w_closest=(0.0, 1.0)))
            assert abs(c.motion_scale - 2.5) < 1e-9
            assert isinstance(c.motion_scale, float)
    back = fit_correspondence(b.vertices, b.triangles, a.vertices, a.triangles, M[:, ::-1],
                              FitSettings(w_closest=(0.0,)))
    assert abs(back.motion_scale - 0.4) < 1e-9
    one = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M[:1],
                             FitSettings(w_closest=(0.0,), orient=False))
    assert one.motion_scale == 1.0                       # fewer than 2 markers
    assert Correspondence.identity(a.vertices, a.triangles).motion_scale == 1.0


def test_loose_vertices_cost_no_search_and_change_nothing_else(horses, monkeypatch):
    """50 loose vertices (inside the bounding box) in the fitted mesh: no extra closest-point
    work, the same fit for the other vertices, and the statistics leave them out."""
    from deformation_transfer.correspondence import fitting
    made = []

    class Counting(fitting.SurfaceIndex):
        def __init__(self, *args):
            super().__init__(*args)
            made.append(self)
    monkeypatch.setattr(fitting, "SurfaceIndex", Counting)
    a, b, M = horses
    rng = np.random.default_rng(3)
    lo, hi = a.vertices.min(0), a.vertices.max(0)
    Va = np.vstack([a.vertices, lo + rng.random((50, 3)) * (hi - lo)])
    st = FitSettings(fitted="source")
    queried = []                                         # points handed to each query

    def counting_query(self, P, *args, **kwargs):
        queried.append((self, len(P)))
        return original_query(self, P, *args, **kwargs)
    original_query = Counting.query
    monkeypatch.setattr(Counting, "query", counting_query)
    base = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M, st)
    c = fit_correspondence(Va, a.triangles, b.vertices, b.triangles, M, st)
    # work is counted, not timed (issue 10 case 16: wall time is not a correctness check):
    # the loose vertices are handed to the closest-point queries of the fit (its normal test
    # turns them away before the tree) but never to the tree, and not to the final measurement
    n0, n1 = made[0].n_neighbours, made[1].n_neighbours
    assert n1 <= 1.05 * n0                               # loose vertices are never searched
    assert made[1].n_tree_queries <= made[0].n_tree_queries + 2
    sizes0 = [k for s, k in queried if s is made[0]]
    sizes1 = [k for s, k in queried if s is made[1]]
    assert len(sizes1) == len(sizes0)                    # the same schedule of queries
    assert sizes1[-1] == sizes0[-1]                      # the measurement leaves them out
    print(f"\nclosest-point work: tree queries {made[0].n_tree_queries} -> "
          f"{made[1].n_tree_queries}, neighbours {n0} -> {n1}, points {sizes0} -> {sizes1}")
    n = len(a.vertices)
    np.testing.assert_allclose(c.fitted_vertices[:n], base.fitted_vertices, atol=1e-7 * _diag(b.vertices))
    np.testing.assert_allclose(c.fitted_vertices[n:], Va[n:] * 2.5 @ _rz(35.0).T + [3.0, -2.0, 1.0],
                               atol=1e-6 * _diag(b.vertices))   # loose: only placed
    # the same pairs up to nearest-centroid ties flipped by rounding (symmetric creature)
    key = lambda P: set(map(tuple, P.tolist()))
    assert len(key(c.pairs) ^ key(base.pairs)) <= 0.005 * len(base.pairs)
    assert c.stats["target_paired_fraction"] == base.stats["target_paired_fraction"]
    assert c.stats["n_without_closest_point"] == base.stats["n_without_closest_point"] + 50
    assert c.stats["n_measured_vertices"] == n
    for key in ("mean_distance", "max_distance"):
        assert abs(c.stats[key] - base.stats[key]) <= 1e-7 * _diag(b.vertices)


def _rz(deg):
    r = np.radians(deg)
    return np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1.0]])


def test_blob_different_triangulation_scale_placement_both_ways():
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=3, n_lat=20, n_lon=40, n_markers=14)
    for fitted in ("source", "target"):
        c = fit_correspondence(Vs, Fs, Vt, Ft, M, FitSettings(fitted=fitted))
        other = Vt if fitted == "source" else Vs
        assert c.stats["mean_distance"] < 0.005 * _diag(other)
        assert c.stats["target_paired_fraction"] >= 0.98
        # markers are hard constraints: fitted marker vertices sit on their partners
        fcol, ocol = (0, 1) if fitted == "source" else (1, 0)
        np.testing.assert_allclose(c.fitted_vertices[M[:, fcol]], other[M[:, ocol]],
                                   atol=1e-9 * _diag(other))


def test_auto_fits_the_mesh_with_fewer_triangles():
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=2, n_lat=16, n_lon=32, n_markers=10)
    assert Fs.shape[0] < Ft.shape[0]
    assert fit_correspondence(Vs, Fs, Vt, Ft, M).fitted == "source"
    assert fit_correspondence(Vt, Ft, Vs, Fs, M[:, ::-1]).fitted == "target"


def test_identical_mesh_gives_itself_and_identity_pairs():
    D, F = icosphere(3)
    V = blob(D) * 3.0 + [1.0, 2.0, 3.0]
    M = np.array([[0, 0], [7, 7], [100, 100], [333, 333], [600, 600]])
    c = fit_correspondence(V, F, V, F, M)
    np.testing.assert_allclose(c.fitted_vertices, V, atol=1e-9 * _diag(V))
    np.testing.assert_array_equal(c.pairs, np.stack([np.arange(len(F))] * 2, 1))
    assert c.stats["max_distance"] < 1e-9 * _diag(V)


def test_markers_unsorted_repeated_and_conflicts():
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=2, n_lat=16, n_lon=32, n_markers=10)
    base = fit_correspondence(Vs, Fs, Vt, Ft, M)
    shuffled = np.vstack([M[::-1], M[:3]])
    again = fit_correspondence(Vs, Fs, Vt, Ft, shuffled)
    np.testing.assert_allclose(again.fitted_vertices, base.fitted_vertices, atol=1e-12)
    np.testing.assert_array_equal(again.pairs, base.pairs)
    assert again.stats["n_markers"] == len(M)
    conflict = np.vstack([M, [[M[0, 0], (M[0, 1] + 5) % len(Vt)]]])
    with pytest.raises(MarkerError, match="conflicting"):
        fit_correspondence(Vs, Fs, Vt, Ft, conflict, FitSettings(fitted="source"))
    # the same source vertex with two target partners is fine when the target is fitted
    c = fit_correspondence(Vs, Fs, Vt, Ft, conflict, FitSettings(fitted="target"))
    assert np.all(np.isfinite(c.fitted_vertices))


@pytest.mark.parametrize("bad, msg", [
    (np.array([[0, 10 ** 6]]), "out of range"),
    (np.array([[-1, 0]]), "out of range"),
    (np.zeros((0, 2), int), "no marker"),
    (np.array([0, 1, 2]), "shape"),
    (np.array([[0.5, 1.0]]), "integer"),
])
def test_bad_markers_raise_clear_errors(bad, msg):
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=1, n_lat=8, n_lon=16, n_markers=4)
    with pytest.raises(MarkerError, match=msg):
        fit_correspondence(Vs, Fs, Vt, Ft, bad)


def test_bad_meshes_and_settings():
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=1, n_lat=8, n_lon=16, n_markers=4)
    Vbad = Vs.copy()
    Vbad[3, 1] = np.nan
    with pytest.raises(CorrespondenceError, match="NaN"):
        fit_correspondence(Vbad, Fs, Vt, Ft, M)
    with pytest.raises(CorrespondenceError, match="out of range"):
        fit_correspondence(Vs, Fs + 1000, Vt, Ft, M)
    for kw in ({"fitted": "both"}, {"w_closest": ()}, {"w_smooth": -1.0},
               {"backend": "magic"}, {"w_closest": (0.0, float("inf"))}):
        with pytest.raises(CorrespondenceError):
            fit_correspondence(Vs, Fs, Vt, Ft, M, FitSettings(**kw))


def test_progress_is_reported_and_its_exception_propagates():
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=1, n_lat=8, n_lon=16, n_markers=6)
    seen = []
    fit_correspondence(Vs, Fs, Vt, Ft, M, progress=lambda f, msg: seen.append((f, msg)))
    fr = [f for f, _ in seen]
    assert fr[0] == 0.0 and fr[-1] == 1.0 and fr == sorted(fr) and len(fr) >= 7

    class Cancelled(Exception):
        pass

    def cancel(f, msg):
        if f > 0.3:
            raise Cancelled()
    with pytest.raises(Cancelled):
        fit_correspondence(Vs, Fs, Vt, Ft, M, progress=cancel)


def test_components_holes_degenerate_and_loose_vertices_stay_finite():
    D, F = icosphere(2)
    V1 = blob(D)
    V2 = D * 0.3 + [3.0, 0, 0]                       # a second component (no markers on it)
    V = np.vstack([V1, V2, [[9.0, 9.0, 9.0]]])       # plus a loose vertex
    F2 = F + len(V1)
    Fs = np.vstack([F[5:], F2])                      # holes: drop 5 triangles
    Fs = np.vstack([Fs, [[0, 0, 1]], [[2, 3, 3]]])   # degenerate triangles
    Vt = V * 1.7 + [0.5, 0.1, -0.2]
    Ft = np.vstack([F, F2])
    M = np.array([[i, i] for i in (0, 10, 40, 100, 150)])
    for fitted in ("source", "target"):
        c = fit_correspondence(V, Fs, Vt, Ft, M, FitSettings(fitted=fitted))
        assert np.all(np.isfinite(c.fitted_vertices))
        assert all(np.isfinite(v) for v in c.stats.values())
        assert c.pairs.min() >= 0 and c.pairs[:, 0].max() < len(Fs) and c.pairs[:, 1].max() < len(Ft)
        # degenerate source triangles are never paired
        assert not np.isin(c.pairs[:, 0], [len(Fs) - 2, len(Fs) - 1]).any()


@pytest.mark.parametrize("backend", ["multifrontal", "cholespy"])
def test_backends_agree(backend):
    if backend == "cholespy":
        pytest.importorskip("cholespy")
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=2, n_lat=16, n_lon=32, n_markers=10)
    a = fit_correspondence(Vs, Fs, Vt, Ft, M, FitSettings(backend="superlu"))
    b = fit_correspondence(Vs, Fs, Vt, Ft, M, FitSettings(backend=backend))
    np.testing.assert_allclose(a.fitted_vertices, b.fitted_vertices, atol=1e-7 * _diag(Vt))
    np.testing.assert_array_equal(a.pairs, b.pairs)


def test_all_degenerate_fitted_mesh_is_a_clear_error():
    Vs, Fs, Vt, Ft, M, _ = blob_pair(level=1, n_lat=8, n_lon=16, n_markers=4)
    flat = np.zeros_like(Vs)
    flat[:, 0] = np.arange(len(Vs))                  # all vertices on a line
    with pytest.raises(CorrespondenceError, match="degenerate"):
        fit_correspondence(flat, Fs, Vt, Ft, M, FitSettings(fitted="source"))
