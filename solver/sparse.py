"""The one entry for sparse symmetric positive-definite solves (transfer, fitting, editing).

This module owns:

* the factorization backends, by name (:data:`BACKENDS`): ``"multifrontal"`` (numpy/LAPACK fronts
  on SuperLU's minimum degree order, a geometric nested dissection of the unknowns' positions as
  the fallback, :mod:`.multifrontal`; always available), ``"cholespy"`` (CHOLMOD through the optional cholespy package) and ``"superlu"``
  (scipy's SuperLU in symmetric mode, always available);
* the ``"auto"`` rule (:func:`resolve_backend`), one rule for every caller;
* the BLAS thread limit (:func:`single_threaded_blas`), applied around every factor and solve;
* the split of the unknowns into free and fixed ones (:class:`FixedFreeSplit`);
* a factorization on a worker thread (:class:`BackgroundFactor`, issue 13: the first transfer's
  factor overlaps its right-hand sides).

Every factor has ``name``, ``solve(B)`` for B (N,) or (N, k) -> same shape (those with
``solves_into = True`` also ``solve(B, out=array)``, writing into a given array), and
``refactor(data)`` for new values on the same sparsity pattern (``data`` aligned with the CSC
``A.data`` the factor was made from; the multifrontal backend keeps its symbolic analysis).
"""
import contextlib
import threading
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import DeformationTransferError, MeshError

#: every name ``backend=`` / ``--backend`` accepts, in every front end and core entry point
BACKENDS = ("auto", "multifrontal", "cholespy", "superlu")

# Right-hand-side columns per back-substitution call for SuperLU and CHOLMOD. Small blocks keep
# the dense block in cache while the factor streams past: on a 22k-vertex target 12 columns at a
# time are ~3x faster per column than 144 (measured for both backends).
RHS_BLOCK = 12

_blas_controller = None
_blas_lock = threading.Lock()
_blas_users = 0          # threads inside single_threaded_blas() now
_blas_limiter = None     # the limit they share, restored by the last one out


@contextlib.contextmanager
def single_threaded_blas():
    """Context limiting BLAS to one thread, if threadpoolctl is available (else a no-op).

    The factor kernels here call BLAS on small blocks (SuperLU's supernodes, the multifrontal
    fronts), where threads only add synchronisation: on two cores one thread is about three
    times faster. The limit is process-wide, so it is shared: the first thread in sets it and
    the last one out restores the caller's setting (nested save-and-restore from two threads,
    a background factorization beside a solve, could otherwise leave BLAS at one thread after
    both are done). The controller (library discovery) is made once.
    """
    global _blas_controller, _blas_users, _blas_limiter
    with _blas_lock:
        if _blas_controller is None:
            try:
                from threadpoolctl import ThreadpoolController
                _blas_controller = ThreadpoolController()
            except Exception:  # absent in some Blender installs
                _blas_controller = False
        if _blas_controller is not False:
            if _blas_users == 0:
                _blas_limiter = _blas_controller.limit(limits=1, user_api="blas")
            _blas_users += 1
    if _blas_controller is False:
        yield
        return
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0:
                _blas_limiter.restore_original_limits()
                _blas_limiter = None


def cholespy_available():
    try:
        import cholespy  # noqa: F401
    except Exception:
        return False
    return True


