"""The first transfer's factorization on a worker thread and the pipelined transfer() (issue 13):
the same answers as the one-thread path (checked against exact truths), errors and cancelling
reach the caller, and the normal matrix assembled from element matrices is A^T W A."""
import numpy as np
import pytest
import scipy.sparse as sp

from deformation_transfer.solver import Cancelled, MeshError, TransferSolver, bounding_box_diagonal
from deformation_transfer.solver import sparse, transfer
from deformation_transfer.solver.sparse import BackgroundFactor
from solver_meshes import icosphere, midpoint_subdivide, rotation, wobble


def _two_part_problem(k=40):
    """Two spheres (two target components) and k source frames: more than two frame batches."""
    V1, F1 = icosphere(2)
    V2, F2 = icosphere(1)
    Vs = np.vstack([V1, V2 * 0.5 + [3, 0, 0]])
    Fs = np.vstack([F1, F2 + len(V1)])
    Vt, Ft = midpoint_subdivide(Vs, Fs)  # the same surface, finer: the exact answer is known
    m = len(Fs)
    pairs = np.stack([np.tile(np.arange(m), 4), np.arange(4 * m)], axis=1)
    frames = np.empty((k, len(Vs), 3))
    for f in range(k):
        frames[f] = Vs @ rotation([0, 0.3, 1], 0.05 * f).T * (1 + 0.01 * f) + [0.1 * f, 0, 0.02 * f]
    exact = np.array([midpoint_subdivide(fr, Fs)[0] for fr in frames])
    return Vs, Fs, Vt, Ft, pairs, frames, exact


@pytest.mark.parametrize("backend", ["superlu", "auto"])
def test_background_factor_and_pipeline_give_the_exact_frames(backend):
    Vs, Fs, Vt, Ft, pairs, frames, exact = _two_part_problem()
    assert len(frames) > 2 * transfer.FRAME_BATCH  # several batches in flight
    sync = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs, backend=backend)
    bg = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs, backend=backend,
                        factor_in_background=True)
    assert isinstance(bg._factor, BackgroundFactor) and bg.backend == sync.backend
    seen = []
    X = bg.transfer(frames, progress=lambda f, msg: seen.append(f))
    diag = bounding_box_diagonal(Vt)
    assert np.abs(X - exact).max() < 1e-8 * diag
    assert np.abs(X - sync.transfer(frames)).max() < 1e-12 * diag
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) == -(-len(frames) // transfer.FRAME_BATCH)
    assert bg.timings["factor"] > 0 and bg.timings["solve"] > 0
    # the other entry points wait for the background factor too
    Y = bg.transfer(frames[3])
    assert np.abs(Y - exact[3]).max() < 1e-8 * diag


@pytest.mark.parametrize("backend", ["superlu", "auto"])
def test_pipeline_with_pins_matches_the_frames(backend):
    V, F = icosphere(2)
    frames = wobble(V, 2 * transfer.FRAME_BATCH + 3)
    pins = np.array([30, 5, 30, 12])
    pos = frames[:, pins] + 0.0
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F, pinned=pins,
                            backend=backend, factor_in_background=True)
    X = solver.transfer(frames, pinned_positions=pos)
    assert np.array_equal(X[:, pins], pos)
    assert np.abs(X - frames).max() < 1e-8


def test_a_factorization_error_reaches_the_caller(monkeypatch):
    def broken(L, backend="auto", positions=None):
        raise MeshError("the transfer system is singular (test)")
    monkeypatch.setattr(sparse, "factorize", broken)
    V, F = icosphere(1)
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F, factor_in_background=True)
    for _ in range(2):  # every later solve raises it too
        with pytest.raises(MeshError, match="singular"):
            solver.transfer(wobble(V, 40))
    with pytest.raises(ValueError, match="unknown solver backend"):  # refused at once, on this thread
        TransferSolver(V, F, None, backend="magic", factor_in_background=True)


@pytest.mark.parametrize("backend", ["superlu", "auto"])
def test_cancel_during_the_pipeline_stops_and_the_solver_stays_usable(backend):
    V, F = icosphere(2)
    frames = wobble(V, 5 * transfer.FRAME_BATCH)
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F, backend=backend,
                            factor_in_background=True)
    calls = []

    def progress(fraction, message):
        calls.append(fraction)
        if len(calls) == 2:
            raise Cancelled("Cancelled by the user")
    with pytest.raises(Cancelled):
        solver.transfer(frames, progress=progress)
    assert len(calls) == 2
    X = solver.transfer(frames)
    assert np.abs(X - frames).max() < 1e-8


