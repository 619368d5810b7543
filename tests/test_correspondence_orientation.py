"""Issue 12, "any heading and size": the transfer takes the rotation and scale between source
and target from the markers, so turning or scaling either object (before or after Fit) changes
the result only by that turn and scale; markers that cannot fix a rotation are a clear error
unless automatic orientation is off."""
import numpy as np
import pytest

from deformation_transfer.correspondence import (FitSettings, MarkerError, fit_correspondence,
                                                 marker_similarity)
from deformation_transfer.correspondence.orientation import (RESIDUAL_WARNING, rotation_angle,
                                                             snap_rotation)
from deformation_transfer.correspondence.quality import coverage_sentence
from deformation_transfer.tooling.procedural import make_creature, marker_pairs
from deformation_transfer.tooling.procedural.animation import skin, walk_cycle
from deformation_transfer.solver import TransferSolver


def _rot(axis, deg):
    t = np.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], float)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


# 90° about Z, then 180° about Y, then 2x: the case
Q = 2.0 * _rot((0, 1, 0), 180) @ _rot((0, 0, 1), 90)
SHIFT = np.array([3.0, -1.0, 0.5])


@pytest.fixture(scope="module")
def pair():
    a = make_creature("horse", target_triangles=1800, seed=1)
    b = make_creature("camel", target_triangles=3000, seed=5, triangulation="random")
    M = marker_pairs(a, b)
    frames = skin(a, walk_cycle(a, n_frames=5))
    return a, b, M, frames


def _transfer(corr, Vs, Fs, Vt, Ft, frames):
    solver = TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                            source_map=corr.source_map(Vs, Vt))
    return solver.transfer(frames)


def _fit(Vs, Fs, Vt, Ft, M, **kw):
    return fit_correspondence(Vs, Fs, Vt, Ft, M, FitSettings(w_closest=(0.0, 1.0, 50.0), **kw))


@pytest.fixture(scope="module")
def aligned(pair):
    a, b, M, frames = pair
    c = _fit(a.vertices, a.triangles, b.vertices, b.triangles, M)
    return c, _transfer(c, a.vertices, a.triangles, b.vertices, b.triangles, frames)


def test_turning_and_scaling_the_target_before_the_fit(pair, aligned):
    a, b, M, frames = pair
    c0, out0 = aligned
    Vt = b.vertices @ Q.T + SHIFT
    c = _fit(a.vertices, a.triangles, Vt, b.triangles, M)
    assert np.array_equal(c.pairs, c0.pairs)
    out = _transfer(c, a.vertices, a.triangles, Vt, b.triangles, frames)
    diag = np.linalg.norm(Vt.max(0) - Vt.min(0))
    assert np.abs(out - (out0 @ Q.T + SHIFT)).max() <= 1e-6 * diag
    # the result really moves (a transfer that did nothing would pass trivially)
    assert np.abs(out - Vt).max() > 0.05 * diag


def test_turning_and_scaling_the_source_before_the_fit(pair, aligned):
    a, b, M, frames = pair
    c0, out0 = aligned
    Vs = a.vertices @ Q.T + SHIFT
    c = _fit(Vs, a.triangles, b.vertices, b.triangles, M)
    out = _transfer(c, Vs, a.triangles, b.vertices, b.triangles, frames @ Q.T + SHIFT)
    assert np.abs(out - out0).max() <= 1e-6 * b.diagonal


def test_turning_and_scaling_after_the_fit(pair, aligned):
    """The map is taken from the objects as they stand at transfer time."""
    a, b, M, frames = pair
    c0, out0 = aligned
    Vt = b.vertices @ Q.T + SHIFT
    out = _transfer(c0, a.vertices, a.triangles, Vt, b.triangles, frames)
    diag = np.linalg.norm(Vt.max(0) - Vt.min(0))
    assert np.abs(out - (out0 @ Q.T + SHIFT)).max() <= 1e-6 * diag
    # and the source turned after the fit: the result does not change
    Vs = a.vertices @ Q.T
    out_s = _transfer(c0, Vs, a.triangles, b.vertices, b.triangles, frames @ Q.T)
    assert np.abs(out_s - out0).max() <= 1e-6 * b.diagonal


