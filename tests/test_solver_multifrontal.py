"""The multifrontal Cholesky used by the fitting, against scipy's sparse solver."""
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import pytest

from deformation_transfer.solver.multifrontal import MultifrontalCholesky
from deformation_transfer.solver import MeshError
from deformation_transfer.correspondence._shapes import icosphere


def _mesh_spd(level, shift, seed):
    """SPD matrix on an icosphere graph (2-ring stencil) plus a disconnected extra block."""
    V, F = icosphere(level)
    n = len(V)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    Adj = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    Adj = ((Adj + Adj.T) > 0).astype(float)
    Adj2 = ((Adj @ Adj + Adj) > 0).astype(float)     # wider stencil, like the fitting
    rng = np.random.default_rng(seed)
    W = sp.triu(Adj2, 1).tocoo()
    W.data = rng.uniform(0.1, 1.0, W.nnz)
    W = W + W.T
    L = sp.diags(np.asarray(W.sum(1)).ravel()) - W
    iso = sp.diags(rng.uniform(1, 2, 7))               # 7 isolated unknowns
    A = sp.block_diag([L + shift * sp.eye(n), iso]).tocsc()
    pos = np.vstack([V, rng.normal(size=(7, 3)) + 5])
    return A, pos


@pytest.mark.parametrize("level, shift", [(2, 1e-3), (4, 1.0)])
def test_matches_spsolve(level, shift):
    A, pos = _mesh_spd(level, shift, 0)
    b = np.random.default_rng(1).normal(size=(A.shape[0], 3))
    mf = MultifrontalCholesky(A, pos, leaf=16)
    x = mf.factor(A.data).solve(b)
    ref = spla.spsolve(A, b)
    assert np.abs(x - ref).max() <= 1e-9 * np.abs(ref).max()
    # numeric refactor with new values on the same pattern
    A2 = A.copy()
    A2.setdiag(A2.diagonal() + 3.0)
    x2 = mf.factor(A2.data).solve(b[:, 0])
    assert x2.shape == (A.shape[0],)
    np.testing.assert_allclose(A2 @ x2, b[:, 0], atol=1e-9 * np.abs(b).max())


def test_not_positive_definite_is_a_clear_error():
    A, pos = _mesh_spd(1, 1.0, 0)
    A = A.copy()
    A.setdiag(-A.diagonal())
    with pytest.raises(MeshError, match="positive definite"):
        MultifrontalCholesky(A, pos).factor(A.data)


def test_threaded_factor_matches():
    A, pos = _mesh_spd(4, 1e-2, 3)
    b = np.random.default_rng(2).normal(size=A.shape[0])
    mf = MultifrontalCholesky(A, pos, leaf=16, ordering="nested_dissection")
    mf._plan = mf._parallel_plan(min_work=0)
    assert len(mf._plan) == 2
    x1 = mf.factor(A.data, threads=1).solve(b)
    x2 = mf.factor(A.data, threads=2).solve(b)
    np.testing.assert_allclose(x1, x2, rtol=0, atol=1e-12 * np.abs(x1).max())


def _one_sided(A, keep_upper, seed):
    """A copy of the symmetric A in which some off-diagonal pairs are stored on one side only
    (the other entry is absent from the pattern), as scipy's sparse products leave them when
    one side sums to exactly 0.0. keep_upper: fraction of pairs stored on both sides."""
    C = sp.coo_matrix(A)
    rng = np.random.default_rng(seed)
    lower = C.row > C.col
    drop_pair = rng.random(C.nnz) >= keep_upper       # decided on the lower entry of a pair
    # drop the upper mirror of the chosen lower entries (or, for half of them, the lower one)
    n = A.shape[0]
    key = np.where(lower, C.row * n + C.col, C.col * n + C.row)
    chosen = np.unique(key[lower & drop_pair])
    side = rng.random(chosen.size) < 0.5              # True: keep the lower entry
    is_chosen = np.isin(key, chosen)
    pos_in = np.searchsorted(chosen, key)
    pos_in[~is_chosen] = 0
    keep_lower = side[pos_in]
    drop = is_chosen & np.where(lower, ~keep_lower, keep_lower)
    B = sp.csc_matrix((C.data[~drop], (C.row[~drop], C.col[~drop])), shape=A.shape)
    B.sort_indices()
    return B