def test_normal_matrix_is_at_w_a_and_its_free_block_is_factored():
    V, F = icosphere(2)
    rng = np.random.default_rng(3)
    V = V + rng.normal(scale=0.03, size=V.shape)
    pairs = np.stack([rng.integers(0, len(F), 2 * len(F)), rng.integers(0, len(F), 2 * len(F))], 1)
    solver = TransferSolver(V, F, pairs, pinned=[4, 9])
    # independent A: one row per (triangle, in-plane column j), T_t = [x2-x1, x3-x1] M_t
    M, _ = solver._operators(solver._frames)
    nj = M.shape[2]
    rows, cols, vals = [], [], []
    for t in range(len(F)):
        for j in range(nj):
            r = t * nj + j
            for a, v in enumerate((-(M[t, 0, j] + M[t, 1, j]), M[t, 0, j], M[t, 1, j])):
                rows.append(r), cols.append(F[t, a]), vals.append(v)
    A = sp.csr_matrix((vals, (rows, cols)), shape=(len(F) * nj, len(V)))
    L = (A.T @ sp.diags(np.repeat(solver.weights, nj)) @ A).toarray()
    scale = np.abs(L).max()
    assert np.abs(solver.normal_matrix.toarray() - L).max() < 1e-12 * scale
    free, fixed = solver._free, solver._fixed
    assert np.abs(solver._split.K_ff.toarray() - L[np.ix_(free, free)]).max() < 1e-12 * scale
    assert np.abs(solver._split.K_fx.toarray() - L[np.ix_(free, fixed)]).max() < 1e-12 * scale
    assert np.abs(solver._At_f.toarray() - A.T.toarray()[free]).max() < 1e-12 * np.abs(A).max()


@pytest.mark.parametrize("cancel", [False, True])
def test_superlu_pipeline_leaves_the_blas_thread_limits_as_they_were(cancel):
    threadpoolctl = pytest.importorskip("threadpoolctl")
    before = [(i["filepath"], i["num_threads"]) for i in threadpoolctl.threadpool_info()]
    V, F = icosphere(2)
    frames = wobble(V, 4 * transfer.FRAME_BATCH + 5)
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F, backend="superlu",
                            factor_in_background=True)

    def progress(fraction, message):
        if cancel and fraction > 0.3:
            raise Cancelled("Cancelled by the user")
    if cancel:
        with pytest.raises(Cancelled):
            solver.transfer(frames, progress=progress)
    else:
        X = solver.transfer(frames, progress=progress)
        assert np.abs(X - frames).max() < 1e-8
    after = [(i["filepath"], i["num_threads"]) for i in threadpoolctl.threadpool_info()]
    assert after == before


@pytest.mark.parametrize("first_out", ["first_in", "second_in"])
def test_blas_limit_of_two_overlapping_threads_is_restored_once_both_leave(first_out):
    """The one-thread BLAS limit is process-wide: two threads whose limits overlap (a
    background factorization beside a solve) share it, and the caller's setting comes back
    when the last one leaves, whichever leaves first; inside, BLAS has one thread."""
    import threading
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from deformation_transfer.solver.sparse import single_threaded_blas

    def blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        before = blas_threads()
        entered = [threading.Event(), threading.Event()]
        leave = [threading.Event(), threading.Event()]
        inside = []

        def hold(k):
            with single_threaded_blas():
                entered[k].set()
                leave[k].wait(10)
                inside.append(blas_threads())

        threads = [threading.Thread(target=hold, args=(k,)) for k in (0, 1)]
        threads[0].start()
        assert entered[0].wait(10)
        threads[1].start()
        assert entered[1].wait(10)
        order = (0, 1) if first_out == "first_in" else (1, 0)
        leave[order[0]].set()
        threads[order[0]].join(10)
        assert blas_threads() == [1] * len(before)       # the other one is still inside
        leave[order[1]].set()
        threads[order[1]].join(10)
        assert inside == [[1] * len(before)] * 2
        assert blas_threads() == before


def test_auto_in_the_background_takes_a_backend_that_releases_the_gil(monkeypatch):
    """The worker thread's factor must not hold the GIL (the caller's thread works beside it):
    "auto" there is CHOLMOD through ctypes where its library checks out, else SuperLU, even when
    cholespy's own API (which holds the GIL) is importable."""
    from deformation_transfer.solver import cholmod
    V, F = icosphere(2)
    K = sp.csc_matrix(sp.eye(len(V)) * 2.0)
    usable = sparse.cholespy_available() and cholmod.library() is not None
    assert sparse.resolve_backend("auto", in_background=True) == ("cholespy" if usable else "superlu")
    bg = BackgroundFactor(K, "auto")
    assert bg.name == ("cholespy" if usable else "superlu")
    if usable:
        assert isinstance(bg.result(), cholmod.CholmodFactor)
    monkeypatch.setattr(cholmod, "library", lambda: None)
    bg = BackgroundFactor(K, "auto")
    assert bg.name == "superlu" and isinstance(bg.result(), sparse.SuperLUFactor)
    b = np.arange(len(V), dtype=float)
    assert np.allclose(bg.solve(b), b / 2.0)
    # the foreground rule is unchanged, and an explicit choice is kept in the background
    assert sparse.resolve_backend("auto") == ("cholespy" if sparse.cholespy_available() else "superlu")
    assert BackgroundFactor(K, "superlu").name == "superlu"