def test_any_turn_after_the_fit(pair, aligned):
    """After the fit, turning either object by any angle (here 35° about a skew axis, 1.7x)
    turns the result by exactly that: the fit-time snap is carried along, not redone."""
    a, b, M, frames = pair
    c0, out0 = aligned
    T = 1.7 * _rot(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0), 35.0)
    Vt = b.vertices @ T.T + SHIFT
    out = _transfer(c0, a.vertices, a.triangles, Vt, b.triangles, frames)
    diag = np.linalg.norm(Vt.max(0) - Vt.min(0))
    assert np.abs(out - (out0 @ T.T + SHIFT)).max() <= 1e-6 * diag
    Vs = a.vertices @ T.T + SHIFT
    out_s = _transfer(c0, Vs, a.triangles, b.vertices, b.triangles, frames @ T.T + SHIFT)
    assert np.abs(out_s - out0).max() <= 1e-6 * b.diagonal
    # both turned, differently
    T2 = _rot((0.0, 0.0, 1.0), -70.0)
    out_b = _transfer(c0, a.vertices @ T2.T, a.triangles, Vt, b.triangles, frames @ T2.T)
    assert np.abs(out_b - (out0 @ T.T + SHIFT)).max() <= 1e-6 * diag


def test_the_orientation_survives_files_and_dicts(pair, aligned, tmp_path):
    from deformation_transfer.correspondence import Correspondence
    a, b, M, frames = pair
    c0, _ = aligned
    T = 1.7 * _rot(np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0), 35.0)
    want = c0.source_map(a.vertices @ T.T, b.vertices)
    c0.save(tmp_path / "c.npz")
    back = Correspondence.load(tmp_path / "c.npz")
    assert back.orientation == c0.orientation and len(back.orientation["correction"]) == 9
    np.testing.assert_array_equal(back.source_map(a.vertices @ T.T, b.vertices), want)
    np.testing.assert_array_equal(
        Correspondence.from_dict(c0.to_dict()).source_map(a.vertices @ T.T, b.vertices), want)
    # the statistics stay plain numbers
    assert all(isinstance(v, (int, float, bool)) for v in c0.stats.values())


def test_scaling_the_target_after_the_fit_scales_the_travel(pair, aligned):
    a, b, M, frames = pair
    c0, out0 = aligned
    out2 = _transfer(c0, a.vertices, a.triangles, 2.0 * b.vertices, b.triangles, frames)
    travel1 = out0[-1].mean(0) - out0[0].mean(0)
    travel2 = out2[-1].mean(0) - out2[0].mean(0)
    assert np.linalg.norm(travel1) > 0.05 * b.diagonal
    np.testing.assert_allclose(travel2, 2.0 * travel1, atol=1e-9 * b.diagonal)


def test_same_heading_gives_exactly_the_unrotated_transfer(pair, aligned):
    """Creatures of other build tilt the markers' least-squares rotation by degrees; a rotation
    that close to a quarter turn is taken as exactly that turn, so aligned pairs transfer as
    they did without orientation."""
    a, b, M, frames = pair
    c0, out0 = aligned
    sim = marker_similarity(a.vertices, b.vertices, M)
    assert sim.oriented and sim.snapped
    assert rotation_angle(sim.raw_rotation) > 2.0          # the tilt is really there
    np.testing.assert_array_equal(sim.rotation, np.eye(3))
    plain = TransferSolver(b.vertices, b.triangles, c0.pairs, source_vertices=a.vertices,
                           source_triangles=a.triangles, motion_scale=sim.scale).transfer(frames)
    assert np.abs(plain - out0).max() <= 1e-9 * b.diagonal


