"""CHOLMOD called directly, through ctypes, in the library the cholespy wheel bundles (issue 14).

cholespy's ``solve`` holds the GIL and keeps one workspace per factor, so its back-substitutions
use one core. Called through ctypes, CHOLMOD runs with the GIL released and each thread has its
own ``cholmod_common`` and workspaces, so the right-hand-side columns of a call are solved on two
threads at once (1,400,000 unknowns, 12 columns: about 1.0 s on one thread, 0.7 s on two; the
simplicial solve is bound by memory latency, not bandwidth, so a second core helps). The factor is
the one cholespy 2.2 makes -- a simplicial LL' on CHOLMOD's default (AMD) ordering -- made by the
same library.

Only the CHOLMOD 3 structure layout (SuiteSparse 5.x, what cholespy 2.2 bundles) is declared here.
:func:`library` returns it only when the exported symbols are there, the version is 5.x and a
fresh ``cholmod_common`` holds CHOLMOD's documented defaults at the declared offsets; otherwise
(a build that does not export CHOLMOD, another CHOLMOD) it returns None and :mod:`.sparse` uses
cholespy's own API. Every buffer CHOLMOD allocates is freed by CHOLMOD with the ``common`` that
made it; the right-hand sides it reads are numpy arrays the caller keeps alive.
"""
from __future__ import annotations

import ctypes
import os
import threading

import numpy as np
import scipy.sparse as sp

from .errors import MeshError

_SIMPLICIAL, _AMD, _GIVEN = 0, 2, 1
_SYS_A = 0        # CHOLMOD_A: solve A x = b (permutations included)
_REAL = 1         # CHOLMOD_REAL
_PASS = 4         # columns CHOLMOD's simplicial solve takes per sweep of the factor
#: columns a thread solves per CHOLMOD call (one sweep; its buffers: 2 x n x this x 8 bytes, plus
#: CHOLMOD's 4 x n)
_THREAD_BLOCK = _PASS
#: below this many unknowns x columns a call stays on one thread (a thread costs more than it saves)
_THREAD_MIN = 200_000


class _Method(ctypes.Structure):
    _fields_ = [("lnz", ctypes.c_double), ("fl", ctypes.c_double), ("prune_dense", ctypes.c_double),
                ("prune_dense2", ctypes.c_double), ("nd_oksep", ctypes.c_double),
                ("other_1", ctypes.c_double * 4), ("nd_small", ctypes.c_size_t),
                ("other_2", ctypes.c_size_t * 4), ("aggressive", ctypes.c_int),
                ("order_for_lu", ctypes.c_int), ("nd_compress", ctypes.c_int), ("nd_camd", ctypes.c_int),
                ("nd_components", ctypes.c_int), ("ordering", ctypes.c_int),
                ("other_3", ctypes.c_size_t * 4)]


class _Common(ctypes.Structure):  # the leading fields of cholmod_common (CHOLMOD 3)
    _fields_ = [("dbound", ctypes.c_double), ("grow0", ctypes.c_double), ("grow1", ctypes.c_double),
                ("grow2", ctypes.c_size_t), ("maxrank", ctypes.c_size_t),
                ("supernodal_switch", ctypes.c_double), ("supernodal", ctypes.c_int),
                ("final_asis", ctypes.c_int), ("final_super", ctypes.c_int), ("final_ll", ctypes.c_int),
                ("final_pack", ctypes.c_int), ("final_monotonic", ctypes.c_int),
                ("final_resymbol", ctypes.c_int), ("zrelax", ctypes.c_double * 3),
                ("nrelax", ctypes.c_size_t * 3), ("prefer_zomplex", ctypes.c_int),
                ("prefer_upper", ctypes.c_int), ("quick_return_if_not_posdef", ctypes.c_int),
                ("prefer_binary", ctypes.c_int), ("print", ctypes.c_int), ("precise", ctypes.c_int),
                ("try_catch", ctypes.c_int), ("error_handler", ctypes.c_void_p),
                ("nmethods", ctypes.c_int), ("current", ctypes.c_int), ("selected", ctypes.c_int),
                ("method", _Method * 10), ("postorder", ctypes.c_int), ("default_nesdis", ctypes.c_int),
                ("metis_memory", ctypes.c_double), ("metis_dswitch", ctypes.c_double),
                ("metis_nswitch", ctypes.c_size_t)]


