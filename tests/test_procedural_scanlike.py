"""Issue 12: scan-like triangulations for the benchmarks (slivers next to large triangles,
duplicate faces, thin parts), keeping the landmark vertices and the surface."""
import numpy as np
import pytest

from deformation_transfer.tooling.procedural import ProceduralError, make_creature, marker_pairs
from deformation_transfer.tooling.procedural.scanlike import scanlike, scanlike_creature
from deformation_transfer.solver.mesh import triangle_areas, triangle_quality


def _edges(F):
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def test_scanlike_keeps_landmarks_and_makes_irregular_triangles():
    c = make_creature("horse", target_triangles=1800, seed=1)
    V, F = scanlike(c.vertices, c.triangles, n_keep=c.n_level1, seed=3, duplicates=0.01)
    n, m = len(c.vertices), len(c.triangles)
    np.testing.assert_array_equal(V[:c.n_level1], c.vertices[:c.n_level1])    # landmarks kept
    assert not np.allclose(V[c.n_level1:n], c.vertices[c.n_level1:])          # others jittered
    s = len(V) - n                                                            # 1 -> 3 splits
    nd = len(F) - (m + 2 * s)
    assert s > 0.3 * m and nd == round(0.01 * (m + 2 * s))
    # exact duplicate faces, and otherwise a closed manifold (every edge in two triangles)
    rows, counts = np.unique(F, axis=0, return_counts=True)
    assert (counts == 2).sum() == nd
    _, ec = _edges(rows)
    assert np.all(ec == 2)
    # slivers next to large triangles
    q = triangle_quality(V, F)
    a = triangle_areas(V, F)
    assert np.quantile(q, 0.05) < 0.1 and np.median(q) > 0.3
    assert np.quantile(a, 0.95) / np.quantile(a, 0.05) > 30
    # same input, same output
    V2, F2 = scanlike(c.vertices, c.triangles, n_keep=c.n_level1, seed=3, duplicates=0.01)
    assert np.array_equal(V, V2) and np.array_equal(F, F2)


def test_scanlike_creature_sizes_and_markers():
    c, V, F = scanlike_creature("cat", 3000, seed=2)
    assert abs(len(V) - 3000) <= 0.05 * 3000
    M = marker_pairs(c, c)
    np.testing.assert_array_equal(V[M[:, 0]], c.vertices[M[:, 0]])
    base = make_creature("cat", target_triangles=len(c.triangles), seed=2)
    assert c.params["tail_thickness"] < base.params["tail_thickness"]          # a thin part


def test_bad_arguments():
    c = make_creature("horse", target_triangles=1400)
    for kw in ({"jitter": 0.6}, {"split_fraction": -0.1}, {"sliver": (0.2, 0.1)}, {"n_keep": -1}):
        with pytest.raises(ProceduralError):
            scanlike(c.vertices, c.triangles, **kw)
    with pytest.raises(ProceduralError, match="unknown creature"):
        scanlike_creature("unicorn", 1000)
