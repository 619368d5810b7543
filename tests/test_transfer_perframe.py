"""The per-frame paths of the transfer (issue 14): solutions written into a given array, the
fixed unknowns' rows changed in place, the fused right-hand-side product, the one-entry-per-vertex
centroid operator and the sort-based deduplication give what the plain formulas give."""
import numpy as np
import pytest
import scipy.sparse as sp

from deformation_transfer.solver import TransferSolver, bounding_box_diagonal, deformation_gradients
from deformation_transfer.solver import sparse, transfer
from deformation_transfer.solver.mesh import sorted_unique, triangle_areas
from solver_meshes import icosphere, midpoint_subdivide, rotation, wobble


def _spd(n=60, seed=0):
    rng = np.random.default_rng(seed)
    R = sp.random(n, n, density=0.08, random_state=seed)
    return (R @ R.T + sp.identity(n) * n).tocsc(), rng


@pytest.mark.parametrize("backend", ["superlu", "cholespy"])
@pytest.mark.parametrize("cols", [1, 5, sparse.RHS_BLOCK, 2 * sparse.RHS_BLOCK + 7])
def test_solve_into_a_given_array_equals_the_plain_solve(backend, cols):
    if backend == "cholespy" and not sparse.cholespy_available():
        pytest.skip("cholespy is not installed")
    A, rng = _spd()
    B = rng.standard_normal((A.shape[0], cols))
    f = sparse.factorize(A, backend)
    assert f.solves_into
    x = f.solve(B)
    assert np.abs(A @ x - B).max() < 1e-10 * np.abs(B).max()     # the truth: A x = B
    big = np.full((A.shape[0] + 3, cols + 4), np.nan)
    out = big[2:2 + A.shape[0], 1:1 + cols]                    # not contiguous
    assert f.solve(B, out=out) is out
    assert np.array_equal(out, x)
    assert np.isnan(big[:2]).all() and np.isnan(big[:, 0]).all()  # nothing written outside


def _two_spheres():
    V1, F1 = icosphere(2)
    V2, F2 = icosphere(1)
    Vs = np.vstack([V1, V2 * 0.5 + [3, 0, 0]])
    Fs = np.vstack([F1, F2 + len(V1)])
    Vt, Ft = midpoint_subdivide(Vs, Fs)
    m = len(Fs)
    pairs = np.stack([np.tile(np.arange(m), 4), np.arange(4 * m)], axis=1)
    return Vs, Fs, Vt, Ft, pairs


def test_pinned_transfer_is_exact_with_rows_changed_in_place():
    """User pins on a refined copy of the source: the answer is the refined posed source, and the
    fixed values enter only through the rows of K_fx that are not empty."""
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    frames = np.array([Vs @ rotation([1, 0.2, 0.3], 0.1 * f).T + [0.2 * f, 0, 0] for f in range(5)])
    exact = np.array([midpoint_subdivide(fr, Fs)[0] for fr in frames])
    pins = np.array([0, 7, len(Vs) - 1])
    for backend in ("superlu", "auto"):
        s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs, pinned=pins,
                           backend=backend)
        K_fx = s._split.K_fx
        assert 0 < len(s._fx_rows) < K_fx.shape[0]
        assert abs(K_fx[s._fx_rows] - s._K_fx_rows).max() == 0
        assert K_fx.nnz == s._K_fx_rows.nnz                      # every coupling kept
        X = s.transfer(frames, pinned_positions=exact[:, pins])
        assert np.abs(X - exact).max() < 1e-9 * bounding_box_diagonal(Vt)


def test_fused_right_hand_side_equals_the_gradient_path():
    """transfer() (the precomputed [B1 B2] product) against solve() with the frames' gradients
    (the per-pair einsum path), and its column blocks against the separate products."""
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    frames = wobble(Vs, 6, amplitude=0.1)
    s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    X1 = s.transfer(frames)
    X2 = s.solve(deformation_gradients(Vs, Fs, frames), displacements=s.source_displacements(frames))
    assert np.abs(X1 - X2).max() < 1e-9 * bounding_box_diagonal(Vt)
    ns = len(Vs)
    assert s._B.shape == (s.system_size, ns + len(Fs))
    assert abs(s._B1 - s._B[:, :ns]).max() == 0 and abs(s._B2 - s._B[:, ns:]).max() == 0