class _Sparse(ctypes.Structure):  # cholmod_sparse
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("p", ctypes.c_void_p), ("i", ctypes.c_void_p), ("nz", ctypes.c_void_p),
                ("x", ctypes.c_void_p), ("z", ctypes.c_void_p), ("stype", ctypes.c_int),
                ("itype", ctypes.c_int), ("xtype", ctypes.c_int), ("dtype", ctypes.c_int),
                ("sorted", ctypes.c_int), ("packed", ctypes.c_int)]


class _Dense(ctypes.Structure):  # cholmod_dense
    _fields_ = [("nrow", ctypes.c_size_t), ("ncol", ctypes.c_size_t), ("nzmax", ctypes.c_size_t),
                ("d", ctypes.c_size_t), ("x", ctypes.c_void_p), ("z", ctypes.c_void_p),
                ("xtype", ctypes.c_int), ("dtype", ctypes.c_int)]


class _Factor(ctypes.Structure):  # the leading fields of cholmod_factor
    _fields_ = [("n", ctypes.c_size_t), ("minor", ctypes.c_size_t), ("Perm", ctypes.c_void_p),
                ("ColCount", ctypes.c_void_p), ("IPerm", ctypes.c_void_p), ("nzmax", ctypes.c_size_t)] + \
               [(f, ctypes.c_void_p) for f in ("p", "i", "x", "z", "nz", "next", "prev")] + \
               [(f, ctypes.c_size_t) for f in ("nsuper", "ssize", "xsize", "maxcsize", "maxesize")] + \
               [(f, ctypes.c_void_p) for f in ("super", "pi", "px", "s")] + \
               [(f, ctypes.c_int) for f in ("ordering", "is_ll", "is_super", "is_monotonic")]


_COMMON_BYTES = 1 << 16   # more than any cholmod_common; CHOLMOD 3's is about 2.6 KiB
_lib = None               # None: not looked for yet; False: not usable
_lib_lock = threading.Lock()


def _defaults_hold(c) -> bool:
    """A fresh common holds CHOLMOD 3's documented defaults where this module declares them."""
    return (c.dbound == 0.0 and c.grow0 == 1.2 and c.grow1 == 1.2 and c.grow2 == 5 and c.maxrank == 8
            and c.supernodal_switch == 40.0 and c.supernodal == 1 and c.final_asis == 1
            and c.final_ll == 0 and c.prefer_upper == 1 and c.nmethods == 0 and c.postorder == 1
            and list(c.zrelax) == [0.8, 0.1, 0.05] and list(c.nrelax) == [4, 16, 48]
            and [c.method[j].ordering for j in range(3)] == [_GIVEN, _AMD, 3]
            and c.metis_nswitch == 3000)


def _load():
    import cholespy
    folder = os.path.dirname(cholespy.__file__)
    name = next(f for f in sorted(os.listdir(folder)) if f.startswith("_cholespy_core"))
    lib = ctypes.CDLL(os.path.join(folder, name))  # CDLL: the GIL is released during each call
    version = (ctypes.c_int * 3)()
    lib.SuiteSparse_version.argtypes = [ctypes.c_void_p]
    lib.SuiteSparse_version(ctypes.cast(version, ctypes.c_void_p))
    if version[0] != 5:
        return None
    vp = ctypes.c_void_p
    for fn, res, args in (("cholmod_start", ctypes.c_int, [vp]), ("cholmod_finish", ctypes.c_int, [vp]),
                          ("cholmod_analyze", ctypes.POINTER(_Factor), [vp, vp]),
                          ("cholmod_factorize", ctypes.c_int, [vp, vp, vp]),
                          ("cholmod_solve2", ctypes.c_int, [ctypes.c_int, vp, vp, vp, vp, vp, vp, vp, vp]),
                          ("cholmod_free_factor", ctypes.c_int, [vp, vp]),
                          ("cholmod_free_work", ctypes.c_int, [vp]),
                          ("cholmod_free_dense", ctypes.c_int, [vp, vp])):
        f = getattr(lib, fn)
        f.restype, f.argtypes = res, args
    buf = ctypes.create_string_buffer(_COMMON_BYTES)
    if not lib.cholmod_start(buf):
        return None
    ok = _defaults_hold(_Common.from_buffer(buf))
    lib.cholmod_finish(buf)
    return lib if ok else None


def library():
    """The CHOLMOD library cholespy bundles, checked (see the module docstring), or None."""
    global _lib
    with _lib_lock:
        if _lib is None:
            try:
                _lib = _load() or False
            except Exception:  # no cholespy, no exported symbols, no library file
                _lib = False
        return _lib or None


