"""Coarse-to-fine fitting (issue 14): a proxy of the fitted mesh is fitted, the full
resolution follows by interpolation and closest-point passes; transfers match the direct
full-resolution fit."""
import numpy as np
import pytest

from deformation_transfer.correspondence import FitSettings, fit_correspondence
from deformation_transfer.correspondence import multiresolution as mr
from deformation_transfer.correspondence._shapes import icosphere
from deformation_transfer.tooling.procedural import make_creature, marker_pairs, skin, walk_cycle
from deformation_transfer.solver import TransferSolver


@pytest.fixture(scope="module")
def creatures():
    a = make_creature("horse", target_triangles=3000, seed=0)
    b = make_creature("camel", target_triangles=6000, seed=1, triangulation="random",
                      scale=1.3, rotation_z=20.0, location=(0.5, 0.2, 0.0))
    return a, b, marker_pairs(a, b)


@pytest.mark.parametrize("other_proxy", [False, True])
def test_transfers_match_the_full_resolution_fit(creatures, other_proxy, monkeypatch):
    """Quality (the issue's criterion at a suite size): transfers through the coarse-to-fine
    correspondence are within 0.1 % of the target's diagonal (mean RMS over the poses) of
    those through the direct fit; markers stay hard constraints; pairing is at full res.
    other_proxy: the other (source) mesh is decimated too for the proxy fit."""
    a, b, M = creatures
    if other_proxy:
        monkeypatch.setattr(mr, "OTHER_PROXY_ABOVE", 2000)
        monkeypatch.setattr(mr, "OTHER_PROXY_TRIANGLES", 1500)
    s = FitSettings(fitted="target")
    direct = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M, s,
                                coarse=False)
    c2f = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M, s,
                             coarse=1500)
    assert "coarse_fit" in c2f.timings and "coarse_fit" not in direct.timings
    assert ("proxy_other" in c2f.timings) == other_proxy
    assert c2f.stats["coarse_proxy_triangles"] < 0.5 * len(b.triangles)
    assert c2f.fitted == "target" and c2f.fitted_vertices.shape == b.vertices.shape
    # markers: the fitted target vertex sits exactly on its source partner
    np.testing.assert_allclose(c2f.fitted_vertices[M[:, 1]], a.vertices[M[:, 0]],
                               rtol=0, atol=1e-12 * np.abs(a.vertices).max())
    assert c2f.stats["target_paired_fraction"] == 1.0
    assert c2f.stats["mean_distance_relative"] < 2e-3
    X = skin(a, walk_cycle(a, 6))
    diag = np.linalg.norm(b.vertices.max(0) - b.vertices.min(0))
    out = []
    for c in (direct, c2f):
        out.append(TransferSolver(b.vertices, b.triangles, c.pairs, source_vertices=a.vertices,
                                  source_triangles=a.triangles,
                                  motion_scale=c.stats["motion_scale"]).transfer(X))
    rms = np.sqrt(((out[0] - out[1]) ** 2).sum(-1).mean(-1)) / diag
    assert rms.mean() < 1e-3, rms
    # and the transfer really moved the target (the comparison is not trivially small)
    moved = np.sqrt(((out[0] - b.vertices) ** 2).sum(-1).mean(-1)) / diag
    assert moved.mean() > 20 * rms.mean()


def test_automatic_threshold_and_explicit_sizes():
    assert mr.proxy_size(mr.COARSE_ABOVE) == 0
    assert mr.proxy_size(mr.COARSE_ABOVE + 1) == mr.PROXY_TRIANGLES
    assert mr.proxy_size(10 ** 6, False) == 0
    assert mr.proxy_size(5000, 2000) == 2000
    assert mr.proxy_size(5000, 6000) == 0            # a proxy larger than the mesh: direct


def test_decimation_keeps_markers_and_thin_gaps():
    """Two spheres' worth of surface facing each other across a gap narrower than a cell
    never share a cluster (normal octants differ), every kept vertex represents its own
    cluster, and the proxy has about the asked-for size."""
    V, F = icosphere(5)                                 # 20480 triangles
    V2 = V.copy()
    V2[:, 0] += 2.0 + 1e-3                              # a second sphere, 1e-3 away
    Vb = np.vstack([V, V2])
    Fb = np.vstack([F, F + len(V)])
    keep = np.array([0, 5, 17, len(V) + 3])
    rep, cid, Fc = mr.cluster_decimate(Vb, Fb, 4000, keep=keep)
    assert 0.6 * 4000 < len(Fc) < 1.6 * 4000, len(Fc)
    np.testing.assert_array_equal(rep[cid[keep]], keep)
    assert np.all(rep[cid] >= 0) and np.all(cid[rep] == np.arange(len(rep)))
    left = np.arange(len(Vb)) < len(V)
    mixed = np.bincount(cid, weights=left, minlength=len(rep)) * \
        np.bincount(cid, weights=~left, minlength=len(rep))
    assert not mixed.any()                              # no cluster spans both spheres
    s = np.sort(Fc, axis=1)
    assert np.all((s[:, 0] != s[:, 1]) & (s[:, 1] != s[:, 2]))
    assert len(np.unique(s, axis=0)) == len(Fc)


