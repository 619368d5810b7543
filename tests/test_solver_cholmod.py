"""CHOLMOD through ctypes (solver/cholmod.py, issue 14): the factor the "cholespy" backend makes
where the bundled library checks out. Its answers equal SuperLU's and cholespy's own to round-off,
on one thread and on two; it refactors, refuses what is not positive definite, frees its buffers;
and where it is not usable the backend falls back to cholespy's API. Also the transfer's streaming
API (``TransferSolver.streaming()``, ``transfer(out=...)``) built for long shots."""
import sys
import threading

import numpy as np
import pytest
import scipy.sparse as sp

from deformation_transfer.solver import MeshError, TransferSolver, bounding_box_diagonal, sparse, transfer
from solver_meshes import icosphere, midpoint_subdivide, rotation

cholmod = pytest.importorskip("deformation_transfer.solver.cholmod")
if not sparse.cholespy_available():
    pytest.skip("cholespy is not installed", allow_module_level=True)


def _spd(n=1500, seed=0):
    """A sparse SPD matrix with fill: a random graph Laplacian plus a positive diagonal (CSC)."""
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, 6 * n)
    j = (i + rng.integers(1, 40, 6 * n)) % n
    W = sp.coo_matrix((rng.random(6 * n), (i, j)), shape=(n, n))
    W = W + W.T
    L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    return sp.csc_matrix(L + sp.diags(0.1 + rng.random(n)))


@pytest.fixture
def threaded(monkeypatch):
    """Small systems on two threads too (the size threshold only saves time)."""
    monkeypatch.setattr(cholmod, "_THREAD_MIN", 0)


def test_the_bundled_library_is_used_on_linux():
    if not sys.platform.startswith("linux"):
        pytest.skip("the layout check is what decides elsewhere")
    assert cholmod.library() is not None
    assert isinstance(sparse.factorize(_spd(50), "cholespy"), cholmod.CholmodFactor)


@pytest.mark.parametrize("cols", [None, 1, 3, 4, 12, 13, 48])
def test_solutions_equal_superlu_on_one_and_two_threads(cols, threaded):
    if cholmod.library() is None:
        pytest.skip("CHOLMOD is not usable through ctypes here")
    A = _spd()
    rng = np.random.default_rng(1)
    B = rng.standard_normal(A.shape[0] if cols is None else (A.shape[0], cols))
    ref = sparse.SuperLUFactor(A).solve(B)
    scale = np.abs(ref).max()
    for threads in (1, 2):
        f = cholmod.CholmodFactor(A, threads=threads)
        X = f.solve(B)
        assert X.shape == B.shape
        assert np.abs(X - ref).max() <= 1e-10 * scale
        assert np.abs(A @ X - B).max() <= 1e-10 * np.abs(B).max() * 1e3
        if cols and cols > 4 and threads == 2:
            assert len(f._parts(cols)) == 2  # the columns really were shared out
    spy = sparse.CholespyFactor(A).solve(B)
    assert np.abs(X - spy).max() <= 1e-10 * scale


