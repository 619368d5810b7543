"""One rule for "degenerate triangle" (solver.mesh.degenerate_triangles), shared by the fitting and
the transfer: a sliver is skipped by both or by neither (issue 11)."""
import numpy as np

from deformation_transfer.correspondence import FitSettings, fit_correspondence
from deformation_transfer.correspondence._shapes import icosphere
from deformation_transfer.solver import TransferSolver
from deformation_transfer.solver.mesh import DEGENERATE_QUALITY, degenerate_triangles


def _quality(a, b, c):
    """Independent truth: 4 sqrt(3) area / sum of squared edges, for one triangle."""
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
    return 4 * np.sqrt(3) * area / (((b - a) ** 2).sum() + ((c - b) ** 2).sum() + ((a - c) ** 2).sum())


def _mesh_with_slivers(heights):
    """An icosphere plus one isolated sliver triangle per apex height (base 1, apex at height h)."""
    V, F = icosphere(2)
    V, F = list(V), list(F)
    for i, h in enumerate(heights):
        n = len(V)
        x = 3.0 + 2.0 * i
        V += [np.array([x, 0.0, 0.0]), np.array([x + 1.0, 0.0, 0.0]), np.array([x + 0.5, h, 0.0])]
        F.append([n, n + 1, n + 2])
    return np.array(V), np.array(F, dtype=np.int64)


def test_a_sliver_is_skipped_by_both_or_by_neither():
    # h = 4.3e-10: quality ~1e-9, below the shared threshold (the old fitting rule kept it,
    # the old transfer rule dropped it); h = 4.3e-7: quality ~1e-6, a usable thin triangle.
    heights = (4.3e-10, 4.3e-7)
    V, F = _mesh_with_slivers(heights)
    slivers = np.arange(len(F) - len(heights), len(F))
    truth_skip = np.array([_quality(*V[F[t]]) <= DEGENERATE_QUALITY for t in slivers])
    assert truth_skip.tolist() == [True, False]
    np.testing.assert_array_equal(degenerate_triangles(V, F)[slivers], truth_skip)

    # transfer: a degenerate target triangle gets no weight (ok_triangles False)
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F)
    np.testing.assert_array_equal(~solver.ok_triangles[slivers], truth_skip)
    assert solver.n_degenerate == int(truth_skip.sum())
    assert solver.n_degenerate_source == int(truth_skip.sum())

    # fitting: the same triangles are left out of the fit's energies and never paired
    Vt = 1.5 * V + [0.3, -0.2, 0.1]
    markers = np.array([[i, i] for i in (0, 7, 19, 40, 77, 120)])
    corr = fit_correspondence(V, F, Vt, F, markers, FitSettings(fitted="source"))
    assert corr.stats["n_degenerate_fitted"] == int(truth_skip.sum())
    skipped = slivers[truth_skip]
    assert not np.isin(corr.pairs[:, 0], skipped).any()
    assert not np.isin(corr.pairs[:, 1], skipped).any()
    assert np.isfinite(corr.fitted_vertices).all()