def resolve_backend(backend, refactored=False, in_background=False):
    """The backend for ``backend`` (one of :data:`BACKENDS`, or None = "auto"); raises
    DeformationTransferError (one line) for an unknown name or an unavailable cholespy.

    The "auto" rule, the same for every caller: a matrix that is **refactored** with new values
    on the same pattern (the fitting: once per weight step) gets "multifrontal", whose symbolic
    analysis is reused and whose fronts run on numpy's optimised LAPACK; a matrix **factored
    once** and solved for many right-hand sides (transfer, editing, live preview) gets "cholespy"
    when it is importable, else "superlu". Measured on the 2-core development machine (min of 3,
    bench/bench_solver.py and bench/bench_correspondence.py): transfer build+factor / per frame,
    camel 22k v: cholespy 0.29 s / 4.2 ms, multifrontal 0.33 s / 4.4 ms, superlu 0.24 s / 5.4 ms;
    lion 5k v: cholespy 0.06 s / 0.95 ms, multifrontal 0.08 s / 1.3 ms; whole horse->camel fit:
    multifrontal 2.6 s, cholespy 4.5 s (the bundled cholespy wheel ships reference BLAS, slow in
    the fitting's repeated numeric factorizations).

    **in_background**: the factor is made and solved on a worker thread while Python work runs
    beside it (:class:`BackgroundFactor`); "auto" then takes cholespy only where its CHOLMOD is
    called through ctypes (:mod:`.cholmod`, which releases the GIL), else SuperLU, which releases
    it too (cholespy's own API holds it, so nothing would run beside it).
    """
    if backend in (None, "auto"):
        if refactored:
            return "multifrontal"
        if in_background:
            from . import cholmod
            return "cholespy" if cholmod.library() is not None else "superlu"  # (None without cholespy)
        return "cholespy" if cholespy_available() else "superlu"
    if backend not in BACKENDS:
        raise DeformationTransferError(f"unknown solver backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "cholespy" and not cholespy_available():
        raise DeformationTransferError(
            "solver backend 'cholespy' was requested but the cholespy package is not installed")
    return backend


class SuperLUFactor:
    """SuperLU on a symmetric matrix: symmetric ordering, no pivoting off the diagonal."""

    name = "superlu"

    def __init__(self, A):
        self._A = sp.csc_matrix(A)
        self.refactor(self._A.data)

    def refactor(self, data):
        A = sp.csc_matrix((np.asarray(data, dtype=np.float64), self._A.indices, self._A.indptr),
                          shape=self._A.shape)
        try:
            self._lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options=dict(SymmetricMode=True))
        except RuntimeError as exc:  # "Factor is exactly singular"
            if "MALLOC" in str(exc):  # SuperLU words running out of memory as a RuntimeError
                raise MemoryError(f"SuperLU could not allocate its factor ({exc})") from exc
            raise MeshError(f"the system is singular ({exc}); check for unpaired loose geometry") from exc
        return self

    solves_into = True  # solve(B, out=...) writes the solutions into a given array

    def solve(self, B, out=None):
        B = np.asarray(B, dtype=np.float64)
        with single_threaded_blas():
            if B.ndim == 1:
                x = self._lu.solve(B)
                if out is not None:
                    out[...] = x
                    return out
                return x
            # C order, like the other backends: callers copy rows of it
            X = np.empty(B.shape) if out is None else out
            for start in range(0, B.shape[1], RHS_BLOCK):
                X[:, start:start + RHS_BLOCK] = self._lu.solve(np.asfortranarray(B[:, start:start + RHS_BLOCK]))
            return X


class CholespyFactor:
    """CHOLMOD supernodal Cholesky via cholespy; right-hand sides solved in blocks."""

    name = "cholespy"
    solves_into = True  # solve(B, out=...) writes the solutions into a given array

    def __init__(self, A):
        self._A = sp.csc_matrix(A)
        self.n = self._A.shape[0]
        self.refactor(self._A.data)

    def refactor(self, data):
        from cholespy import CholeskySolverD, MatrixType
        A = self._A
        # COO triplets (as the first version did): handed a CSC matrix, cholespy 2.2 corrupted
        # the heap on small systems (a 3x3 block: "mremap_chunk(): invalid pointer" under
        # PYTHONMALLOC=debug, a segfault in Blender 4.3.2)
        rows = A.indices.astype(np.int32)  # a copy: cholespy gets raw pointers
        cols = np.repeat(np.arange(self.n, dtype=np.int32), np.diff(A.indptr))
        try:
            self._solver = CholeskySolverD(self.n, rows, cols,
                                           np.ascontiguousarray(data, dtype=np.float64), MatrixType.COO)
        except Exception as exc:
            raise MeshError(f"the system could not be factored ({exc})") from exc
        return self

    def solve(self, B, out=None):
        """Solutions of B (N,) or (N, c); ``out``: an optional (N, c) float64 array (any strides)
        the solutions are written into (then returned). One pair of block buffers serves every
        block of RHS_BLOCK columns (no per-block allocation), and a block that is already a
        C-contiguous whole (c <= RHS_BLOCK) goes to CHOLMOD without a copy."""
        B = np.asarray(B, dtype=np.float64)
        vector = B.ndim == 1
        B2 = B.reshape(self.n, -1)
        c = B2.shape[1]
        X = np.empty_like(B2) if out is None else out.reshape(self.n, c)
        if c <= RHS_BLOCK and X.flags.c_contiguous and B2.flags.c_contiguous:
            self._solver.solve(B2, X)
            return out if out is not None else (X[:, 0] if vector else X)
        width = min(c, RHS_BLOCK)
        bbuf, xbuf = np.empty((self.n, width)), np.empty((self.n, width))
        for start in range(0, c, RHS_BLOCK):
            w = min(RHS_BLOCK, c - start)
            b, x = (bbuf, xbuf) if w == width else (np.empty((self.n, w)), np.empty((self.n, w)))
            np.copyto(b, B2[:, start:start + w])
            self._solver.solve(b, x)
            X[:, start:start + w] = x
        if out is not None:
            return out
        return X[:, 0] if vector else X


