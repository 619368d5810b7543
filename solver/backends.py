"""Sparse symmetric positive-definite factorizations with a common ``solve(B)`` interface.

Backends: ``"superlu"`` (scipy's SuperLU in symmetric mode, always available) and ``"cholespy"``
(CHOLMOD through the optional ``cholespy`` package). ``"auto"`` prefers cholespy when importable.
"""
import contextlib

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import DeformationTransferError, MeshError

BACKENDS = ("superlu", "cholespy")

# Right-hand-side columns per back-substitution call. Small blocks keep the dense block in cache
# while the factor streams past: on a 22k-vertex target 12 columns at a time are ~3x faster per
# column than 144 (measured for both backends).
RHS_BLOCK = 12

_blas_controller = None


def _single_threaded_blas():
    """Context limiting BLAS to one thread, if threadpoolctl is available (else a no-op).

    SuperLU's back-substitution calls BLAS on tiny supernode blocks, where threads only add
    synchronisation: on two cores one thread is about three times faster.
    """
    global _blas_controller
    if _blas_controller is None:
        try:
            from threadpoolctl import ThreadpoolController
            _blas_controller = ThreadpoolController()
        except Exception:  # absent in some Blender installs
            _blas_controller = False
    if _blas_controller is False:
        return contextlib.nullcontext()
    return _blas_controller.limit(limits=1, user_api="blas")


def cholespy_available():
    try:
        import cholespy  # noqa: F401
    except Exception:
        return False
    return True


def resolve_backend(backend):
    """Map ``"auto"`` to the fastest available backend; validate explicit choices."""
    if backend in (None, "auto"):
        return "cholespy" if cholespy_available() else "superlu"
    if backend not in BACKENDS:
        raise DeformationTransferError(f"unknown solver backend {backend!r}; choose one of auto, {', '.join(BACKENDS)}")
    if backend == "cholespy" and not cholespy_available():
        raise DeformationTransferError("solver backend 'cholespy' was requested but the cholespy package is not installed")
    return backend


class SuperLUFactor:
    """SuperLU on a symmetric matrix: symmetric ordering, no pivoting off the diagonal."""

    name = "superlu"

    def __init__(self, L):
        L = sp.csc_matrix(L)
        try:
            self._lu = spla.splu(L, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options=dict(SymmetricMode=True))
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise MeshError(f"the transfer system is singular ({exc}); check for unpaired loose geometry") from exc

    def solve(self, B):
        B = np.asarray(B, dtype=np.float64)
        with _single_threaded_blas():
            if B.ndim == 1:
                return self._lu.solve(B)
            X = np.empty(B.shape)  # C order, like the other backend: callers copy rows of it
            for start in range(0, B.shape[1], RHS_BLOCK):
                X[:, start:start + RHS_BLOCK] = self._lu.solve(np.asfortranarray(B[:, start:start + RHS_BLOCK]))
            return X


class CholespyFactor:
    """CHOLMOD supernodal Cholesky via cholespy; right-hand sides solved in blocks."""

    name = "cholespy"
    _block = RHS_BLOCK

    def __init__(self, L):
        from cholespy import CholeskySolverD, MatrixType

        L = sp.coo_matrix(L)
        self.n = L.shape[0]
        try:
            self._solver = CholeskySolverD(self.n, L.row.astype(np.int32), L.col.astype(np.int32),
                                           L.data.astype(np.float64), MatrixType.COO)
        except Exception as exc:
            raise MeshError(f"the transfer system could not be factored ({exc})") from exc

    def solve(self, B):
        B = np.asarray(B, dtype=np.float64)
        vector = B.ndim == 1
        B2 = B.reshape(self.n, -1)
        X = np.empty_like(B2)
        for start in range(0, B2.shape[1], self._block):
            b = np.ascontiguousarray(B2[:, start:start + self._block])
            x = np.empty_like(b)
            self._solver.solve(b, x)
            X[:, start:start + self._block] = x
        return X[:, 0] if vector else X


def factorize(L, backend="auto"):
    """Factor the SPD sparse matrix ``L`` (n, n) with the chosen backend; returns an object with ``solve``."""
    backend = resolve_backend(backend)
    if L.shape[0] == 0:
        return _EmptyFactor()
    return CholespyFactor(L) if backend == "cholespy" else SuperLUFactor(L)


class _EmptyFactor:
    name = "none"

    def solve(self, B):
        return np.asarray(B, dtype=np.float64).copy()