def test_arbitrary_heading_of_the_same_creature():
    """Same creature at another resolution turned 35° about Z and 2.5x: the markers give that
    turn, and the walk comes out turned (the source walk placed like the target)."""
    a = make_creature("horse", target_triangles=1800, seed=1)
    b = make_creature("horse", target_triangles=3000, seed=5, triangulation="random",
                      scale=2.5, rotation_z=35.0, location=(3.0, -2.0, 1.0))
    M = marker_pairs(a, b)
    sim = marker_similarity(a.vertices, b.vertices, M)
    assert abs(rotation_angle(sim.rotation) - 35.0) < 0.5 and abs(sim.scale - 2.5) < 0.01
    c = _fit(a.vertices, a.triangles, b.vertices, b.triangles, M)
    src = skin(a, walk_cycle(a, n_frames=5))
    truth = skin(b, walk_cycle(b, n_frames=5))      # the same walk, placed like the target
    out = _transfer(c, a.vertices, a.triangles, b.vertices, b.triangles, src)
    rms = np.sqrt(((out - truth) ** 2).sum(-1).mean()) / b.diagonal
    unturned = TransferSolver(b.vertices, b.triangles, c.pairs, source_vertices=a.vertices,
                              source_triangles=a.triangles, motion_scale=2.5).transfer(src)
    rms_old = np.sqrt(((unturned - truth) ** 2).sum(-1).mean()) / b.diagonal
    assert rms < 0.01 < rms_old


def test_snap_rotation():
    G = _rot((0, 0, 1), 90)
    R, snapped = snap_rotation(G @ _rot((1, 0, 0), 7))
    assert snapped and np.array_equal(R, np.round(G))
    R, snapped = snap_rotation(_rot((0, 0, 1), 40))
    assert not snapped and abs(rotation_angle(R) - 40) < 1e-9


@pytest.mark.parametrize("which", ["few", "line"])
def test_markers_that_cannot_orient_are_a_clear_error(pair, which):
    a, b, M, _ = pair
    if which == "few":
        bad = M[:2]
        msg = "2 marker pair"
    else:  # markers on one straight row of vertices: the grid has one
        order = np.argsort(a.vertices[M[:, 0], 0])
        bad = M[order[:3]]
        # put them on a line: replace the source/target vertices by three collinear ones
        line = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
        Vs = a.vertices.copy()
        Vt = b.vertices.copy()
        Vs[bad[:, 0]] = line
        Vt[bad[:, 1]] = line * 1.5
        with pytest.raises(MarkerError, match="one line"):
            fit_correspondence(Vs, a.triangles, Vt, b.triangles, bad, FitSettings(w_closest=(0.0,)))
        c = fit_correspondence(Vs, a.triangles, Vt, b.triangles, bad,
                               FitSettings(w_closest=(0.0,), orient=False))
        assert not c.orient
        np.testing.assert_allclose(c.source_map(Vs, Vt), 1.5 * np.eye(3), atol=1e-12)
        return
    with pytest.raises(MarkerError, match=msg) as ei:
        fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, bad)
    assert "automatic orientation off" in str(ei.value) and "\n" not in str(ei.value)
    c = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, bad,
                           FitSettings(w_closest=(0.0,), orient=False))
    assert len(c.pairs) and not c.orient


def test_markers_that_disagree_with_any_similarity_are_reported(pair):
    a, b, M, _ = pair
    good = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M,
                              FitSettings(w_closest=(0.0,)))
    assert good.stats["marker_residual_relative"] < RESIDUAL_WARNING
    assert "markers agree" in coverage_sentence(good.stats)
    shuffled = M.copy()
    shuffled[:, 1] = np.random.default_rng(3).permutation(M[:, 1])   # markers all over the place
    bad = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, shuffled,
                             FitSettings(w_closest=(0.0,)))
    res = bad.stats["marker_residual_relative"]
    assert res > RESIDUAL_WARNING
    text = coverage_sentence(bad.stats)
    assert "disagree" in text and f"by {100 * res:.1f} % of the size" in text