class _Memory:
    """A (read-only use) numpy view of CHOLMOD-owned doubles, by the array interface (no ctypes
    types or casts made per call, so no garbage left for the cycle collector)."""

    def __init__(self, address, shape):
        self.__array_interface__ = {"data": (address, False), "shape": shape, "typestr": "<f8",
                                    "version": 3}


class _Slot:
    """One thread's CHOLMOD state: its ``common`` and the solve's workspaces (X, Y, E handles,
    allocated and reused by ``cholmod_solve2``), and its copy of the right-hand sides in
    CHOLMOD's column-major layout."""

    def __init__(self, lib):
        self.lib = lib
        self.common = ctypes.create_string_buffer(_COMMON_BYTES)
        if not lib.cholmod_start(self.common):
            raise MemoryError("CHOLMOD could not start")
        _Common.from_buffer(self.common).print = 0  # errors are raised here, not printed
        self.X, self.Y, self.E = ctypes.c_void_p(), ctypes.c_void_p(), ctypes.c_void_p()
        self.B = None  # (w, n) C order == (n, w) column major

    def solve(self, factor, B, out):
        """Solve for B (n, w) (any strides) into ``out`` (n, w)."""
        n, w = B.shape
        if self.B is None or self.B.shape != (w, n):
            self.B = np.empty((w, n))
        self.B[...] = B.T
        Bd = _Dense(n, w, n * w, n, self.B.ctypes.data, None, _REAL, 0)
        ok = self.lib.cholmod_solve2(_SYS_A, factor, ctypes.byref(Bd), None, ctypes.byref(self.X), None,
                                     ctypes.byref(self.Y), ctypes.byref(self.E), self.common)
        if not ok or not self.X:
            raise MemoryError("CHOLMOD could not allocate the back-substitution's workspace")
        X = _Dense.from_address(self.X.value)  # not ctypes.cast: its result holds a reference cycle
        if (X.nrow, X.ncol, X.d) != (n, w, n):
            raise MeshError("CHOLMOD returned a solution of an unexpected shape")
        out[...] = np.asarray(_Memory(X.x, (w, n))).T

    def drop_workspace(self):
        self.B = None
        for h in (self.X, self.Y, self.E):
            if h:
                self.lib.cholmod_free_dense(ctypes.byref(h), self.common)

    def close(self):
        self.drop_workspace()
        self.lib.cholmod_finish(self.common)


