"""A sparse factorization computed on a worker thread (issue 13: the first transfer's factor
overlaps the right-hand sides).

A thread only helps when the factorization releases the GIL: scipy's SuperLU does (its
factorization and back-substitutions run beside numpy work on the caller's thread), cholespy
does not (measured: a pure-Python loop on another thread stalls for 330 of a 395 ms CHOLMOD
factorization, and for most of each back-substitution). So the transfer with the background
factor is fastest with ``backend="superlu"`` on a machine with a free core (the shape-key job,
22k target vertices: 0.43 s against 0.47 s with cholespy); with cholespy it costs about what the
one-thread path costs.

:class:`BackgroundFactor` has the interface of :func:`.backends.factorize`'s result (``name``,
``solve(B)``); ``solve`` waits for the factorization and raises what it raised (for example the
:class:`~.errors.MeshError` of a singular system).
"""
import threading
import time

from .backends import _single_threaded_blas, factorize, resolve_backend


class BackgroundFactor:
    """``factorize(L, backend)`` started on a daemon thread at construction.

    L: scipy sparse (N, N) SPD matrix (not modified; the caller must not modify it either until
    :meth:`result` returns). ``timings``: optional dict; ``timings["factor"]`` is set to the
    seconds the factorization took on the worker (not the wall time it cost the caller).
    The backend name is resolved (and an unknown or missing backend refused, ``ValueError``)
    at once, on the caller's thread.
    """

    def __init__(self, L, backend="auto", timings=None):
        self.name = resolve_backend(backend) if L.shape[0] else "none"
        self._timings = timings
        self._factor = None
        self._error = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(L, backend), daemon=True,
                                        name="deformation-transfer-factor")
        self._thread.start()

    def _run(self, L, backend):
        t0 = time.perf_counter()
        try:
            # one BLAS thread: the caller's thread uses the other core (SuperLU's factorization of
            # a 22k-vertex system: 72 ms with one thread, 100 ms with two beside numpy work)
            with _single_threaded_blas():
                self._factor = factorize(L, backend)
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

    def result(self):
        """The factorization (waits for it); raises the factorization's error, if any."""
        self._done.wait()
        if self._error is not None:
            raise self._error
        return self._factor

    def solve(self, B):
        """``result().solve(B)``: (N,) or (N, c) right-hand sides -> solutions of the same shape."""
        return self.result().solve(B)
