"""Issue 12, a map of where the fit is weak: per-vertex gaps on both meshes, unpaired triangles,
the worst regions named by their nearest marker, and the coverage in words."""
import numpy as np

from deformation_transfer.correspondence import Correspondence, mesh_fingerprint
from deformation_transfer.correspondence.quality import (GAP_COLORS, GAP_FULL_SCALE, UNPAIRED_COLOR,
                                                         coverage_sentence, describe_regions,
                                                         fit_quality, gap_colors)
from deformation_transfer.tooling.procedural.primitives import grid


def _case(h=0.05):
    """Other mesh: a flat 2 x 2 grid; fitted mesh: the same grid with one corner's vertices
    lifted by ``h`` (independent truth: their distance to the plane is exactly h)."""
    V, F = grid(10, 10, 2.0, 2.0)
    lifted = (V[:, 0] > 0.55) & (V[:, 1] > 0.55)
    X = V.copy()
    X[lifted, 2] += h
    m = len(F)
    pairs = np.stack([np.arange(m), np.arange(m)], 1)[: m - 7]      # 7 target triangles unpaired
    markers = np.array([[0, 0], [60, 60], [int(np.argmin(np.linalg.norm(V - [0.9, 0.9, 0], axis=1)))] * 2])
    fp = mesh_fingerprint(V, F)
    corr = Correspondence(pairs, X, "source", {}, {}, fp, fp, markers=markers)
    return V, F, X, lifted, corr, markers


def test_gaps_pairing_and_regions():
    V, F, X, lifted, corr, markers = _case()
    diag = np.linalg.norm(V.max(0) - V.min(0))
    q = fit_quality(corr, V, F, V, F, markers=markers)
    np.testing.assert_allclose(q.source_gap[lifted], 0.05 / diag, rtol=1e-9)
    np.testing.assert_allclose(q.source_gap[~lifted], 0.0, atol=1e-12)
    # the other mesh's vertices under the lifted corner are up to h from the fitted surface
    assert np.all(q.target_gap[lifted] <= 0.05 / diag + 1e-12)
    assert q.target_gap[lifted].max() > 0.9 * 0.05 / diag
    assert q.source_paired.sum() == q.target_paired.sum() == len(F) - 7   # pairs (i, i) but 7
    assert not q.target_paired[-7:].any()
    # worst region: in the lifted corner, named by the marker there (index 2)
    r = q.regions[0]
    assert abs(r["gap"] - 0.05 / diag) < 1e-9 and r["marker"] == 2
    assert r["mesh"] == "source" and lifted[r["vertex"]]
    line = describe_regions(q.regions)[0]
    assert "near marker 3" in line and "on the source" in line


def test_a_perfect_fit_has_no_weak_region():
    V, F, _, _, corr, markers = _case(h=0.0)
    q = fit_quality(corr, V, F, V, F, markers=markers)
    assert q.regions == [] and np.nanmax(q.source_gap) < 1e-12


def test_gap_colours_and_legend():
    c = gap_colors(np.array([0.0, GAP_FULL_SCALE / 2, GAP_FULL_SCALE, 5 * GAP_FULL_SCALE, np.nan]))
    np.testing.assert_allclose(c[0], GAP_COLORS[0])
    np.testing.assert_allclose(c[1], GAP_COLORS[1])
    np.testing.assert_allclose(c[2], GAP_COLORS[2])
    np.testing.assert_allclose(c[3], GAP_COLORS[2])
    np.testing.assert_allclose(c[4], 0.5)
    assert tuple(UNPAIRED_COLOR) not in {tuple(x) for x in GAP_COLORS}


def test_coverage_in_words():
    stats = {"target_paired_fraction": 1.0, "source_paired_fraction": 0.97,
             "mean_distance_relative": 0.0008, "max_distance_relative": 0.0065}
    assert coverage_sentence(stats) == ("target covered 100 %, source covered 97.0 %, gaps: mean "
                                        "0.08 %, worst 0.65 % of the size")
    more = dict(stats, marker_residual_relative=0.021, settle_passes=2)
    assert coverage_sentence(more).endswith(
        "; markers agree with a rotation and scale to 2.1 %; settled in 2 extra pass(es)")


def test_near_surface_distance_is_the_exact_distance_near_the_surface():
    from deformation_transfer.correspondence import closest_points
    from deformation_transfer.correspondence.quality import near_surface_distance
    from deformation_transfer.tooling.procedural.scanlike import scanlike_creature
    c, V, F = scanlike_creature("horse", 1500, seed=4)
    rng = np.random.default_rng(1)
    d = np.linalg.norm(V.max(0) - V.min(0))
    P = V[rng.choice(len(V), 800)] + rng.normal(size=(800, 3)) * 0.003 * d
    exact = closest_points(P, V, F)[2]                # exact search (all triangles)
    near = near_surface_distance(P, V, F)
    assert np.all(near >= exact - 1e-12)              # an upper bound...
    assert np.mean(np.abs(near - exact) <= 1e-12) > 0.9    # ...equal nearly everywhere
    assert np.abs(near - exact).max() < 0.005 * d and np.mean(near - exact) < 1e-4 * d
    near4 = near_surface_distance(P, V, F, k=4)            # more rings: closer still
    assert np.all(near4 <= near + 1e-15) and np.mean(np.abs(near4 - exact) <= 1e-12) > 0.96


def test_near_surface_distance_in_blocks_equals_one_block(monkeypatch):
    """The points go through in blocks of NEAR_BLOCK (memory bounded by the block): any block
    size, an uneven last block included, gives the one-block distances exactly."""
    from deformation_transfer.correspondence import quality
    from deformation_transfer.tooling.procedural.scanlike import scanlike_creature
    c, V, F = scanlike_creature("horse", 1500, seed=4)
    rng = np.random.default_rng(2)
    P = V[rng.choice(len(V), 1000)] + rng.normal(size=(1000, 3)) * 0.01
    monkeypatch.setattr(quality, "NEAR_BLOCK", 10 ** 6)
    whole = quality.near_surface_distance(P, V, F)
    for block in (1, 37, 512):
        monkeypatch.setattr(quality, "NEAR_BLOCK", block)
        np.testing.assert_array_equal(quality.near_surface_distance(P, V, F), whole)
    assert np.all(np.isfinite(whole)) and whole.max() > 0


def test_fit_quality_reuses_the_fits_own_distances():
    from deformation_transfer.correspondence import FitSettings, closest_points, fit_correspondence
    from deformation_transfer.tooling.procedural import make_creature, marker_pairs
    a = make_creature("horse", target_triangles=1400, seed=1)
    b = make_creature("horse", target_triangles=2400, seed=2, triangulation="random")
    corr = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, marker_pairs(a, b),
                              FitSettings(w_closest=(0.0, 1.0, 50.0)))
    q = fit_quality(corr, a.vertices, a.triangles, b.vertices, b.triangles)
    exact = closest_points(corr.fitted_vertices, b.vertices, b.triangles)[2] / b.diagonal
    np.testing.assert_allclose(q.source_gap, exact, atol=1e-12)
    assert q.target_gap.shape == (len(b.vertices),) and np.all(np.isfinite(q.target_gap))