def test_reference_centroids_are_the_area_weighted_triangle_centroids():
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    a = triangle_areas(Vt, Ft)
    c = Vt[Ft].mean(axis=1)
    comp = s.components[Ft[:, 0]]
    for k in range(s.n_components):
        sel = comp == k
        truth = (a[sel, None] * c[sel]).sum(0) / a[sel].sum()
        assert np.abs(s.reference_centroids[k] - truth).max() < 1e-12
    assert s._centroid_op.nnz == s.n                        # one entry per vertex


def test_unsorted_repeated_pairs_give_the_sorted_unique_ones():
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    rng = np.random.default_rng(3)
    messy = np.vstack([pairs, pairs[rng.integers(0, len(pairs), 50)]])[rng.permutation(len(pairs) + 50)]
    s1 = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    s2 = TransferSolver(Vt, Ft, messy, source_vertices=Vs, source_triangles=Fs)
    assert np.array_equal(s1.pairs, s2.pairs)
    key = pairs[:, 0] * len(Ft) + pairs[:, 1]
    assert np.array_equal(s1.pairs[:, 0] * len(Ft) + s1.pairs[:, 1], np.unique(key))
    a = rng.integers(-5, 40, 300)
    assert np.array_equal(sorted_unique(a), np.unique(a))
    assert sorted_unique(np.zeros(0, np.int64)).size == 0


def test_smaller_batches_on_large_targets_give_the_same_frames(monkeypatch):
    """The batch size of transfer() shrinks with the target (bounded memory per batch); the
    frames do not depend on it beyond round-off (every column is solved on its own; BLAS kernels
    for other column counts may round differently)."""
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    frames = wobble(Vs, 11, amplitude=0.1)
    s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    assert s._frames_per_batch() == transfer.FRAME_BATCH          # a small target: whole batches
    whole = s.transfer(frames)
    per_frame_bytes = 24 * s.target_vertices.shape[0]
    block = sparse.RHS_BLOCK // 3
    for budget, expect in ((per_frame_bytes * (block + 1), block), (per_frame_bytes * 2, 2),
                           (1, 1)):
        monkeypatch.setattr(transfer, "_BATCH_BYTES", budget)
        assert s._frames_per_batch() == expect
        seen = []
        X = s.transfer(frames, progress=lambda f, msg: seen.append(f))
        assert len(seen) == -(-len(frames) // expect)
        assert np.abs(X - whole).max() < 1e-12 * bounding_box_diagonal(Vt)


def test_right_hand_sides_in_locality_order_on_two_threads():
    """The stored product (rows in a Morton order, source triangles by first use, two row blocks
    on two threads, offsets in two halves) gives the frames of the per-pair gradient path
    (independent: np.einsum on the frames' gradients), with one thread and with two; source
    triangles no pair names get no stacked row. The target is a subdivided copy of the source
    wobbled out of its planes (else every offset column cancels)."""
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    frames = wobble(Vs, 7, amplitude=0.1)
    half = pairs[pairs[:, 0] % 3 != 0]                      # a third of the source unpaired
    Vt = wobble(Vt, 1, amplitude=0.05)[0]
    small = TransferSolver(Vt, Ft, half, source_vertices=Vs, source_triangles=Fs)
    small._prepare_source_rhs()
    assert small._rhs_rows is None                          # a small source: the unknowns' order
    mp = pytest.MonkeyPatch()
    mp.setattr(transfer, "_LOCALITY_MIN_ROWS", 0)           # as a large one
    s = TransferSolver(Vt, Ft, half, source_vertices=Vs, source_triangles=Fs)
    truth = s.solve(deformation_gradients(Vs, Fs, frames), displacements=s.source_displacements(frames))
    s._prepare_source_rhs()
    mp.undo()
    assert not np.array_equal(s._rhs_rows, np.arange(s.system_size))
    assert np.abs(small.transfer(frames) - truth).max() < 1e-9 * bounding_box_diagonal(Vt)
    # (a paired triangle whose offset column cancels exactly -- a target triangle in its plane --
    # needs no row either)
    assert set(s._src_torder) <= set(np.unique(half[:, 0])) and len(s._src_torder) > len(Fs) // 2
    assert np.array_equal(np.sort(s._rhs_rows), np.arange(s.system_size))
    assert len(s._B_blocks) == 2 and sum(blk.nnz for _, _, blk in s._B_blocks) == s._Bp.nnz
    one = s.transfer(frames)                                # tiny: one thread
    assert np.abs(one - truth).max() < 1e-9 * bounding_box_diagonal(Vt)
    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(transfer, "_RHS_THREAD_MIN", 0)
        two = s.transfer(frames)
    finally:
        mp.undo()
    assert np.array_equal(one, two)                         # the same arithmetic per row


def test_locality_order_is_a_permutation_that_keeps_neighbours_close():
    rng = np.random.default_rng(5)
    P = rng.random((5000, 3)) * [3.0, 1.0, 0.5]
    order = transfer._locality_order(P)
    assert np.array_equal(np.sort(order), np.arange(len(P)))
    step = np.linalg.norm(np.diff(P[order], axis=0), axis=1).mean()
    assert step < 0.2 * np.linalg.norm(np.diff(P, axis=0), axis=1).mean()   # random order: far
    assert np.array_equal(transfer._locality_order(np.ones((4, 3))), np.arange(4))
    assert transfer._locality_order(np.zeros((0, 3))).size == 0


def test_set_up_arrays_released_by_transfer_are_remade_identically():
    """After the source operators and the first transfer() the own frames, P and A^T's free
    rows are released (memory, issue 14); solve() and editing remake the same arrays."""
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    frames = wobble(Vs, 3, amplitude=0.1)
    s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs, pinned=[3, 40])
    keep = s._frames.copy(), s._P.copy(), s._At_f.copy()
    X = s.transfer(frames, pinned_positions=Vt[[3, 40]])
    assert s._frames_kept is None and s._P_kept is None and s._At_f_kept is None
    assert np.array_equal(s._frames, keep[0]) and np.array_equal(s._P, keep[1])
    assert (s._At_f != keep[2]).nnz == 0 and s._At_f.shape == keep[2].shape
    Y = s.solve(deformation_gradients(Vs, Fs, frames), displacements=s.source_displacements(frames),
                pinned_positions=Vt[[3, 40]])
    assert np.abs(X - Y).max() < 1e-9 * bounding_box_diagonal(Vt)
    # given frames (editing) are the caller's: kept
    given = transfer.triangle_frames(Vt, Ft) * 1.01
    e = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs, target_frames=given)
    e.transfer(frames)
    assert e._frames_kept is not None and np.array_equal(e._frames, given[:, :, :2])


