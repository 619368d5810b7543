"""Linear blend skinning (solver/skinning.py) against Blender's formula written per vertex."""
import numpy as np
import pytest

from deformation_transfer.solver import skinning
from deformation_transfer.solver.errors import MeshError


def _random_affine(rng, k):
    A = np.tile(np.eye(4), (k, 1, 1))
    A[:, :3, :3] += 0.4 * rng.standard_normal((k, 3, 3))
    A[:, :3, 3] = rng.standard_normal((k, 3))
    return A


def _direct(rest, vertices, bones, weights, B, R):
    """Blender's armature deform, one vertex at a time: co + sum_b w_b (M_b co - co) / contrib over
    the weights of real bones (bone >= 0, weight != 0) when contrib > 0.0001, else R co."""
    out = np.empty_like(rest)
    for i, co in enumerate(rest):
        acc, contrib = np.zeros(3), 0.0
        for v, b, w in zip(vertices, bones, weights):
            if v != i or b < 0 or w == 0:
                continue
            acc += w * (B[b, :3, :3] @ co + B[b, :3, 3] - co)
            contrib += w
        out[i] = co + acc / contrib if contrib > 1e-4 else R[:3, :3] @ co + R[:3, 3]
    return out


@pytest.mark.parametrize("rows", [7, 64, skinning.SKIN_ROWS])
def test_skin_equals_the_per_vertex_formula(rows):
    """Unnormalised weights, several groups per vertex, groups naming no bone, zero weights, a
    duplicated (vertex, bone) entry, and vertices with no or too little weight (unmoved: they go
    through the rest matrix) give Blender's per-vertex result to float32 round-off; blocks of any
    size agree."""
    rng = np.random.default_rng(3)
    n, nb = 300, 6
    rest = rng.standard_normal((n, 3))
    v = np.repeat(np.arange(n), 4)
    b = rng.integers(-1, nb, len(v))             # -1: a group that names no deforming bone
    w = rng.random(len(v)) * 2.0                 # not normalised
    w[rng.random(len(v)) < 0.15] = 0.0           # zero weights do not count
    w[v < 20] = 0.0                              # no weight at all: unmoved
    w[(v >= 20) & (v < 30)] = 1e-5               # too little weight (<= 1e-4 in all): unmoved
    v = np.concatenate([v, [40, 40]])            # the same vertex and bone twice: the weights add
    b = np.concatenate([b, [2, 2]])
    w = np.concatenate([w, [0.3, 0.2]])
    B = _random_affine(rng, nb)
    R = _random_affine(rng, 1)[0]
    W = skinning.SkinningWeights(n, v, b, w, nb, rows=rows)
    out = np.full((n, 3), np.nan)
    got = skinning.skin(rest, W, B, out, rest_matrix=R)
    assert got is out
    # (float32 arithmetic, as Blender's: round-off ~1e-7 of the coordinates, ~3 here)
    np.testing.assert_allclose(out, _direct(rest, v, b, w, B, R), rtol=0, atol=2e-6)
    assert set(W.unmoved) >= set(range(30))
    # without a rest matrix the unmoved vertices keep their coordinates
    skinning.skin(rest, W, B, out)
    np.testing.assert_array_equal(out[W.unmoved], rest[W.unmoved])


def test_identity_bones_leave_the_mesh_and_one_bone_moves_it_rigidly():
    rng = np.random.default_rng(5)
    n, nb = 5000, 4
    rest = rng.standard_normal((n, 3))
    v = np.repeat(np.arange(n), 2)
    b = rng.integers(0, nb, len(v))
    w = rng.random(len(v)) + 0.1
    W = skinning.SkinningWeights(n, v, b, w, nb)
    out = np.empty((n, 3))
    np.testing.assert_allclose(skinning.skin(rest, W, np.tile(np.eye(4), (nb, 1, 1)), out), rest, atol=2e-6)
    A = _random_affine(rng, 1)[0]
    np.testing.assert_allclose(skinning.skin(rest, W, np.tile(A, (nb, 1, 1)), out), rest @ A[:3, :3].T + A[:3, 3],
                               atol=5e-6)
    # far from the origin (bones carrying the mesh 10 km away): still float32 round-off of the
    # mesh's own size, not of its distance (the common translation is added in float64)
    A[:3, 3] += [1e4, -2e4, 5e3]
    B = np.tile(A, (nb, 1, 1))
    B[:, :3, 3] += 0.01 * rng.standard_normal((nb, 3))
    D = np.zeros((n, nb))
    np.add.at(D, (v, b), w)
    D /= D.sum(axis=1, keepdims=True)
    want = np.einsum("vb,bij,vj->vi", D, B[:, :3, :3], rest) + D @ B[:, :3, 3]
    np.testing.assert_allclose(skinning.skin(rest.astype(np.float32), W, B, out), want, rtol=0, atol=5e-6)



def test_two_threads_give_the_one_thread_result(monkeypatch):
    """Enough blocks for two threads: bit-identical to one thread (each block is computed alone)."""
    rng = np.random.default_rng(7)
    n, nb = 40_000, 12
    rest = rng.standard_normal((n, 3))
    v = np.repeat(np.arange(n), 3)
    W = skinning.SkinningWeights(n, v, rng.integers(0, nb, len(v)), rng.random(len(v)), nb, rows=1000)
    assert len(W.blocks) >= skinning.THREAD_BLOCKS
    B = _random_affine(rng, nb)
    two = skinning.skin(rest, W, B, np.empty((n, 3)))
    monkeypatch.setattr(skinning, "THREAD_BLOCKS", 10 ** 9)
    one = skinning.skin(rest, W, B, np.empty((n, 3)))
    np.testing.assert_array_equal(one, two)


def test_bad_shapes_are_refused():
    """Shapes and indices that do not fit: the core's MeshError (one line), never a bare ValueError."""
    W = skinning.SkinningWeights(3, [0, 1], [0, 1], [1.0, 1.0], 2)
    with pytest.raises(MeshError):
        skinning.skin(np.zeros((3, 3)), W, np.zeros((3, 4, 4)), np.zeros((3, 3)))
    with pytest.raises(MeshError):
        skinning.skin(np.zeros((4, 3)), W, np.zeros((2, 4, 4)), np.zeros((4, 3)))
    with pytest.raises(MeshError):
        skinning.SkinningWeights(3, [0, 5], [0, 1], [1.0, 1.0], 2)
