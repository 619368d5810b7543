"""Transfer with an edit (thesis 4.4.4): an edit of one source frame carried onto the target."""
import numpy as np
import pytest

from deformation_transfer.editing import EditError, transfer_edit_frames, transfer_with_edit
from deformation_transfer.tooling.procedural import bump, make_creature, vertex_normals
from deformation_transfer.tooling.procedural.animation import skin, walk_cycle
from deformation_transfer.solver import TransferSolver, triangle_frames


@pytest.fixture(scope="module")
def scene():
    src = make_creature("horse", 3000)
    tgt = make_creature("camel", 3000)
    assert np.array_equal(src.triangles, tgt.triangles)
    m = len(tgt.triangles)
    ident = np.stack([np.arange(m), np.arange(m)], 1)
    extra = np.stack([np.arange(0, m - 1, 2), np.arange(1, m, 2)], 1)  # many-to-many pairs
    pairs = np.concatenate([ident, extra])
    X = skin(src, walk_cycle(src, 10))
    return src, tgt, pairs, X


def test_identity_edit_equals_plain_transfer_bit_for_bit(scene):
    src, tgt, pairs, X = scene
    plain = TransferSolver(tgt.vertices, tgt.triangles, pairs, source_vertices=src.vertices,
                           source_triangles=src.triangles).transfer(X)
    for mode in ("posed", "reference"):
        Y = transfer_with_edit(src.vertices, src.triangles, tgt.vertices, tgt.triangles, pairs, X, 3,
                               X[3].copy(), mode=mode)
        assert np.array_equal(Y, plain)
    assert transfer_edit_frames(src.vertices, src.triangles, tgt.vertices, tgt.triangles, pairs,
                                X[3], X[3]) is None


def test_target_shows_the_edit_in_every_frame(scene):
    src, tgt, pairs, X = scene
    d_s, d_t = src.diagonal, tgt.diagonal
    apex = src.landmarks["back"]
    h = 0.03 * d_s
    x = 3
    Xe = bump(X[x], src.triangles, apex, h, 0.08 * d_s)
    plain = TransferSolver(tgt.vertices, tgt.triangles, pairs, source_vertices=src.vertices,
                           source_triangles=src.triangles).transfer(X)
    Y = transfer_with_edit(src.vertices, src.triangles, tgt.vertices, tgt.triangles, pairs, X, x, Xe)
    t_apex = tgt.landmarks["back"]
    heights = np.array([(Y[y, t_apex] - plain[y, t_apex]) @ vertex_normals(plain[y], tgt.triangles)[t_apex]
                        for y in range(len(X))])
    far = np.linalg.norm(tgt.vertices - tgt.vertices[t_apex], axis=1) > d_t / 5
    far_err = np.linalg.norm(Y[:, far] - plain[:, far], axis=2).max() / d_t
    print("target bump height / source bump height per frame:", np.round(heights / h, 3),
          f"far motion {far_err:.2e} of the diagonal")
    assert np.all(heights > 0.5 * h) and np.all(heights < 2.0 * h)
    assert heights.std() < 0.1 * heights.mean()
    assert far_err < 0.005
    # Touched target triangles only: the others keep their reference frames exactly.
    tf = transfer_edit_frames(src.vertices, src.triangles, tgt.vertices, tgt.triangles, pairs, X[x], Xe)
    V = triangle_frames(tgt.vertices, tgt.triangles)
    same = (tf == V).all(axis=(1, 2))
    assert 0 < (~same).sum() < 0.2 * len(same)


def test_self_transfer_with_posed_edit_reproduces_the_edited_frame(scene):
    src, _, _, X = scene
    P, F, d = src.vertices, src.triangles, src.diagonal
    Xe = bump(X[2], F, src.landmarks["knee.HL"], 0.03 * d, 0.1 * d)
    Y = transfer_with_edit(P, F, P, F, None, X, 2, Xe)
    diff = Y[2] - Xe
    assert np.abs(diff - diff.mean(0)).max() / d < 1e-6


def test_transfer_edit_errors(scene):
    src, tgt, pairs, X = scene
    with pytest.raises(EditError, match="vertices but the reference"):
        transfer_edit_frames(src.vertices, src.triangles, tgt.vertices, tgt.triangles, pairs, X[0], X[0][:-2])
    with pytest.raises(EditError, match="outside the animation"):
        transfer_with_edit(src.vertices, src.triangles, tgt.vertices, tgt.triangles, pairs, X, 10, X[0])