@pytest.mark.parametrize("ordering", ["nested_dissection", "minimum_degree"])
@pytest.mark.parametrize("keep_upper", [0.0, 0.9])
def test_pattern_stored_on_one_side_only(keep_upper, ordering):
    """Regression (issue 14): a matrix whose values are symmetric but whose pattern is not (an
    entry stored below the diagonal only, or above only) crashed the factorization with
    "operands could not be broadcast together" (the dissection saw the upper entries only, so
    a child front's update had a row that its parent front lacks) or lost the one-sided
    entries. Both orderings (every child update is scattered by its lower triangle's flat
    positions in the parent front). Truth: scipy's sparse LU of the symmetric matrix."""
    A, pos = _mesh_spd(3, 1e-2, 4)
    B = _one_sided(A, keep_upper, 5)
    assert (sp.csc_matrix(B != 0) != sp.csc_matrix(B.T != 0)).nnz > 0   # really one-sided
    b = np.random.default_rng(6).normal(size=(A.shape[0], 2))
    ref = spla.spsolve(A.tocsc(), b)
    x = MultifrontalCholesky(B, pos, leaf=16, ordering=ordering).factor(B.data).solve(b)
    assert np.abs(x - ref).max() <= 1e-9 * np.abs(ref).max()


def test_midpoint_subdivided_fitting_system_matches_splu():
    """The fitting matrix of a midpoint-subdivided creature (the issue-14 crash: its sparse
    products leave one-sided entries) factors and solves like SuperLU."""
    import sys, os
    sys.path.insert(0, os.path.dirname(__file__))
    from solver_meshes import midpoint_subdivide
    from deformation_transfer.tooling.procedural import make_creature
    from deformation_transfer.correspondence.fitting import _FitSystem
    c = make_creature("camel", target_triangles=1400, seed=1)
    V, F = midpoint_subdivide(c.vertices, c.triangles)
    V = V / np.linalg.norm(V.max(0) - V.min(0))
    s = _FitSystem(V, F, np.arange(0, len(V), 97), 1.0, 0.001)
    A = s.K_ff.copy()
    A.data[s.diag_pos] += 1e-3
    pat = sp.csc_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape)
    assert (pat != pat.T).nnz > 0                     # the case this test is about
    pos = np.vstack([s.Vref, s.centroids])[s.free]
    b = np.random.default_rng(0).normal(size=A.shape[0])
    x = MultifrontalCholesky(A, pos, leaf=16).factor(A.data).solve(b)
    ref = spla.splu(A).solve(b)
    assert np.abs(x - ref).max() <= 1e-7 * np.abs(ref).max()


def test_minimum_degree_ordering_matches_the_dissection():
    """Issue 12: the default ordering is SuperLU's minimum degree (far less fill than the
    geometric dissection on the fitting's wide stencil). Truth: scipy's spsolve."""
    from deformation_transfer.solver import multifrontal
    A, pos = _mesh_spd(3, 1e-2, 8)
    b = np.random.default_rng(9).normal(size=(A.shape[0], 2))
    md = MultifrontalCholesky(A, pos)
    nd = MultifrontalCholesky(A, pos, ordering="nested_dissection")
    assert md.ordering == "minimum_degree" and nd.ordering == "nested_dissection"
    ref = spla.spsolve(A, b)
    for mf in (md, nd):
        x = mf.factor(A.data).solve(b)
        assert np.abs(x - ref).max() <= 1e-9 * np.abs(ref).max()
    A2 = A.copy()
    A2.setdiag(A2.diagonal() + 0.5)
    x2 = md.factor(A2.data).solve(b)
    np.testing.assert_allclose(A2 @ x2, b, atol=1e-9 * np.abs(b).max())
    # fronts: a partition of the columns into consecutive ranges, children before parents
    bounds = [(p0, p1) for p0, p1, *_ in md.nodes]
    assert bounds[0][0] == 0 and bounds[-1][1] == A.shape[0]
    assert all(a[1] == b_[0] for a, b_ in zip(bounds[:-1], bounds[1:]))
    assert all(md.parent[i] == -1 or md.parent[i] > i for i in range(len(md.nodes)))
    # the post-order helper: every node after its descendants, subtrees contiguous
    rng = np.random.default_rng(1)
    parent = np.array([rng.integers(j + 1, 60) if j < 59 and rng.random() < 0.9 else -1
                       for j in range(60)])
    post = multifrontal._postorder(parent)
    assert sorted(post.tolist()) == list(range(60))
    rank = np.empty(60, int)
    rank[post] = np.arange(60)
    size = multifrontal._subtree_sizes(parent)
    for j in range(60):
        if parent[j] >= 0:
            assert rank[j] < rank[parent[j]]
            assert rank[j] - size[j] >= rank[parent[j]] - size[parent[j]]