def test_batches_bounded_by_the_stacked_source_rows(monkeypatch):
    """A source larger than the target bounds the batch by its stacked rows (source vertices and
    the triangles the right-hand sides read); the frames do not depend on it."""
    Vt, Ft, Vs, Fs, _ = _two_spheres()                        # the dense mesh is the source
    m = len(Ft)
    pairs = np.stack([np.arange(4 * m), np.tile(np.arange(m), 4)], axis=1)
    frames = wobble(Vs, 9, amplitude=0.1)
    s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    whole = s.transfer(frames)
    rows = len(Vs) + len(s._src_tri)
    assert rows > s.n
    monkeypatch.setattr(transfer, "_STACKED_BYTES", 24 * rows * 2 + 1)
    assert s._frames_per_batch() == 2
    seen = []
    X = s.transfer(frames, progress=lambda f, msg: seen.append(f))
    assert len(seen) == 5
    assert np.abs(X - whole).max() < 1e-12 * bounding_box_diagonal(Vt)


def test_large_scratch_is_released_when_transfer_returns(monkeypatch):
    """transfer()'s batches share their scratch arrays; the large ones are released when the
    call returns (a kept solver holds none between calls), and the frames do not change."""
    Vs, Fs, Vt, Ft, pairs = _two_spheres()
    frames = wobble(Vs, 5, amplitude=0.1)
    s = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    X1 = s.transfer(frames)
    assert "stacked" in s._work._arrays                      # small: kept for the next call
    monkeypatch.setattr(transfer, "_KEEP_SCRATCH_BYTES", 1)
    X2 = s.transfer(frames)
    assert all(a.nbytes == 0 for w in (s._work, s._work_helper) for a in w._arrays.values())
    assert np.array_equal(X1, X2)


def test_the_right_hand_sides_worker_thread_ends_when_released():
    """release_worker_threads() (the add-on's unregister) ends the right-hand sides' worker
    thread; the next transfer makes it again and gives the same answer."""
    import os
    import threading
    from deformation_transfer.solver import transfer as tr
    V, F = icosphere(4)
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F)
    frames = wobble(V, 40)
    first = solver.transfer(frames)
    if (os.cpu_count() or 1) > 1:   # one CPU: the halves run on this thread, none is made
        assert [t for t in threading.enumerate() if t.name.startswith("deformation-transfer-rhs")]
    tr.release_worker_threads()
    assert not [t for t in threading.enumerate() if t.name.startswith("deformation-transfer-rhs")]
    np.testing.assert_array_equal(solver.transfer(frames), first)
    tr.release_worker_threads()