def test_out_with_any_strides_and_concurrent_callers(threaded):
    if cholmod.library() is None:
        pytest.skip("CHOLMOD is not usable through ctypes here")
    A = _spd(800, seed=2)
    f = cholmod.CholmodFactor(A)
    rng = np.random.default_rng(3)
    B = rng.standard_normal((800, 12))
    ref = sparse.SuperLUFactor(A).solve(B)
    big = np.zeros((800, 30))
    out = big[:, 5:17]  # a non-contiguous window of a larger array
    assert f.solve(B, out=out) is out
    assert np.abs(out - ref).max() <= 1e-10 * np.abs(ref).max()
    assert not big[:, :5].any() and not big[:, 17:].any()  # nothing outside the window
    results, errors = [None] * 4, []

    def call(i):
        try:
            results[i] = f.solve(B * (i + 1))
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
    ths = [threading.Thread(target=call, args=(i,)) for i in range(4)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    assert not errors
    for i, X in enumerate(results):
        assert np.abs(X - (i + 1) * ref).max() <= 1e-10 * (i + 1) * np.abs(ref).max()


def test_refactor_size_errors_and_buffers(threaded):
    if cholmod.library() is None:
        pytest.skip("CHOLMOD is not usable through ctypes here")
    A = _spd(600, seed=4)
    f = cholmod.CholmodFactor(A)
    B = np.random.default_rng(5).standard_normal((600, 6))
    A2 = A.copy()
    A2.data *= 3.0
    f.refactor(A2.data)
    assert np.abs(f.solve(B) - sparse.SuperLUFactor(A2).solve(B)).max() <= 1e-11 * np.abs(B).max()
    assert f.workspace_bytes() > 0
    f.drop_workspace()
    assert f.workspace_bytes() == 0
    assert np.abs(A2 @ f.solve(B) - B).max() <= 1e-10 * np.abs(B).max()
    # a tridiagonal matrix has no fill: L has exactly the lower triangle's nonzeros
    n = 200
    T = sp.csc_matrix(sp.diags([-np.ones(n - 1), 4 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]))
    size = cholmod.CholmodFactor(T).factor_size()
    assert size["lnz"] == sp.tril(T).nnz and not size["supernodal"]
    with pytest.raises(MeshError, match="not positive definite") as err:
        cholmod.CholmodFactor(sp.csc_matrix(T - 10 * sp.identity(n)))
    assert "\n" not in str(err.value)


def test_falls_back_to_cholespys_api(monkeypatch):
    A = _spd(300, seed=6)
    B = np.random.default_rng(7).standard_normal((300, 5))
    monkeypatch.setattr(cholmod, "_lib", False)  # "not usable here"
    f = sparse.factorize(A, "cholespy")
    assert isinstance(f, sparse.CholespyFactor) and f.name == "cholespy"
    assert np.abs(A @ f.solve(B) - B).max() <= 1e-10 * np.abs(B).max() * 1e3


def test_the_layout_check_refuses_what_it_does_not_know():
    import ctypes
    blank = ctypes.create_string_buffer(cholmod._COMMON_BYTES)
    assert not cholmod._defaults_hold(cholmod._Common.from_buffer(blank))


# ------------------------------------------------------------------ streaming a long shot

def _problem(k=21):
    Vs, Fs = icosphere(2)
    Vt, Ft = midpoint_subdivide(Vs, Fs)
    m = len(Fs)
    pairs = np.stack([np.tile(np.arange(m), 4), np.arange(4 * m)], axis=1)
    frames = np.array([Vs @ rotation([0, 0.3, 1], 0.07 * f).T * (1 + 0.01 * f) + [0.1 * f, 0, 0]
                       for f in range(k)])
    exact = np.array([midpoint_subdivide(fr, Fs)[0] for fr in frames])
    return TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs), frames, exact, Vt


def test_streaming_with_one_output_array_gives_the_exact_frames(monkeypatch):
    monkeypatch.setattr(transfer, "_KEEP_SCRATCH_BYTES", 0)  # every scratch array counts as large
    solver, frames, exact, Vt = _problem()
    plain = solver.transfer(frames)
    assert not solver._work._arrays  # dropped after a call outside streaming()
    out = np.full((8, solver.n, 3), np.nan)
    got = []
    with solver.streaming() as s:
        assert s is solver
        for start in range(0, len(frames), 8):
            batch = frames[start:start + 8]
            Y = solver.transfer(batch, out=out[:len(batch)])
            assert np.shares_memory(Y, out)
            assert solver._work._arrays  # kept for the next batch
            got.append(Y.copy())
    assert not solver._work._arrays
    factor = solver._factor
    assert getattr(factor, "workspace_bytes", lambda: 0)() == 0
    got = np.concatenate(got)
    diag = bounding_box_diagonal(Vt)
    assert np.abs(got - plain).max() <= 1e-12 * diag
    assert np.abs(got - exact).max() <= 1e-9 * diag
    one = np.empty((solver.n, 3))
    assert solver.transfer(frames[3], out=one) is one
    assert np.abs(one - exact[3]).max() <= 1e-9 * diag


@pytest.mark.parametrize("bad", [np.empty((2, 5, 3)), np.empty((3, 0, 3)), "float32", "fortran", "list"])
def test_a_wrong_output_array_is_refused_before_any_work(bad):
    solver, frames, _, _ = _problem(3)
    if isinstance(bad, str):
        bad = {"float32": lambda: np.empty((3, solver.n, 3), dtype=np.float32),
               "fortran": lambda: np.asfortranarray(np.empty((3, solver.n, 3))),
               "list": lambda: np.zeros((3, solver.n, 3)).tolist()}[bad]()
    with pytest.raises(MeshError, match="out must be"):
        solver.transfer(frames, out=bad)
    with pytest.raises(MeshError, match="out must be"):
        solver.transfer(frames[0], out=[[0.0] * 3] * solver.n)  # one frame: an array or nothing