@pytest.mark.parametrize("keep_upper", [1.0, 0.5])
def test_elimination_tree_and_column_counts_against_superlu(keep_upper):
    """The minimum degree plan's own symbolic analysis (issue 12: the elimination tree from a
    spanning tree and a union-find, the column counts by the vectorised skeleton method) against
    the structure of SuperLU's factor L of the same permuted matrix in its natural order (parent:
    the first row below the diagonal of each column; counts: the entries of each column), on a
    matrix with isolated unknowns and, for keep_upper < 1, entries stored on one side only."""
    from deformation_transfer.solver import multifrontal
    A, pos = _mesh_spd(3, 1e-2, 10)
    if keep_upper < 1:
        A = _one_sided(A, keep_upper, 11)
    N = A.shape[0]
    order, bounds, _, (src, prow, pcol) = multifrontal._minimum_degree_plan(A)
    inv = np.empty(N, np.int64)
    inv[order] = np.arange(N)
    got = multifrontal._permuted_lower(A, inv)        # the plan's lower triangle is this order's
    assert all(np.array_equal(g, w) for g, w in zip(got, (src, prow, pcol)))
    S = sp.csc_matrix(abs(A) + abs(A.T))              # the union pattern, symmetric
    B = S[order][:, order].tocsc()
    L = spla.splu(B, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                  options=dict(SymmetricMode=True)).L.tocsc()
    cc_true = np.diff(L.indptr)
    below = np.where(L.indices > np.repeat(np.arange(N), cc_true), L.indices, N)
    parent_true = np.minimum.reduceat(below, L.indptr[:-1])
    parent_true[parent_true == N] = -1
    low = multifrontal._lower_rows(prow, pcol, N)
    parent = multifrontal._etree(low)
    np.testing.assert_array_equal(parent, parent_true)
    size = multifrontal._subtree_sizes(parent)
    j = np.arange(N)
    nonroot = parent >= 0
    assert np.all(j[nonroot] - size[nonroot] >= (j - size)[parent[nonroot]])   # post-ordered
    np.testing.assert_array_equal(multifrontal._column_counts(low, parent, size), cc_true)
    assert bounds[0] == 0 and bounds[-1] == N and np.all(np.diff(bounds) > 0)


def test_indefinite_matrix_is_a_clear_error_with_either_ordering():
    A, pos = _mesh_spd(2, 1.0, 0)
    A = A.copy()
    A.setdiag(-A.diagonal())
    for ordering in ("minimum_degree", "nested_dissection"):
        with pytest.raises(MeshError, match="positive definite"):
            MultifrontalCholesky(A, pos, ordering=ordering).factor(A.data)


@pytest.mark.parametrize("one_sided", [0.0, 0.3])
def test_permuted_lower_triangle_against_a_dense_truth(one_sided):
    """The permuted lower triangle the fronts read (issue 12: built from the lower-stored and
    one-sided entries only): every position of the union of the pattern and its transpose on or
    below the permuted diagonal, once, sorted by column then row, taking its value from the entry
    stored there (else the mirror). Truth: a dense loop over the positions."""
    from deformation_transfer.solver import multifrontal
    rng = np.random.default_rng(3)
    N = 40
    M = sp.random(N, N, density=0.15, random_state=4, format="coo")
    M = ((M + M.T) != 0).tocoo()
    pairs = [(i, j) for i, j in zip(M.row, M.col) if i < j]
    drop = {p if rng.random() < 0.5 else p[::-1] for p in pairs if rng.random() < one_sided}
    keep = [(i, j) for i, j in zip(M.row, M.col) if (i, j) not in drop] + [(i, i) for i in range(N)]
    r, c = np.array(keep).T
    A = sp.csc_matrix((np.ones(r.size), (r, c)), shape=(N, N))
    A.sort_indices()
    stored = {}                                       # (row, col) -> index in A.data
    for col in range(N):
        for k in range(A.indptr[col], A.indptr[col + 1]):
            stored[(int(A.indices[k]), col)] = k
    inv = rng.permutation(N)
    order = np.argsort(inv)
    want = []
    for pc in range(N):
        for pr in range(pc, N):
            i, j = int(order[pr]), int(order[pc])     # original (row, col) of that position
            k = stored.get((i, j), stored.get((j, i)))
            if k is not None:
                want.append((k, pr, pc))
    src, prow, pcol = multifrontal._permuted_lower(A, inv)
    assert (len(drop) > 0) == (one_sided > 0)
    assert list(zip(src.tolist(), prow.tolist(), pcol.tolist())) == want