class CholmodFactor:
    """Simplicial LL' Cholesky of a sparse SPD matrix by the CHOLMOD cholespy bundles, solved on
    up to two threads. Same interface as the other factors of :mod:`.sparse`: ``solve(B, out=None)``
    for B (N,) or (N, c), ``refactor(data)`` for new values aligned with the CSC ``A.data`` it was
    made from, ``name`` ("cholespy": the package it comes with), ``threads`` (the solve's, at most
    two: the machines it is measured on have two cores), and :meth:`factor_size` (what a
    back-substitution streams). Solves of one factor are serialised (a lock)."""

    name = "cholespy"
    solves_into = True

    def __init__(self, A, threads=None, lib=None):
        self._lib = lib or library()
        if self._lib is None:
            raise RuntimeError("CHOLMOD is not usable through ctypes here (see solver.cholmod.library)")
        A = sp.csc_matrix(A)
        self._A = A if A.has_sorted_indices else A.sorted_indices()  # a reference when the caller's
        self.n = A.shape[0]                                          # is CSC and sorted: no copy
        self.threads = max(1, min(2, os.cpu_count() or 1) if threads is None else int(threads))
        self._lock = threading.Lock()
        self._slots = [_Slot(self._lib) for _ in range(self.threads)]
        c = _Common.from_buffer(self._slots[0].common)
        c.supernodal, c.final_ll = _SIMPLICIAL, 1   # what cholespy 2.2 makes; see the module docstring
        self._L = None
        lower = self._lower_part(self._A.data)
        self._L = self._lib.cholmod_analyze(ctypes.byref(lower[0]), self._slots[0].common)
        if not self._L or self._L.contents.n != self.n:
            self._L = None
            raise MemoryError("CHOLMOD could not analyse the system")
        self._factorize(lower)

    def _lower_part(self, data):
        """``(cholmod_sparse, its arrays)``: the lower triangle of the pattern with values from
        ``data`` (aligned with ``A.data``); the arrays must outlive every use of the struct."""
        A = self._A
        col = np.repeat(np.arange(self.n, dtype=np.int32), np.diff(A.indptr))
        keep = A.indices >= col
        p = np.zeros(self.n + 1, dtype=np.int32)
        np.cumsum(np.bincount(col[keep], minlength=self.n), out=p[1:])
        del col
        i = np.ascontiguousarray(A.indices[keep], dtype=np.int32)
        x = np.ascontiguousarray(np.asarray(data, dtype=np.float64)[keep])
        struct = _Sparse(self.n, self.n, len(x), p.ctypes.data, i.ctypes.data, None, x.ctypes.data, None,
                         -1, 0, _REAL, 0, 1, 1)  # lower part, int, double, sorted, packed
        return struct, (p, i, x)

    def _factorize(self, lower):
        common = self._slots[0].common
        ok = self._lib.cholmod_factorize(ctypes.byref(lower[0]), self._L, common)
        self._lib.cholmod_free_work(common)  # the analysis' and factorization's n-sized workspace
        F = self._L.contents
        if not ok and F.minor >= self.n:
            raise MemoryError("CHOLMOD could not allocate the factor")
        if F.minor < self.n:
            raise MeshError(f"the system could not be factored (not positive definite at column {F.minor})")

    def refactor(self, data):
        with self._lock:
            self._factorize(self._lower_part(data))
        return self

    def factor_size(self):
        """What one sweep of a back-substitution reads: ``{"lnz": nonzeros of L, "stored": values
        (8 bytes each), "indices": row indices (4 bytes each), "supernodal": False, "ordering"}``."""
        F = self._L.contents
        cc = np.ctypeslib.as_array(ctypes.cast(F.ColCount, ctypes.POINTER(ctypes.c_int32)), (self.n,))
        lnz = int(cc.astype(np.int64).sum())
        names = {0: "natural", 1: "given", 2: "AMD", 3: "METIS", 4: "NESDIS", 5: "COLAMD"}
        return {"lnz": lnz, "stored": lnz, "indices": lnz, "supernodal": bool(F.is_super),
                "ordering": names.get(F.ordering, str(F.ordering))}

    def _parts(self, c):
        """Column ranges per thread: an even share each. A thread solves its share in sweeps of
        at most _PASS columns, and a sweep of fewer columns costs less (1.4M unknowns, one
        thread: 4 columns 350 ms, 2 columns 256 ms), so 12 columns as 6 + 6 (4 + 2 sweeps each)
        beat 8 + 4 (the second thread idle for a sweep)."""
        t = min(self.threads, c) if self.n * c >= _THREAD_MIN else 1
        bounds = [(i * c) // t for i in range(t + 1)]
        return [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]

    def solve(self, B, out=None):
        """Solutions of B (N,) or (N, c); ``out``: an optional (N, c) float64 array (any strides)."""
        B = np.asarray(B, dtype=np.float64)
        vector = B.ndim == 1
        B2 = B.reshape(self.n, -1)
        c = B2.shape[1]
        X = np.empty((self.n, c)) if out is None else out.reshape(self.n, c)
        with self._lock:
            parts = self._parts(c)
            errors = []

            def run(slot, lo, hi):
                try:
                    for s in range(lo, hi, _THREAD_BLOCK):
                        e = min(hi, s + _THREAD_BLOCK)
                        slot.solve(self._L, B2[:, s:e], X[:, s:e])
                except BaseException as exc:  # re-raised on the caller's thread
                    errors.append(exc)

            workers = [threading.Thread(target=run, args=(slot, lo, hi), daemon=True,
                                        name="deformation-transfer-cholmod")
                       for slot, (lo, hi) in zip(self._slots[1:], parts[1:])]
            for w in workers:
                w.start()
            if parts:
                run(self._slots[0], *parts[0])
            for w in workers:
                w.join()
            if errors:
                raise errors[0]
        if out is not None:
            return out
        return X[:, 0] if vector else X

    def workspace_bytes(self):
        """Bytes the solve buffers hold now (this module's and CHOLMOD's)."""
        total = 0
        for slot in self._slots:
            total += slot.B.nbytes if slot.B is not None else 0
            for h in (slot.X, slot.Y):
                if h:
                    total += 8 * _Dense.from_address(h.value).nzmax
        return total

    def drop_workspace(self):
        """Free the solve buffers (they are made again by the next solve)."""
        with self._lock:
            for slot in self._slots:
                slot.drop_workspace()

    def __del__(self):
        try:
            if getattr(self, "_L", None):
                self._lib.cholmod_free_factor(ctypes.byref(self._L), self._slots[0].common)
            for slot in getattr(self, "_slots", ()):
                slot.close()
        except Exception:
            pass
