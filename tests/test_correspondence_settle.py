"""Issue 12, a fit that settles: after the schedule its last weight repeats until the closest
points stop moving (tolerance, cap); the thesis's fixed schedule stays an option."""
import numpy as np
import pytest

from deformation_transfer.correspondence import (CorrespondenceError, FitSettings, closest_points,
                                                 fit_correspondence)
from deformation_transfer.tooling.procedural import make_creature, marker_pairs


@pytest.fixture(scope="module")
def pair():
    a = make_creature("horse", target_triangles=1800, seed=0)
    b = make_creature("camel", target_triangles=3000, seed=1, triangulation="random", scale=1.3)
    return a, b, marker_pairs(a, b)


def _fit(pair, **kw):
    a, b, M = pair
    return fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M, FitSettings(**kw))


def test_defaults_state_tolerance_and_cap():
    fs = FitSettings()
    assert fs.settle is True and fs.settle_tolerance == 1e-4 and fs.settle_passes == 3
    assert fs.w_closest == (0.0, 1.0, 50.0, 500.0, 5000.0)


def test_settling_brings_the_fit_closer(pair):
    a, b, M = pair
    thesis = _fit(pair, settle=False)
    settled = _fit(pair, settle_passes=6, settle_tolerance=1e-9)
    assert thesis.stats["settle_passes"] == 0
    assert not any(k.startswith("settle_") for k in thesis.timings)
    assert settled.stats["settle_passes"] == 6                  # the cap holds
    # independent measure: distance of the fitted vertices to the other surface
    d_thesis = closest_points(thesis.fitted_vertices, b.vertices, b.triangles)[2].mean()
    d_settled = closest_points(settled.fitted_vertices, b.vertices, b.triangles)[2].mean()
    assert d_settled < 0.99 * d_thesis
    # the settled fit is what repeating the last weight by hand gives
    by_hand = _fit(pair, settle=False, w_closest=(0.0, 1.0, 50.0, 500.0) + (5000.0,) * 7)
    np.testing.assert_allclose(settled.fitted_vertices, by_hand.fitted_vertices,
                               atol=1e-7 * b.diagonal)


def test_it_stops_when_the_closest_points_stop_moving(pair):
    loose = _fit(pair, settle_tolerance=1.0)          # anything counts as settled
    assert loose.stats["settle_passes"] == 0
    assert loose.stats["settle_movement_relative"] < 1.0
    c = _fit(pair)
    assert 0 <= c.stats["settle_passes"] <= 3
    if c.stats["settle_passes"] < 3:
        assert c.stats["settle_movement_relative"] < 1e-4


def test_reused_factor_matches_a_fresh_one(pair):
    a, b, M = pair
    mf = _fit(pair, settle_passes=2, settle_tolerance=1e-9, w_closest=(0.0, 1.0, 50.0))
    lu = _fit(pair, settle_passes=2, settle_tolerance=1e-9, w_closest=(0.0, 1.0, 50.0),
              backend="superlu")
    np.testing.assert_allclose(mf.fitted_vertices, lu.fitted_vertices, atol=1e-8 * b.diagonal)


@pytest.mark.parametrize("kw,msg", [({"settle_tolerance": 0.0}, "settle_tolerance"),
                                    ({"settle_tolerance": float("nan")}, "settle_tolerance"),
                                    ({"settle_passes": -1}, "settle_passes"),
                                    ({"settle_passes": 2.5}, "settle_passes")])
def test_bad_settings(kw, msg):
    with pytest.raises(CorrespondenceError, match=msg):
        FitSettings(**kw).validated()