def test_command_line_coarse_option(tmp_path, capsys):
    import json
    from deformation_transfer.frontends import cli
    from deformation_transfer.fileio import write_markers, write_obj
    a = make_creature("horse", target_triangles=1400, seed=0)
    b = make_creature("camel", target_triangles=2000, seed=1)
    write_obj(tmp_path / "s.obj", a.vertices, a.quads)
    write_obj(tmp_path / "t.obj", b.vertices, b.quads)
    write_markers(tmp_path / "m.txt", marker_pairs(a, b))
    base = ["correspond", "--source", str(tmp_path / "s.obj"), "--target",
            str(tmp_path / "t.obj"), "--markers", str(tmp_path / "m.txt"), "--json", "-q"]
    for opt, proxy in (("700", True), ("off", False), ("auto", False)):
        out = tmp_path / f"c_{opt}.npz"
        assert cli.main(base + ["--out", str(out), "--coarse", opt]) == 0
        info = json.loads(capsys.readouterr().out)
        assert ("coarse_proxy_triangles" in info["coverage"]) == proxy
        assert info["coverage"]["target_paired_fraction"] > 0.99
    code = cli.main(base + ["--out", str(tmp_path / "bad.npz"), "--coarse", "lots"])
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and err.count("\n") == 1 and "--coarse" in err
    assert not (tmp_path / "bad.npz").exists()


def test_interpolation_reproduces_the_mesh_when_the_proxy_does_not_move():
    """Independent truth: with the proxy at its reference, the operator gives back every
    vertex (barycentric point + offset, identity gradients)."""
    a = make_creature("horse", target_triangles=6000, seed=0)
    rep, cid, Fc = mr.cluster_decimate(a.vertices, a.triangles, 1500)
    apply, tri = mr.interpolation(a.vertices, a.triangles, a.vertices[rep], Fc, np.eye(3))
    np.testing.assert_allclose(apply(a.vertices[rep]), a.vertices, rtol=0, atol=1e-12)
    # a rigid motion of the proxy moves every vertex rigidly
    c, s_ = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(apply(a.vertices[rep] @ R.T + 1.0), a.vertices @ R.T + 1.0,
                               rtol=0, atol=1e-9)


def test_nearby_surface_is_never_closer_than_the_exact_search_and_mostly_equal():
    """closest.NearbySurface (the full-resolution passes' local query): against the exact
    SurfaceIndex on points near another triangulation of the same surface, every answer is a
    true point of the surface at its reported distance, never closer than the exact one, equal
    for almost every point; warm start gives the same answers for points that did not move."""
    from deformation_transfer.correspondence.closest import NearbySurface, SurfaceIndex
    from deformation_transfer.solver.mesh import vertex_normals
    a = make_creature("camel", target_triangles=8000, seed=1, triangulation="random")
    b = make_creature("camel", target_triangles=6000, seed=0)
    rng = np.random.default_rng(3)
    P = b.vertices + rng.normal(scale=1e-4 * a.diagonal, size=b.vertices.shape)
    N = vertex_normals(P, b.triangles)
    Q0, t0, d0 = SurfaceIndex(a.vertices, a.triangles).query(P, N)
    near = NearbySurface(a.vertices, a.triangles, workers=2)
    Q1, t1, d1 = near.query(P, N)
    ok = t1 >= 0
    assert ok.mean() > 0.99 and np.all(t0[ok] >= 0)
    np.testing.assert_allclose(np.linalg.norm(P[ok] - Q1[ok], axis=1), d1[ok], rtol=1e-12, atol=0)
    assert np.all(d1[ok] >= d0[ok] - 1e-15)
    assert (t1[ok] == t0[ok]).mean() > 0.95
    Q2, t2, d2 = near.query(P, N, warm=True)
    np.testing.assert_array_equal(t2, t1)


def test_block_pcg_solves_the_refinement_system():
    """The refinement's block conjugate gradients against a direct sparse solve."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    a = make_creature("horse", target_triangles=3000, seed=0)
    n = len(a.vertices)
    adj, deg = mr._adjacency(a.triangles, n)
    diag = 1.0 + deg
    A = (sp.diags(diag) - adj).tocsc()
    B = np.random.default_rng(0).normal(size=(n, 3))
    X = mr._block_pcg(lambda U: diag[:, None] * U - adj @ U, B, 1.0 / diag, 200, 1e-10)
    np.testing.assert_allclose(X, spla.spsolve(A, B), rtol=0, atol=1e-8)


def test_small_mesh_onto_a_dense_one_goes_through_the_dense_mesh_proxy(creatures, monkeypatch):
    """A small fitted mesh onto a dense other mesh is fitted onto the other's proxy, then
    refined and paired at full resolution: transfers match the direct fit."""
    a, b, M = creatures
    monkeypatch.setattr(mr, "OTHER_PROXY_ABOVE", 4000)
    monkeypatch.setattr(mr, "OTHER_PROXY_TRIANGLES", 3000)
    direct = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M, coarse=False)
    auto = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, M)
    assert auto.fitted == direct.fitted == "source"
    assert "coarse_other_proxy_triangles" in auto.stats and "coarse_proxy_triangles" not in auto.stats
    np.testing.assert_allclose(auto.fitted_vertices[M[:, 0]], b.vertices[M[:, 1]],
                               rtol=0, atol=1e-12 * np.abs(b.vertices).max())
    assert auto.stats["target_paired_fraction"] == 1.0
    X = skin(a, walk_cycle(a, 6))
    diag = np.linalg.norm(b.vertices.max(0) - b.vertices.min(0))
    out = [TransferSolver(b.vertices, b.triangles, c.pairs, source_vertices=a.vertices,
                          source_triangles=a.triangles, motion_scale=c.stats["motion_scale"]).transfer(X)
           for c in (direct, auto)]
    rms = np.sqrt(((out[0] - out[1]) ** 2).sum(-1).mean(-1)) / diag
    assert rms.mean() < 1e-3, rms
