"""Issue 12, mirror markers: every pair gets its mirror pair across each mesh's own symmetry
plane; pairs on the plane, pairs without a mirror and duplicates are skipped and counted."""
import numpy as np
import pytest

from deformation_transfer.correspondence import MarkerError
from deformation_transfer.correspondence.mirror import mirror_markers
from deformation_transfer.fileio import read_markers, write_markers
from deformation_transfer.tooling.procedural import make_creature, marker_pairs
from deformation_transfer.tooling.procedural.primitives import grid


def _meshes():
    Vs, _ = grid(8, 6, 4.0, 3.0)                 # symmetric about x = 0 and y = 0
    Vt, _ = grid(10, 4, 6.0, 2.0)
    Vt = Vt + [0.0, 0.0, 1.0]                    # still symmetric about x = 0
    return Vs, Vt


def _vertex(V, p):
    return int(np.argmin(np.linalg.norm(V - p, axis=1)))


def test_mirror_pairs_on_symmetric_meshes():
    Vs, Vt = _meshes()
    M = np.array([[_vertex(Vs, (-1.5, 0.5, 0)), _vertex(Vt, (-2.4, 0.5, 1))],
                  [_vertex(Vs, (1.0, -1.0, 0)), _vertex(Vt, (1.8, -1.0, 1))],
                  [_vertex(Vs, (0.0, 1.0, 0)), _vertex(Vt, (0.0, 1.0, 1))]])      # on the plane
    res = mirror_markers(Vs, Vt, M)
    assert (res.on_plane, res.missing, res.duplicate, res.conflicting) == (1, 0, 0, 0)
    assert len(res.added) == 2
    np.testing.assert_array_equal(res.markers[:3], M)                 # given pairs kept, in order
    for (a, b), (a2, b2) in zip(M[:2], res.added):
        np.testing.assert_allclose(Vs[a2], Vs[a] * [-1, 1, 1], atol=1e-12)   # independent truth
        np.testing.assert_allclose(Vt[b2], Vt[b] * [-1, 1, 1], atol=1e-12)
    # mirroring again adds nothing: every mirror is there already
    again = mirror_markers(Vs, Vt, res.markers)
    assert len(again.added) == 0 and again.duplicate == 4 and again.on_plane == 1
    assert "skipped" in again.summary() and "1 on the symmetry plane" in again.summary()


def test_mirror_axis_choice_and_missing_mirrors():
    Vs, Vt = _meshes()
    M = np.array([[_vertex(Vs, (-1.5, 1.0, 0)), _vertex(Vt, (-2.4, 0.5, 1))]])
    res = mirror_markers(Vs, Vt, M, axis="Y")
    # the target is not symmetric about z = 0 ... but about y = 0 it is
    assert len(res.added) == 1
    np.testing.assert_allclose(Vs[res.added[0, 0]], Vs[M[0, 0]] * [1, -1, 1], atol=1e-12)
    # about z = 0 the target (at z = 1) has no mirror at all: nothing added, counted
    res = mirror_markers(Vs, Vt, M, axis=2)
    assert len(res.added) == 0 and res.missing == 1
    assert "1 without a mirror vertex" in res.summary()
    np.testing.assert_array_equal(res.markers, M)


def test_tolerance_and_conflicts():
    Vs, Vt = _meshes()
    Vt2 = Vt.copy()
    Vt2[:, 0] += 0.02                           # symmetric within 0.02 / diag
    a, b = _vertex(Vs, (-1.5, 0.5, 0)), _vertex(Vt2, (-2.4, 0.5, 1))
    tight = mirror_markers(Vs, Vt2, [[a, b]], tolerance=1e-4)
    loose = mirror_markers(Vs, Vt2, [[a, b]], tolerance=0.01)
    assert tight.missing == 1 and len(loose.added) == 1
    # the mirror source vertex already has another partner: skipped as conflicting
    a2 = _vertex(Vs, (1.5, 0.5, 0))
    other = _vertex(Vt, (-1.8, -1.0, 1))        # not the mirror of the first pair's partner
    res = mirror_markers(Vs, Vt, [[a, _vertex(Vt, (-2.4, 0.5, 1))], [a2, other]])
    assert res.conflicting == 2 and len(res.added) == 0   # each mirror would re-pair a used vertex
    assert "2 whose mirror vertex already has another partner" in res.summary()


def test_creature_left_landmarks_mirror_onto_right_ones(tmp_path):
    a = make_creature("horse", target_triangles=1800, seed=1)
    b = make_creature("camel", target_triangles=3000, seed=5, triangulation="random")
    assert np.allclose(a.left, [0, 1, 0])
    names = [n for n in a.landmarks if n.endswith(".L")]
    M = np.array([[a.landmarks[n], b.landmarks[n]] for n in names])
    res = mirror_markers(a.vertices, b.vertices, M, axis="Y")
    want = np.array([[a.landmarks[n[:-1] + "R"], b.landmarks[n[:-1] + "R"]] for n in names])
    assert len(res.added) == len(names)
    np.testing.assert_array_equal(res.added, want)
    # the marker file keeps working with the mirrored pairs
    p = tmp_path / "m.txt"
    write_markers(p, res.markers)
    np.testing.assert_array_equal(read_markers(p, len(a.vertices), len(b.vertices)), res.markers)


@pytest.mark.parametrize("kw,msg", [({"axis": "W"}, "axis"), ({"tolerance": 0.0}, "tolerance"),
                                    ({"markers": np.zeros((0, 2), int)}, "no marker"),
                                    ({"markers": [[0, 10 ** 6]]}, "does not exist")])
def test_bad_arguments(kw, msg):
    Vs, Vt = _meshes()
    args = {"markers": [[0, 0]], **kw}
    with pytest.raises(MarkerError, match=msg):
        mirror_markers(Vs, Vt, **args)