class MultifrontalFactor:
    """:class:`.multifrontal.MultifrontalCholesky` behind the common interface; the symbolic
    analysis (nested dissection of ``positions`` (N, 3)) is made once, ``refactor`` is numeric."""

    name = "multifrontal"

    def __init__(self, A, positions):
        from .multifrontal import MultifrontalCholesky
        A = sp.csc_matrix(A)
        A.sort_indices()
        if positions is None or np.shape(positions) != (A.shape[0], 3):
            raise TypeError(f"the multifrontal backend needs ({A.shape[0]}, 3) positions of the unknowns")
        with single_threaded_blas():
            self._mf = MultifrontalCholesky(A, np.asarray(positions, dtype=np.float64))
        self.refactor(A.data)

    def refactor(self, data):
        with single_threaded_blas():
            self._mf.factor(data)
        return self

    def solve(self, B):
        with single_threaded_blas():
            return self._mf.solve(B)


class _EmptyFactor:
    name = "none"

    def refactor(self, data):
        return self

    def solve(self, B):
        return np.asarray(B, dtype=np.float64).copy()


def factorize(A, backend="auto", positions=None, refactored=False):
    """Factor the SPD sparse matrix ``A`` (N, N) with the chosen backend (see :data:`BACKENDS`).

    positions: (N, 3) a position per unknown (vertex, fourth vertex or triangle centroid), used by
    the multifrontal backend's nested dissection. refactored: the caller will ``refactor`` with
    new values (it picks "auto"'s backend, :func:`resolve_backend`). Returns a factor (``name``,
    ``solve(B)``, ``refactor(data)``). Raises MeshError (one line) when it cannot be factored.
    """
    backend = resolve_backend(backend, refactored)
    if A.shape[0] == 0:
        return _EmptyFactor()
    if backend == "multifrontal":
        return MultifrontalFactor(A, positions)
    if backend == "cholespy":
        from . import cholmod  # the same CHOLMOD without cholespy's GIL, where its library checks out
        return cholmod.CholmodFactor(A) if cholmod.library() is not None else CholespyFactor(A)
    return SuperLUFactor(A)


class FixedFreeSplit:
    """A symmetric system ``K x = b`` (N unknowns) with some unknowns fixed (their values given).

    free (f,), fixed (q,): disjoint sorted int64 index arrays (unknowns in neither take no part:
    loose vertices, fourth vertices of skipped triangles). ``K_ff`` (f, f) CSC (sorted indices) is
    what gets factored; ``K_fx`` (f, q) CSR moves the fixed values to the right-hand side. Made from
    the whole matrix (:meth:`of_matrix`) or straight from element matrices (:meth:`of_elements`).
    """

    def __init__(self, free, fixed, K_ff, K_fx):
        self.free = np.asarray(free, dtype=np.int64)
        self.fixed = np.asarray(fixed, dtype=np.int64)
        self.free_is_prefix = bool(len(self.free) == 0 or self.free[-1] == len(self.free) - 1)
        self.K_ff, self.K_fx = K_ff, K_fx

    @classmethod
    def of_matrix(cls, K, free, fixed):
        """The split of the assembled (N, N) sparse matrix K."""
        free, fixed = np.asarray(free, dtype=np.int64), np.asarray(fixed, dtype=np.int64)
        K_f = sp.csr_matrix(K)[free]
        K_ff = K_f[:, free].tocsc()
        K_ff.sort_indices()
        return cls(free, fixed, K_ff, K_f[:, fixed].tocsr())

    @classmethod
    def of_elements(cls, n_unknowns, cols, K_e, free, fixed):
        """The split of K = sum over elements e of K_e[e] at rows/columns ``cols[e]``, assembled
        straight into its blocks (no whole matrix, no row/column selection afterwards).

        cols (E, a) int unknowns per element, K_e (E, a, a) element matrices. Also returns
        ``loc`` (E, a): each element unknown's index among the free ones (>= 0), ``-1 - i`` for
        the i-th fixed one, a large negative number for unknowns in neither.
        """
        free, fixed = np.asarray(free, dtype=np.int64), np.asarray(fixed, dtype=np.int64)
        Nf, Nx, a = len(free), len(fixed), K_e.shape[1]
        idx = np.int32 if max(n_unknowns, K_e.size) < 2 ** 31 - 1 else np.int64
        unused = np.iinfo(idx).min
        where = np.full(n_unknowns, unused, dtype=idx)
        where[free] = np.arange(Nf, dtype=idx)
        where[fixed] = -1 - np.arange(Nx, dtype=idx)
        loc = where[cols]
        ri = np.repeat(loc, a, axis=1).reshape(-1)
        ci = np.tile(loc, (1, a)).reshape(-1)
        kv = K_e.reshape(-1)
        # Element entries that are exactly 0 (the full system's fourth-vertex terms) are left
        # out: kept, they are structural nonzeros, and SuperLU's minimum degree order then fills
        # ~10x more (measured: full-system lion factor 0.24 s with them, 0.028 s without).
        nz = kv != 0
        ff = (ri >= 0) & (ci >= 0) & nz
        # CSC with sorted, summed entries (handed unsorted triplets with repeats, cholespy holds
        # the GIL for most of its factorization: measured, 330 of 395 ms)
        K_ff = sp.csc_matrix((kv[ff], (ri[ff], ci[ff])), shape=(Nf, Nf))
        K_ff.sort_indices()
        fx = (ri >= 0) & (ci < 0) & (ci != unused) & nz  # (an unused unknown is in neither block)
        K_fx = sp.csr_matrix((kv[fx], (ri[fx], -1 - ci[fx])), shape=(Nf, Nx))
        return cls(free, fixed, K_ff, K_fx), loc

    def reduce(self, b, x_fixed):
        """Right-hand side of the free unknowns: b (f, c) minus K_fx @ x_fixed (q, c)."""
        return b - self.K_fx @ x_fixed if len(self.fixed) else b

    def scatter(self, x_free, x_fixed, out):
        """Write x_free (f, c) and x_fixed (q, c) into ``out`` (N', c), N' >= max index + 1; other
        rows are left as they are. Returns ``out``."""
        if self.free_is_prefix:
            out[:len(self.free)] = x_free
        else:
            out[self.free] = x_free
        out[self.fixed] = x_fixed
        return out


