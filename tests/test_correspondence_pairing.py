"""Triangle pairing (centroid distance + normal test, both ways) against brute force."""
import numpy as np

from deformation_transfer.correspondence import pair_triangles
from deformation_transfer.solver.mesh import triangle_normals
from deformation_transfer.correspondence._shapes import icosphere, uv_sphere, blob


def _brute_nearest(Cq, Nq, Cr, Nr, radius):
    d = np.linalg.norm(Cq[:, None] - Cr[None], axis=2)
    d[(Nq @ Nr.T) <= 0] = np.inf
    d[d >= radius] = np.inf
    j = d.argmin(axis=1)
    j[~np.isfinite(d[np.arange(len(Cq)), j])] = -1
    return j


def test_pairs_are_the_union_of_nearest_compatible_both_ways():
    Ds, Fs = icosphere(2)
    Dt, Ft = uv_sphere(12, 24)
    Vs, Vt = blob(Ds), blob(Dt) * 1.02
    # flip a band of target triangles so that the normal test matters
    flip = np.arange(0, len(Ft), 7)
    Ft = Ft.copy()
    Ft[flip] = Ft[flip][:, ::-1]
    thr = 0.05
    P = pair_triangles(Vs, Fs, Vt, Ft, threshold=thr)
    cs, ct = Vs[Fs].mean(1), Vt[Ft].mean(1)
    ns, nt = triangle_normals(Vs, Fs), triangle_normals(Vt, Ft)
    r = thr * np.linalg.norm(Vs.max(0) - Vs.min(0))
    a = _brute_nearest(ct, nt, cs, ns, r)
    b = _brute_nearest(cs, ns, ct, nt, r)
    truth = np.unique(np.vstack([np.stack([a[a >= 0], np.flatnonzero(a >= 0)], 1),
                                 np.stack([np.flatnonzero(b >= 0), b[b >= 0]], 1)]), axis=0)
    np.testing.assert_array_equal(P, truth)
    # every pair passes both tests
    assert np.all(np.linalg.norm(cs[P[:, 0]] - ct[P[:, 1]], axis=1) < r)
    assert np.all(np.einsum("ij,ij->i", ns[P[:, 0]], nt[P[:, 1]]) > 0)
    assert not np.isin(flip, P[:, 1]).all()


def test_identical_meshes_pair_identically():
    V, F = icosphere(3)
    P = pair_triangles(V, F, V, F)
    np.testing.assert_array_equal(P, np.stack([np.arange(len(F))] * 2, 1))


def test_opposite_facing_sheets_do_not_pair_and_far_ones_neither():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    assert pair_triangles(V, F, V + [0, 0, 0.01], F[:, ::-1]).shape == (0, 2)
    assert pair_triangles(V, F, V + [0, 0, 5.0], F).shape == (0, 2)
    P = pair_triangles(V, F, V + [0, 0, 0.01], F)
    np.testing.assert_array_equal(P, [[0, 0], [1, 1]])


def test_masks_exclude_triangles():
    V, F = icosphere(1)
    sm = np.ones(len(F), bool)
    sm[:5] = False
    P = pair_triangles(V, F, V, F, threshold=0.3, source_mask=sm)
    assert not np.isin(P[:, 0], np.arange(5)).any()
    assert np.isin(np.arange(len(F)), P[:, 1]).all()  # all targets still find a partner


def test_nearest_compatible_in_small_blocks_is_unchanged(monkeypatch):
    """Memory bound (issue 14): points that need a large k are queried in blocks; tiny
    blocks give exactly the one-block answer, which is the brute-force nearest compatible."""
    from deformation_transfer.correspondence import pairing
    rng = np.random.default_rng(3)
    Q = rng.normal(size=(600, 3))
    NQ = rng.normal(size=(600, 3))
    NQ[:, 2] = -np.abs(NQ[:, 2])                       # mostly facing down
    NQ[::97, 2] = 1.0                                  # a few compatible ones
    P = rng.normal(size=(200, 3))
    NP = np.tile([0.0, 0.0, 1.0], (200, 1))
    ref = pairing.nearest_compatible(P, NP, Q, NQ, 1.5, 0.0)
    monkeypatch.setattr(pairing, "_BLOCK", 16)
    got = pairing.nearest_compatible(P, NP, Q, NQ, 1.5, 0.0)
    np.testing.assert_array_equal(got, ref)
    d = np.linalg.norm(P[:, None] - Q[None], axis=2)
    ok = (d < 1.5) & ((NQ @ NP.T).T > 0)
    d[~ok] = np.inf
    truth = np.where(np.isfinite(d.min(1)), d.argmin(1), -1)
    np.testing.assert_array_equal(got, truth)