def with_stored_diagonal(A):
    """(A', diag_pos): the CSC matrix A (n, n) with every diagonal entry stored (a 1e-300 added
    where the pattern lacks one, so the diagonal can be changed in place) and the (n,) positions of
    the diagonal entries in ``A'.data``."""
    n = A.shape[0]
    A = sp.csc_matrix(A) + sp.csc_matrix((np.full(n, 1e-300), (np.arange(n), np.arange(n))), shape=(n, n))
    A.sort_indices()
    colidx = np.repeat(np.arange(n), np.diff(A.indptr))
    diag_pos = np.flatnonzero(A.indices == colidx)
    assert diag_pos.size == n
    return A, diag_pos


# ------------------------------------------------------------------ a factor made on a worker thread
# A thread only helps when the factorization releases the GIL: scipy's SuperLU does (its
# factorization and back-substitutions run beside numpy work on the caller's thread), cholespy
# does not (measured: a pure-Python loop on another thread stalls for 330 of a 395 ms CHOLMOD
# factorization, and for most of each back-substitution). So the transfer with the background
# factor is fastest with ``backend="superlu"`` on a machine with a free core (the shape-key job,
# 22k target vertices: 0.43 s against 0.47 s with cholespy); with cholespy it costs about what the
# one-thread path costs.

class BackgroundFactor:
    """``factorize(L, backend)`` started on a daemon thread at construction.

    L: scipy sparse (N, N) SPD matrix (not modified; the caller must not modify it either until
    :meth:`result` returns). ``timings``: optional dict; ``timings["factor"]`` is set to the
    seconds the factorization took on the worker (not the wall time it cost the caller).
    The backend name is resolved (and an unknown or missing backend refused, ``ValueError``)
    at once, on the caller's thread, with :func:`resolve_backend`'s ``in_background`` rule.
    """

    def __init__(self, L, backend="auto", timings=None, positions=None):
        self.name = resolve_backend(backend, in_background=True) if L.shape[0] else "none"
        backend = self.name if L.shape[0] else backend
        self._timings = timings
        self._factor = None
        self._error = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(L, backend, positions), daemon=True,
                                        name="deformation-transfer-factor")
        self._thread.start()

    def _run(self, L, backend, positions):
        t0 = time.perf_counter()
        try:
            # one BLAS thread: the caller's thread uses the other core (SuperLU's factorization of
            # a 22k-vertex system: 72 ms with one thread, 100 ms with two beside numpy work)
            with single_threaded_blas():
                self._factor = factorize(L, backend, positions)
        except BaseException as exc:  # re-raised on the caller's thread by result()
            self._error = exc
        finally:
            if self._timings is not None:
                self._timings["factor"] = time.perf_counter() - t0
            self._done.set()

    @property
    def ready(self):
        """True once the factorization has finished (successfully or not)."""
        return self._done.is_set()

    @property
    def finished(self):
        """The factorization if it has finished without an error, else None (does not wait)."""
        return self._factor if self._done.is_set() and self._error is None else None

    def result(self):
        """The factorization (waits for it); raises the factorization's error, if any."""
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._factor

    def solve(self, B):
        """``result().solve(B)``: (N,) or (N, c) right-hand sides -> solutions of the same shape."""
        return self.result().solve(B)
