"""Deformation transfer solvers (Sumner & Popovic 2004; thesis Eq. 2.12, 2.19-2.23).

Minimise  sum over pairs (s, t) of ||S_s - T_t||_F^2  +  sum over unpaired target t of ||I - T_t||_F^2
over the deformed target vertices, where S_s is a source triangle's deformation gradient and T_t the
target's, ``T = [x2-x1, x3-x1, x4-x1] V_t^-1``.

:class:`TransferSolver` eliminates the per-triangle fourth vertex x4 analytically. With x4 free, the
column of T along the frame's out-of-plane direction is matched exactly, and what remains is, per
triangle, the in-plane Jacobian ``[x2-x1, x3-x1] (U^T E)^-1`` matched against ``S U`` (U: an
orthonormal basis of the reference triangle's plane, E = [e1 e2]). This vertex-only system has the
same minimiser as the full (n + m)-unknown one (:class:`FullTransferSolver`, kept as the reference)
and is three times smaller.

Both share everything else: the normal matrix ``A^T W A`` is factored once; every frame and
coordinate is a right-hand-side column of one batched back-substitution. Each connected target
component has one vertex fixed internally (so the matrix is never singular) and is then translated so
that its area-weighted centroid moves like the centroid of the source triangles paired with it.
"""
import contextlib
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

from .errors import CorrespondenceError, MeshError
from .gradients import invert_frames, triangle_frames
from .mesh import (as_triangles, as_vertices, bounding_box_diagonal, degenerate_edges, degenerate_triangles,
                   sorted_unique, triangle_areas, triangle_centroids, vertex_components)
from .sparse import RHS_BLOCK, BackgroundFactor, FixedFreeSplit, factorize, single_threaded_blas
from .workers import THREADS as _RHS_THREADS, in_parallel as _in_parallel
from .workers import release_worker_threads  # noqa: F401  (the add-on's unregister calls it here)

# Frames per right-hand-side batch: bounds memory on long shots (k x K x 3 x 3 doubles per batch).
FRAME_BATCH = 16
_OFFSET_CHUNK = 1 << 15      # (triangle, frame) entries per chunk of fourth-vertex offsets
_IN_FLIGHT = 4               # frame batches queued for the solving thread of transfer() ...
_IN_FLIGHT_BYTES = 64 << 20  # ... within this many bytes of right-hand sides (at least one batch)
# transfer() on large targets: fewer frames per batch so that one (unknowns, 3 x frames) array of
# a batch stays within this many bytes (rounded down to whole back-substitution blocks of
# RHS_BLOCK / 3 frames, at least one frame; at most FRAME_BATCH). A batch holds a few such arrays
# (right-hand sides, the solution, CHOLMOD's copies): 1.4M target vertices -> 4 frames a batch,
# one block, ~0.5 GB less at the peak than 8 frames; up to ~350k vertices all FRAME_BATCH.
_BATCH_BYTES = 192 << 20
# ... and the stacked source rows of a batch (source vertices and the triangles its right-hand
# sides read: one array) within this many: a 1.4M-triangle source onto a 1.4M-triangle target
# -> 4 frames (8 would add ~0.35 GB at the peak), 700k onto 700k -> 8 (4 costs ~40% more per
# frame in the right-hand sides: the sparse product's per-entry work spread over fewer columns)
_STACKED_BYTES = 256 << 20
# Scratch arrays of transfer() at least this large are released when the call returns (its
# batches share them): between calls (a caller streaming its frames, a solver kept for later)
# they would add to whatever the caller makes meanwhile (1.4M both-dense: ~0.33 GB); their
# first touch in the next call costs ~4% of its time there (8-frame calls, page faults)
_KEEP_SCRATCH_BYTES = 32 << 20
# The right-hand sides of transfer() run in two halves on two threads (the offsets' numpy loops
# and scipy's sparse product release the GIL) when a batch has this many (triangle, frame) pairs
_RHS_THREAD_MIN = 1 << 15
# Sources with at least this many stacked rows (vertices + triangles) get the product's rows in
# a locality order (see _setup_source_layout); smaller ones stay in cache in any order, and
# the scatter back would only cost (measured: 2.8M-triangle target, 17k-triangle source)
_LOCALITY_MIN_ROWS = 1 << 16


def _in_plane_basis(E):
    """Orthonormal basis U (m, 3, 2) of span(e1, e2) and the upper-triangular U^T E (m, 2, 2)."""
    e1, e2 = E[:, :, 0], E[:, :, 1]
    l1 = np.linalg.norm(e1, axis=1)
    u1 = e1 / np.where(l1 > 0, l1, 1.0)[:, None]
    p = (e2 * u1).sum(1)
    w = e2 - p[:, None] * u1
    l2 = np.linalg.norm(w, axis=1)
    u2 = w / np.where(l2 > 0, l2, 1.0)[:, None]
    U = np.stack([u1, u2], axis=-1)
    UtE = np.zeros((len(E), 2, 2))
    UtE[:, 0, 0], UtE[:, 0, 1], UtE[:, 1, 1] = l1, p, l2
    return U, UtE


class _Workspace:
    """Reusable scratch arrays keyed by name. Freshly allocated large arrays cost a page fault per
    4 KiB on first touch, which on small VMs is more than the arithmetic; frame batches of the same
    size reuse the same memory instead."""

    def __init__(self):
        self._arrays = {}

    def get(self, name, shape):
        arr = self._arrays.get(name)
        if arr is None or arr.shape != tuple(shape):
            arr = self._arrays[name] = np.empty(shape)
        return arr

    def drop_large(self, nbytes):
        """Release the arrays of at least ``nbytes`` bytes."""
        for name in [k for k, a in self._arrays.items() if a.nbytes >= nbytes]:
            del self._arrays[name]


def _fourth_vertex_offsets_rows(Xv, T, out, work=None):
    """Fourth-vertex offsets ``c/sqrt(|c|)`` of the triangles T (mt, 3) (row indices into Xv)
    of vertex rows Xv (nv, 3k) (columns ordered (frame, axis), like the solver's right-hand
    sides), written into ``out`` (mt, 3k) (rows C-contiguous); returns ``out``.

    Per chunk of triangles, three row gathers (each row is a vertex's 3k coordinates, contiguous)
    and in-place arithmetic on the chunk, whose temporaries stay in cache (the passes are
    memory-bound on whole-mesh arrays). ``work``: an optional :class:`_Workspace` for the
    temporaries. A zero-area posed triangle gets a zero offset, never NaN.
    """
    work = work or _Workspace()
    mt, w = len(T), Xv.shape[1]
    k = w // 3
    step = max(1, _OFFSET_CHUNK // max(k, 1))
    cs = min(step, mt)
    r0b, e1b, e2b = work.get("r0", (cs, w)), work.get("e1", (cs, w)), work.get("e2", (cs, w))
    tb, rootb = work.get("tmp", (cs * k,)), work.get("root", (cs * k,))
    cpb = work.get("cross", (3, cs * k))
    for t0 in range(0, mt, step):
        Tc = T[t0:t0 + step]
        q = len(Tc)
        n = q * k
        r0, e1, e2, tmp, root, cp = r0b[:q], e1b[:q], e2b[:q], tb[:n], rootb[:n], cpb[:, :n]
        # mode="clip": no buffered copy of the result (the indices are valid by construction)
        np.take(Xv, Tc[:, 0], axis=0, out=r0, mode="clip")
        np.take(Xv, Tc[:, 1], axis=0, out=e1, mode="clip")
        np.take(Xv, Tc[:, 2], axis=0, out=e2, mode="clip")
        e1 -= r0
        e2 -= r0
        # (triangle, frame) pairs as rows of xyz; the cross product c goes into contiguous
        # coordinate planes, so only its inputs and the final quotients are strided
        a1, a2 = e1.reshape(n, 3), e2.reshape(n, 3)
        for a in range(3):
            i, j = (a + 1) % 3, (a + 2) % 3
            np.multiply(a1[:, i], a2[:, j], out=cp[a])
            np.multiply(a1[:, j], a2[:, i], out=tmp)
            cp[a] -= tmp
        np.multiply(cp[0], cp[0], out=root)
        for a in (1, 2):
            np.multiply(cp[a], cp[a], out=tmp)
            root += tmp
        np.sqrt(root, out=root)
        np.sqrt(root, out=root)
        root[root == 0] = np.inf  # zero-area posed triangles: zero offset, never NaN
        c = out[t0:t0 + q].reshape(n, 3)
        for a in range(3):
            np.divide(cp[a], root, out=c[:, a])
    return out


def _locality_order(P):
    """A permutation (n,) int64 of the points P (n, 3) along a Morton (Z-order) curve of a
    1024^3 grid over their bounding box: points close in the order are close in space."""
    P = np.asarray(P, dtype=np.float64)
    if len(P) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = P.min(axis=0)
    span = float((P.max(axis=0) - lo).max())
    q = np.clip(((P - lo) * (1023.0 / span if span > 0 else 0.0)).astype(np.int64), 0, 1023)
    code = np.zeros(len(P), dtype=np.int64)
    for a in range(3):  # spread 10 bits to every third bit
        x = q[:, a]
        x = (x | (x << 16)) & 0x30000FF
        x = (x | (x << 8)) & 0x300F00F
        x = (x | (x << 4)) & 0x30C30C3
        x = (x | (x << 2)) & 0x9249249
        code |= x << a
    return np.argsort(code, kind="stable")


_XYZ = np.dtype((np.void, 24))  # one (x, y, z) float64 triple as a single element


def _frames_major(X, n, k, out):
    """Write X (n, 3k) (columns ordered (frame, axis)) into ``out`` (k, n, 3) C-contiguous: a
    transpose of whole xyz triples (void elements), about twice as fast as numpy's transposing
    copy with its 3-element inner loop."""
    Xc = np.ascontiguousarray(X).reshape(n, k, 3)
    if out.flags.c_contiguous:
        out.view(_XYZ)[..., 0] = Xc.view(_XYZ)[..., 0].T
    else:
        out[...] = Xc.transpose(1, 0, 2)
    return out


def _vertex_rows(X, out):
    """Write frames X (k, n, 3) into ``out`` (n, 3k) (C-contiguous; columns ordered (frame,
    axis)): the inverse of :func:`_frames_major`, the same transpose of whole xyz triples."""
    k, n = X.shape[0], X.shape[1]
    out.reshape(n, k, 3).view(_XYZ)[..., 0] = np.ascontiguousarray(X).view(_XYZ)[..., 0].T
    return out


def _as_source_map(source_map):
    """None or a (3, 3) float64 linear map with positive determinant (a scaled rotation)."""
    if source_map is None:
        return None
    A = np.asarray(source_map, dtype=np.float64)
    if A.shape != (3, 3) or not np.isfinite(A).all() or not np.linalg.det(A) > 0:
        raise MeshError("source_map must be a finite (3, 3) matrix with a positive determinant "
                        "(scale times rotation)")
    return A


class _TransferSystem:
    """Shared machinery; subclasses define the per-triangle operator (``_operators``) and unknowns."""

    _FRAME_COLUMNS = 3  # columns of the reference frames the operators read (kept after set-up)

    def __init__(self, target_vertices, target_triangles, pairs=None, *, source_vertices=None,
                 source_triangles=None, target_frames=None, pinned=None, backend="auto",
                 motion_scale=1.0, source_map=None, factor_in_background=False):
        t0 = time.perf_counter()
        self.timings = {}
        if not (np.isfinite(motion_scale) and motion_scale > 0):
            raise MeshError(f"motion_scale must be a positive number, got {motion_scale!r}")
        self.motion_scale = float(motion_scale)
        self.source_map = _as_source_map(source_map)
        V = as_vertices(target_vertices, "target")
        F = as_triangles(target_triangles, len(V), "target")
        self.target_vertices, self.target_triangles = V, F
        self.n, self.m = len(V), len(F)
        ok_source = self._setup_source(source_vertices, source_triangles)
        frames = self._setup_frames(target_frames)
        # only the columns the operators read are kept (the reduced system: the two edges)
        c = self._FRAME_COLUMNS
        self._P_kept = self._At_f_kept = None
        self._released = False
        self._own_frames = target_frames is None  # remade from the mesh on request once released
        self._frames = frames if frames.shape[2] <= c else np.ascontiguousarray(frames[:, :, :c])
        del frames
        self._setup_pairs(pairs, ok_source)
        self._setup_components()
        self._setup_pins(pinned)
        self._backend = backend
        # in the background, the factorization starts inside _build_system as soon as the matrix
        # exists (timings["factor"] is then set by the worker when it is done)
        self._factor_in_background = bool(factor_in_background)
        self._build_system()
        self._setup_centroids()
        self.timings["build"] = time.perf_counter() - t0
        if not self._factor_in_background:
            t1 = time.perf_counter()
            self._factor = factorize(self._split.K_ff, backend, self._unknown_positions()[self._free])
            self.timings["factor"] = time.perf_counter() - t1
        self.backend = self._factor.name
        self._source_rhs_ready = False
        self._work = _Workspace()
        self._work_helper = _Workspace()  # the right-hand sides' second thread
        self._streaming = 0  # depth of streaming() contexts: scratch kept between transfer() calls

    # ----------------------------------------------------------------- inputs
    def _setup_source(self, source_vertices, source_triangles):
        """Check and store the source reference mesh (mapped by ``source_map``); returns its (m_s,)
        usable-triangle mask, or None without a source."""
        self.source_vertices = self.source_triangles = self.m_source = None
        if source_vertices is None and source_triangles is None:
            return None
        if source_vertices is None or source_triangles is None:
            raise MeshError("source: give both vertices and triangles")
        Vs = as_vertices(source_vertices, "source")
        Fs = as_triangles(source_triangles, len(Vs), "source")
        if self.source_map is not None:  # the source expressed in the target's frame
            Vs = Vs @ self.source_map.T
        self.source_vertices, self.source_triangles, self.m_source = Vs, Fs, len(Fs)
        return ~degenerate_triangles(Vs, Fs)

    def _setup_frames(self, target_frames):
        """Target reference frames (m, 3, 3|2): from the mesh, or per triangle (animation editing).
        Sets ``ok_triangles`` (the shared degenerate-triangle rule on the frames' edge columns)."""
        V, F = self.target_vertices, self.target_triangles
        if target_frames is None:
            frames = triangle_frames(V, F)
        else:
            frames = np.asarray(target_frames, dtype=np.float64)
            if frames.shape not in ((self.m, 3, 3), (self.m, 3, 2)):
                raise MeshError(f"target_frames must have shape ({self.m}, 3, 3), got {frames.shape}")
            if not np.isfinite(frames).all():
                raise MeshError("target_frames contain non-finite values")
        ok = ~degenerate_edges(frames[:, :, 0], frames[:, :, 1], bounding_box_diagonal(V))
        self.ok_triangles = ok
        self.n_degenerate = int((~ok).sum())
        if not ok.any():
            raise MeshError("target: every triangle has zero area; the mesh cannot be used")
        return frames

    def _checked_pairs(self, pairs):
        """Pairs (K, 2) int64 (source_tri, target_tri), range-checked and deduplicated (sorted);
        None = the identity correspondence."""
        if pairs is None:
            if self.m_source is not None and self.m_source != self.m:
                raise CorrespondenceError(
                    f"identity correspondence needs the same triangle count (source {self.m_source}, target {self.m})")
            return np.stack([np.arange(self.m), np.arange(self.m)], axis=1)
        pairs = np.asarray(pairs)
        if pairs.size == 0:
            return np.zeros((0, 2), dtype=np.int64)
        if pairs.ndim != 2 or pairs.shape[1] != 2:
            raise CorrespondenceError(f"triangle pairs must have shape (K, 2), got {pairs.shape}")
        if not np.issubdtype(pairs.dtype, np.integer) and not np.all(np.mod(pairs, 1) == 0):
            raise CorrespondenceError("triangle pairs must be integer triangle indices")
        pairs = pairs.astype(np.int64)
        bad_t = pairs[:, 1][(pairs[:, 1] < 0) | (pairs[:, 1] >= self.m)]
        if len(bad_t):
            raise CorrespondenceError(f"a triangle pair names target triangle {int(bad_t[0])}, "
                                      f"but the target has {self.m} triangles")
        limit = self.m_source if self.m_source is not None else np.inf
        bad_s = pairs[:, 0][(pairs[:, 0] < 0) | (pairs[:, 0] >= limit)]
        if len(bad_s):
            has = f"the source has {self.m_source} triangles" if self.m_source is not None \
                else "triangle indices cannot be negative"
            raise CorrespondenceError(f"a triangle pair names source triangle {int(bad_s[0])}, but {has}")
        # deduplicate through a 1-D key: much faster than np.unique(axis=0)
        width = self.m
        key = pairs[:, 0] * width + pairs[:, 1]
        if len(key) < 2 or np.all(key[1:] > key[:-1]):  # already sorted and unique (a Correspondence's)
            return pairs
        key = sorted_unique(key)
        return np.stack([key // width, key % width], axis=1)

    def _setup_pairs(self, pairs, ok_source):
        """``pairs`` without degenerate triangles, per target triangle its weight (number of pairs;
        1 for unpaired ones, which keep the identity gradient, thesis) and ``unpaired``."""
        ok = self.ok_triangles
        pairs = self._checked_pairs(pairs)
        keep = ok[pairs[:, 1]]
        if ok_source is not None:
            keep &= ok_source[pairs[:, 0]]
        self.n_degenerate_source = 0 if ok_source is None else int((~ok_source).sum())
        self.pairs = pairs[keep]
        counts = np.bincount(self.pairs[:, 1], minlength=self.m).astype(np.float64)
        self.unpaired = ok & (counts == 0)  # identity gradient (thesis)
        self.weights = np.where(self.unpaired, 1.0, counts) * ok

    # ----------------------------------------------------------------- topology
    def _setup_components(self):
        V, F, ok = self.target_vertices, self.target_triangles, self.ok_triangles
        n_comp, labels = vertex_components(F, self.n, ok)
        supported = np.zeros(self.n, dtype=bool)
        supported[F[ok].reshape(-1)] = True
        # Renumber so that only supported vertices belong to components 0..c-1; others get -1.
        comp_ids = sorted_unique(labels[supported])
        remap = -np.ones(n_comp, dtype=np.int64)
        remap[comp_ids] = np.arange(len(comp_ids))
        self.components = np.where(supported, remap[labels], -1)
        self.n_components = len(comp_ids)
        self.supported = supported
        self.n_unsupported = int((~supported).sum())

    def _setup_centroids(self):
        """Area-weighted centroid operator (reference areas): centroid_c = C @ X (components, n).
        Only the placement uses it, so it is made after the factorization has started."""
        V, F, ok = self.target_vertices, self.target_triangles, self.ok_triangles
        area = triangle_areas(V, F) * ok
        tri_comp = self.components[F[:, 0]]
        ok_idx = np.nonzero(ok)[0]
        comp_area = np.bincount(tri_comp[ok_idx], weights=area[ok_idx], minlength=self.n_components)
        comp_area = np.where(comp_area > 0, comp_area, 1.0)
        # every vertex belongs to one component: one entry per vertex (its corners' area shares
        # summed by a bincount), assembled as CSC without duplicates to sum
        w = np.bincount(F[ok_idx].reshape(-1), minlength=self.n,
                        weights=np.repeat(area[ok_idx] / 3.0 / comp_area[tri_comp[ok_idx]], 3))
        cols = np.flatnonzero(self.supported & (w != 0))
        indptr = np.zeros(self.n + 1, dtype=np.int64)
        indptr[cols + 1] = 1
        self._centroid_op = sp.csc_matrix((w[cols], self.components[cols], np.cumsum(indptr)),
                                          shape=(self.n_components, self.n)).tocsr()
        self.reference_centroids = self._centroid_op @ V

    def _setup_pins(self, pinned):
        if pinned is None or len(np.atleast_1d(pinned)) == 0:
            user = np.zeros(0, dtype=np.int64)
            self._pin_order = np.zeros(0, dtype=np.int64)
        else:
            raw = np.atleast_1d(np.asarray(pinned)).astype(np.int64)
            if raw.min() < 0 or raw.max() >= self.n:
                bad = int(raw.max() if raw.max() >= self.n else raw.min())
                raise MeshError(f"pinned vertex {bad} does not exist (the target has {self.n} vertices)")
            user, self._pin_order = np.unique(raw, return_inverse=True)
            self._pin_raw = raw
        self.user_pinned = user
        comp_has_pin = np.zeros(self.n_components, dtype=bool)
        pc = self.components[user]
        comp_has_pin[pc[pc >= 0]] = True
        self._comp_free_translation = ~comp_has_pin
        # One internal pin per component without a user pin: its highest-index vertex (so that for
        # a one-piece mesh the free unknowns are a prefix and results are copied, not scattered).
        last = np.full(self.n_components, -1, dtype=np.int64)
        sup = np.nonzero(self.supported)[0]
        np.maximum.at(last, self.components[sup], sup)
        self.internal_pinned = last[self._comp_free_translation]
        # Row of the shift table per vertex (the last, all-zero row for vertices outside components).
        self._shift_index = np.where(self.components >= 0, self.components, self.n_components)
        loose = ~self.supported
        loose[user] = False
        self._loose = np.nonzero(loose)[0]
        self._all_supported = bool(self.supported.all())

    # ----------------------------------------------------------------- system
    def _operators(self, frames):
        """Per-triangle (coef (m, a, j), projection P (m, 3, j)); a = #difference vectors."""
        raise NotImplementedError

    def _n_unknowns(self):
        raise NotImplementedError

    def _unknown_positions(self):
        """(N, 3) a reference position per unknown (for the factorization's ordering)."""
        raise NotImplementedError

    def _elements(self):
        """Per usable target triangle (``ok_idx`` (mo,)): its unknowns ``tri_cols`` (mo, na+1)
        (x1, x2, x3, and x4 = n + t for the full system), its rows of A ``G`` (mo, nj, na+1)
        (G[t, j, a] multiplies unknown tri_cols[t, a]) and its element matrix of the normal matrix
        ``K = w_t G_t^T G_t`` (mo, na+1, na+1); also the projections P (m, 3, nj)."""
        F, n = self.target_triangles, self.n
        coef, P = self._operators(self._frames)
        na, nj = coef.shape[1], coef.shape[2]
        ok_idx = np.nonzero(self.ok_triangles)[0]
        mo = len(ok_idx)
        tri_cols = np.empty((mo, na + 1), dtype=np.int64)
        tri_cols[:, :3] = F[ok_idx]
        if na == 3:
            tri_cols[:, 3] = n + ok_idx
        c = coef[ok_idx]  # (mo, na, nj)
        G = np.empty((mo, nj, na + 1))
        G[:, :, 0] = -c.sum(axis=1)
        G[:, :, 1:] = c.transpose(0, 2, 1)
        Gw = G * self.weights[ok_idx, None, None]
        K = Gw[:, 0, :, None] * G[:, 0, None, :]  # one outer product per row of G
        for j in range(1, nj):
            K += Gw[:, j, :, None] * G[:, j, None, :]
        return ok_idx, tri_cols, G, K, P

    def _build_system(self):
        """The normal matrix L = A^T W A split into free and fixed unknowns (``_split``: K_ff, CSC,
        is what gets factored; K_fx), ``_At_f`` = A^T's free rows and the identity
        right-hand side ``_b0`` of unpaired triangles.

        L is assembled from the per-triangle element matrices (:meth:`_elements`) straight into
        its free/fixed blocks: no sparse product A^T W A and no row/column selection of the
        whole matrix afterwards. With ``factor_in_background`` the factorization starts as soon
        as the free block exists.
        """
        m, N = self.m, self._n_unknowns()
        ok_idx, tri_cols, G, K, P = self._elements()
        self._P = P
        nj = G.shape[1]
        self._nj = nj

        # Unknown layout: vertices 0..n-1 (then fourth vertices). Fixed: pins; excluded: unsupported
        # vertices and fourth vertices of degenerate triangles (they appear in no equation).
        n = self.n
        used = np.zeros(N, dtype=bool)
        used[:n] = self.supported
        if N > n:
            used[n:] = self.ok_triangles
        fixed = np.zeros(N, dtype=bool)
        fixed[self.user_pinned] = True
        fixed[self.internal_pinned] = True
        self._split, loc = FixedFreeSplit.of_elements(N, tri_cols, K, np.nonzero(used & ~fixed)[0],
                                                      np.nonzero(fixed)[0])
        self._free, self._fixed = self._split.free, self._split.fixed
        Nf = len(self._free)
        del tri_cols, K
        if self._factor_in_background:  # starts now: the rest of the set-up runs beside it
            self._factor = BackgroundFactor(self._split.K_ff, self._backend, self.timings,
                                            self._unknown_positions()[self._free])

        self._At_f = self._assemble_At_f(ok_idx, G, loc)
        # Identity right-hand side of unpaired triangles: S = I, so target columns are P itself.
        c0 = np.zeros((m, nj, 3))
        c0[self.unpaired] = np.transpose(P[self.unpaired], (0, 2, 1))
        self._b0 = self._At_f @ c0.reshape(m * nj, 3)
        self._b0_rows = np.flatnonzero(np.any(self._b0 != 0, axis=1))
        # the rows of K_fx that are not empty (the free neighbours of fixed unknowns): the
        # fixed values change only those rows of a right-hand side
        K_fx = self._split.K_fx
        self._fx_rows = np.flatnonzero(np.diff(K_fx.indptr)) if len(self._fixed) else np.zeros(0, np.int64)
        self._K_fx_rows = K_fx[self._fx_rows]
        self.system_size = Nf

    def _assemble_At_f(self, ok_idx, G, loc):
        """A^T restricted to the free unknowns: (Nf, m*nj) CSR, entry G[t, j, a] at
        (loc[t, a], t*nj + j) (see :meth:`_elements`; ``loc`` as FixedFreeSplit.of_elements)."""
        nj = G.shape[1]
        row_ids = (ok_idx[:, None] * nj + np.arange(nj)[None, :]).astype(loc.dtype)  # (mo, nj)
        ar = np.broadcast_to(loc[:, None, :], G.shape).reshape(-1)
        ac = np.broadcast_to(row_ids[:, :, None], G.shape).reshape(-1)
        keep = ar >= 0
        return sp.csr_matrix((G.reshape(-1)[keep], (ar[keep], ac[keep])),
                             shape=(len(self._free), self.m * nj))

    # The set-up's per-triangle arrays -- the reference frames (when they are the mesh's own)
    # and the projections P once the source operators are made, A^T's free rows by the first
    # transfer() -- are released: the precomputed right-hand sides no longer read them (~0.5 GB
    # at 2.8M target triangles). They are remade on request (solve() with gradients, editing),
    # the same values from the same inputs.
    def _release_setup_arrays(self):
        """Release A^T's free rows (the first transfer(); once: a caller that goes on to
        solve() keeps what it remade)."""
        if not self._released:
            self._released = True
            self._At_f_kept = None

    def _release_triangle_arrays(self):
        """Release the own reference frames and P (the source operators have been made)."""
        if self._own_frames:
            self._frames_kept = None
        self._P_kept = None

    @property
    def _frames(self):
        """(m, 3, c) reference frames (the columns the operators read)."""
        if self._frames_kept is None:
            c = self._FRAME_COLUMNS
            self._frames_kept = np.ascontiguousarray(
                triangle_frames(self.target_vertices, self.target_triangles)[:, :, :c])
        return self._frames_kept

    @_frames.setter
    def _frames(self, frames):
        self._frames_kept = frames

    @property
    def _P(self):
        """(m, 3, nj) per-triangle projections (see :meth:`_elements`)."""
        if self._P_kept is None:
            self._P_kept = self._operators(self._frames)[1]
        return self._P_kept

    @_P.setter
    def _P(self, P):
        self._P_kept = P

    @property
    def _At_f(self):
        """A^T's free rows (Nf, m*nj) CSR (see :meth:`_build_system`)."""
        if self._At_f_kept is None:
            ok_idx, tri_cols, G, _, _ = self._elements()
            N, Nf, Nx = self._n_unknowns(), len(self._free), len(self._fixed)
            where = np.full(N, np.iinfo(np.int64).min, dtype=np.int64)
            where[self._free] = np.arange(Nf)
            where[self._fixed] = -1 - np.arange(Nx)
            self._At_f_kept = self._assemble_At_f(ok_idx, G, where[tri_cols])
        return self._At_f_kept

    @_At_f.setter
    def _At_f(self, At):
        self._At_f_kept = At

    @property
    def normal_matrix(self):
        """The whole normal matrix A^T W A (N, N) CSR over every unknown (assembled on request)."""
        _, tri_cols, _, K, _ = self._elements()
        N, e = self._n_unknowns(), K.shape[1]
        rows = np.repeat(tri_cols, e, axis=1).reshape(-1)
        cols = np.tile(tri_cols, (1, e)).reshape(-1)
        return sp.csr_matrix((K.reshape(-1), (rows, cols)), shape=(N, N))

    # ----------------------------------------------------------------- right-hand sides
    def _rhs_from_gradients(self, S):
        """b_free (Nf, 3k) for source gradients S (k, m_s, 3, 3)."""
        k = S.shape[0]
        ps, pt = self.pairs[:, 0], self.pairs[:, 1]
        nj, m = self._nj, self.m
        # G_k = S_s P_t per pair, summed over the pairs of each target triangle.
        G = np.einsum("fkab,kbj->fkja", S[:, ps], self._P[pt], optimize=True)  # (k, K, nj, 3)
        summ = sp.csr_matrix((np.ones(len(pt)), (pt, np.arange(len(pt)))), shape=(m, len(pt)))
        c = summ @ np.transpose(G, (1, 0, 2, 3)).reshape(len(pt), -1)  # (m, k*nj*3)
        c = c.reshape(m, k, nj, 3).transpose(0, 2, 1, 3).reshape(m * nj, k * 3)
        b = self._At_f @ c
        return b + np.tile(self._b0, (1, k))

    def _prepare_source_rhs(self):
        """Precompute b = B1 @ Xs + B2 @ Ns + b0 with Ns the source's fourth-vertex offsets."""
        if self._source_rhs_ready:
            return
        if self.source_vertices is None:
            raise MeshError("this solver was built without a source mesh; pass gradients to solve()")
        t_prepare = time.perf_counter()
        Vs, Fs = self.source_vertices, self.source_triangles
        ps, pt = self.pairs[:, 0], self.pairs[:, 1]
        nj, m = self._nj, self.m
        inv_s, _ = invert_frames(triangle_frames(Vs, Fs))
        Q = np.einsum("kab,kbj->kaj", inv_s[ps], self._P[pt])  # (K, 3, nj): S P = Vtilde_s Q
        del inv_s
        self._release_triangle_arrays()  # before the assembly's peak
        # C (m nj, n_s + m_s): coefficients on the source vertices a, b, c and on the source
        # fourth-vertex offset (columns n_s + triangle), one COO assembly (int32 indices when
        # they fit) instead of two matrices and their side-by-side copy
        idx = np.int32 if max(m * nj, len(Vs) + len(Fs)) < 2 ** 31 - 1 else np.int64
        rows = (pt[:, None] * nj + np.arange(nj)[None, :]).astype(idx).reshape(-1)  # (K nj,)
        cvals = np.concatenate([(-Q[:, 0, :] - Q[:, 1, :]).reshape(-1), Q[:, 0, :].reshape(-1),
                                Q[:, 1, :].reshape(-1), Q[:, 2, :].reshape(-1)])
        ccols = np.concatenate([np.repeat(Fs[ps, i].astype(idx), nj) for i in range(3)]
                               + [np.repeat((len(Vs) + ps).astype(idx), nj)])
        del Q
        C = sp.csr_matrix((cvals, (np.tile(rows, 4), ccols)), shape=(m * nj, len(Vs) + len(Fs)))
        del cvals, ccols, rows
        # B1 (on the source vertices) and B2 (on the fourth-vertex offsets) side by side: one
        # product per batch, kept reordered for locality (_setup_source_layout); _B, _B1, _B2
        # (the matrix in the unknowns' and the source's own order) are made on request
        B = (self._At_f @ C).tocsr()
        del C
        self._setup_source_layout(B)
        del B
        self._B_split = None
        self._setup_source_displacements()
        self._source_rhs_ready = True
        # one-off (first transfer() call), reported apart from the per-frame cost
        self.timings["prepare"] = time.perf_counter() - t_prepare

    def _setup_source_layout(self, B):
        """Keep ``B`` (Nf, n_s + m_s) in the order its per-batch product reads memory fastest.

        ``b = B @ [Xs; Ns]`` reads, per row, the stacked rows of a dozen source vertices and
        triangles; in the meshes' own orders (subdivided meshes number their vertices level by
        level) those reads land all over a 100-400 MB array and the product waits on memory
        (~60 ns a nonzero at 700k target triangles). So the stored ``_Bp`` has its rows in a
        Morton order of the free unknowns' positions (row i is free unknown ``_rhs_rows[i]``;
        the product is put back; None, the unknowns' own order, for a source of fewer than
        ``_LOCALITY_MIN_ROWS`` stacked rows, which stays in cache anyway) and, after the source
        vertices (in their own order: a reordering gather of every frame costs more than it
        saves), only the source triangles B reads, numbered by first use (``_src_torder`` (t,):
        position -> triangle; their corners ``_src_tri`` (t, 3)). Measured at 700k target
        triangles (4 frames): the product 4x faster than in the meshes' orders (7 against 50 ms
        a frame), and triangles no pair reads get no offsets.
        ``_B_blocks``: row blocks of ``_Bp`` of about equal nonzeros, views of its arrays, one
        product per thread."""
        ns, ms = len(self.source_vertices), self.m_source
        Nf = B.shape[0]
        big = ns + ms >= _LOCALITY_MIN_ROWS  # a small source's rows stay in cache in any order
        ro = _locality_order(self._unknown_positions()[self._free]) if big else None
        Br = B[ro] if big else B
        Bc = Br[:, ns:].tocsc()
        used = np.diff(Bc.indptr) > 0
        first = np.full(ms, Nf, dtype=np.int64)  # the first (reordered) row reading a triangle
        if used.any():
            first[used] = np.minimum.reduceat(Bc.indices, Bc.indptr[:-1][used])
        del Bc
        tused = np.flatnonzero(used)
        torder = tused[np.argsort(first[tused], kind="stable")]
        newcol = np.concatenate([np.arange(ns), np.full(ms, -1)])
        newcol[ns + torder] = ns + np.arange(len(torder))
        self._Bp = sp.csr_matrix((Br.data, newcol[Br.indices].astype(Br.indices.dtype), Br.indptr),
                                 shape=(Nf, ns + len(torder)))
        del Br
        self._Bp.sort_indices()
        self._rhs_rows = ro
        self._src_torder = torder
        self._src_tri = self.source_triangles[torder].astype(np.intp)
        self._B_blocks = self._row_blocks(self._Bp, _RHS_THREADS)

    @staticmethod
    def _row_blocks(A, parts):
        """[(r0, r1, CSR rows r0:r1 of A)] of about equal nonzeros; the blocks' data and indices
        are views of A's (no copy)."""
        cuts = np.searchsorted(A.indptr, np.linspace(0, A.nnz, parts + 1)[1:-1])
        edges = [0] + sorted(set(int(c) for c in cuts if 0 < c < A.shape[0])) + [A.shape[0]]
        blocks = []
        for r0, r1 in zip(edges[:-1], edges[1:]):
            p0, p1 = A.indptr[r0], A.indptr[r1]
            blk = sp.csr_matrix((A.data[p0:p1], A.indices[p0:p1], A.indptr[r0:r1 + 1] - p0),
                                shape=(r1 - r0, A.shape[1]), copy=False)
            blocks.append((r0, r1, blk))
        return blocks

    @property
    def _B(self):
        """B = [B1 B2] (Nf, n_s + m_s) in the free unknowns' and the source's own orders (made on
        request from the stored ``_Bp``)."""
        self._prepare_source_rhs()
        ns, ms = len(self.source_vertices), self.m_source
        oldcol = np.concatenate([np.arange(ns), ns + self._src_torder])
        Bp = self._Bp
        A = sp.csr_matrix((Bp.data.copy(), oldcol[Bp.indices], Bp.indptr.copy()),
                          shape=(Bp.shape[0], ns + ms))
        if self._rhs_rows is not None:
            inv = np.empty_like(self._rhs_rows)
            inv[self._rhs_rows] = np.arange(len(inv))
            A = A[inv]
        A.sort_indices()
        return A

    def _source_blocks(self):
        """(B1 (Nf, n_s), B2 (Nf, m_s)): the column blocks of ``_B``."""
        if self._B_split is None:
            ns = len(self.source_vertices)
            B = self._B.tocsc()
            self._B_split = (B[:, :ns].tocsr(), B[:, ns:].tocsr())
        return self._B_split

    @property
    def _B1(self):
        return self._source_blocks()[0]

    @property
    def _B2(self):
        return self._source_blocks()[1]

    def _setup_source_displacements(self):
        """Operator D (components, n_s): centroid of paired source triangles (reference areas)."""
        Vs, Fs = self.source_vertices, self.source_triangles
        a_s = triangle_areas(Vs, Fs)
        # Each source triangle paired with a component counts once, however many pairs it has.
        key = sorted_unique(self.components[self.target_triangles[self.pairs[:, 1], 0]] * len(Fs) + self.pairs[:, 0])
        comp, ps = key // len(Fs), key % len(Fs)
        rows = np.repeat(comp, 3)
        cols = Fs[ps].reshape(-1)
        vals = np.repeat(a_s[ps] / 3.0, 3)
        D = sp.csr_matrix((vals, (rows, cols)), shape=(self.n_components, len(Vs)))
        g = sp.csr_matrix((np.repeat(a_s / 3.0, 3), (np.zeros(3 * len(Fs), dtype=np.int64), Fs.reshape(-1))),
                          shape=(1, len(Vs)))
        g = g / max(a_s.sum(), 1e-300)
        tot = np.asarray(D.sum(axis=1)).ravel()
        D = sp.diags(1.0 / np.where(tot > 0, tot, 1.0)) @ D
        # Components paired with nothing follow the whole source.
        lonely = np.nonzero(tot <= 0)[0]
        if len(lonely):
            D = D.tolil()
            for c in lonely:
                D[c] = g
        self._D = D.tocsr()
        self._Dglobal = g.tocsr()
        self._D_ref = self._D @ Vs
        self._Dglobal_ref = self._Dglobal @ Vs

    # ----------------------------------------------------------------- solving
    def _pinned_values(self, pinned_positions, k):
        """Values of the fixed unknowns (n_fixed, 3k)."""
        V = self.target_vertices
        X = np.tile(V[self._fixed], (1, k))
        if len(self.user_pinned):
            if pinned_positions is None:
                return X
            P = np.asarray(pinned_positions, dtype=np.float64)
            if P.ndim == 2:
                P = np.broadcast_to(P, (k,) + P.shape)
            if P.shape != (k, len(self._pin_raw), 3):
                raise MeshError(f"pinned_positions must have shape ({len(self._pin_raw)}, 3) or "
                                f"({k}, {len(self._pin_raw)}, 3), got {np.shape(pinned_positions)}")
            if not np.isfinite(P).all():
                raise MeshError("pinned positions contain non-finite values")
            uniq = np.zeros((k, len(self.user_pinned), 3))
            uniq[:, self._pin_order] = P
            back = uniq[:, self._pin_order]
            if not np.allclose(back, P, rtol=0, atol=1e-12 * max(1.0, np.abs(P).max())):
                raise MeshError("a pinned vertex is given twice with different positions")
            where = np.searchsorted(self._fixed, self.user_pinned)
            X[where] = uniq.transpose(1, 0, 2).reshape(len(self.user_pinned), 3 * k)
        return X

    def _solve_free(self, b, k, pinned_positions=None, into=None):
        """The back-substitution for right-hand sides b (Nf, 3k), which it may overwrite:
        ``(x_free (Nf, 3k), x_fixed (n_fixed, 3k))``. ``into``: an optional (N, 3k) array of
        every unknown; when the free unknowns are its first rows the solutions are written
        there (``x_free`` is then that view: no copy). Adds its time to ``timings["solve"]``
        (thread-safe enough: two threads only ever add to it, a rare lost update makes the
        figure slightly low)."""
        t0 = time.perf_counter()
        x_fixed = self._pinned_values(pinned_positions, k)
        if len(self._fx_rows):  # only the rows coupled to a fixed unknown change (in place)
            b[self._fx_rows] -= self._K_fx_rows @ x_fixed
        factor = self._factor.result() if isinstance(self._factor, BackgroundFactor) else self._factor
        if into is not None and self._split.free_is_prefix and getattr(factor, "solves_into", False):
            x_free = factor.solve(b, out=into[:len(self._free)])
        else:
            x_free = factor.solve(b)
        self.timings["solve"] = self.timings.get("solve", 0.0) + (time.perf_counter() - t0)
        return x_free, x_fixed

    def _unplaced(self, x_free, x_fixed, k, X=None):
        """(n, 3k) vertices from a solution: the fixed unknowns (user and internal pins) at their
        values, loose vertices at the reference, each component right up to a translation.
        ``X``: an optional (N, 3k) array to fill (x_free may already be its first rows)."""
        if X is None:
            X = np.empty((self._n_unknowns(), 3 * k))
        if self._split.free_is_prefix and np.may_share_memory(x_free, X):
            X[self._fixed] = x_fixed
        else:
            self._split.scatter(x_free, x_fixed, X)
        X = X[: self.n]
        if len(self._loose):
            X[self._loose] = np.tile(self.target_vertices[self._loose], (1, k))
        return X

    def _solve_unplaced(self, b, k, pinned_positions=None):
        """(n, 3k) solution for right-hand sides b (Nf, 3k), not placed (see :meth:`_unplaced`)."""
        return self._unplaced(*self._solve_free(b, k, pinned_positions), k)

    def _solve_rhs(self, b, k, pinned_positions, displacements, loose_displacement, out=None):
        """Solve for right-hand sides b (Nf, 3k) (overwritten); returns (k, n, 3), written into
        ``out`` if given. The solution goes straight into a reused (N, 3k) scratch array."""
        X = self._work.get("unknowns", (self._n_unknowns(), 3 * k))
        x_free, x_fixed = self._solve_free(b, k, pinned_positions, into=X)
        return self._place(x_free, x_fixed, k, displacements, loose_displacement, out, X)

    def _place(self, x_free, x_fixed, k, displacements, loose_displacement, out=None, X=None):
        """The placement of a solution: every unknown, each component translated to its centroid
        target; returns (k, n, 3), written into ``out`` if given. ``X``: the (N, 3k) array the
        unknowns are gathered in (see :meth:`_unplaced`)."""
        t1 = time.perf_counter()
        X = self._unplaced(x_free, x_fixed, k, X)
        # Place each free-floating component: area-weighted centroid at reference + displacement.
        target = np.tile(self.reference_centroids, (1, k))
        if displacements is not None:
            d = np.asarray(displacements, dtype=np.float64).reshape(k, self.n_components, 3)
            target = target + d.transpose(1, 0, 2).reshape(self.n_components, 3 * k)
        shift = (target - self._centroid_op @ X) * self._comp_free_translation[:, None]
        if self.n_components == 1 and self._all_supported:
            X += shift[0]  # the common case: one piece, a broadcast instead of a gather
        else:
            X += np.vstack([shift, np.zeros((1, 3 * k))])[self._shift_index]
        if len(self._loose) and loose_displacement is not None:  # loose vertices: never shifted above
            X[self._loose] += np.asarray(loose_displacement, dtype=np.float64).reshape(1, 3 * k)
        if out is None:
            out = np.empty((k, self.n, 3))
        _frames_major(X, self.n, k, out)
        self.timings["place"] = self.timings.get("place", 0.0) + time.perf_counter() - t1
        return out

    def solve(self, gradients, displacements=None, pinned_positions=None, loose_displacement=None):
        """Target vertices for source deformation gradients.

        gradients: (m_s, 3, 3) or (k, m_s, 3, 3), indexed by the pairs' source triangles.
        displacements: optional (k, n_components, 3): how far each target component's area-weighted
            centroid moves from the reference; None keeps it in place.
        pinned_positions: (P, 3) or (k, P, 3) for the user-pinned vertices (in the order given).
        Returns (k, n, 3) (or (n, 3) for a single frame).
        """
        return self._solve_gradients(gradients, displacements, pinned_positions, loose_displacement)

    def _solve_gradients(self, gradients, displacements=None, pinned_positions=None, loose_displacement=None):
        S = np.asarray(gradients, dtype=np.float64)
        single = S.ndim == 3
        S = S[None] if single else S
        if S.ndim != 4 or S.shape[2:] != (3, 3):
            raise MeshError(f"gradients must have shape (m, 3, 3) or (k, m, 3, 3), got {np.shape(gradients)}")
        if len(self.pairs) and S.shape[1] <= self.pairs[:, 0].max():
            raise CorrespondenceError(f"gradients for {S.shape[1]} source triangles, but the pairs name "
                                      f"source triangle {int(self.pairs[:, 0].max())}")
        if not np.isfinite(S).all():
            raise MeshError("source gradients contain non-finite values")
        out = []
        for start in range(0, len(S), FRAME_BATCH):
            Sb = S[start:start + FRAME_BATCH]
            kb = len(Sb)
            t0 = time.perf_counter()
            b = self._rhs_from_gradients(Sb)
            self.timings["rhs"] = self.timings.get("rhs", 0.0) + time.perf_counter() - t0
            d = None
            if displacements is not None:
                d = np.broadcast_to(np.asarray(displacements, dtype=np.float64).reshape(-1, self.n_components, 3),
                                    (len(S), self.n_components, 3))[start:start + kb]
            pp = pinned_positions if pinned_positions is None or np.ndim(pinned_positions) == 2 \
                else np.asarray(pinned_positions)[start:start + kb]
            ld = None
            if loose_displacement is not None:
                ld = np.broadcast_to(np.asarray(loose_displacement, dtype=np.float64).reshape(-1, 3),
                                     (len(S), 3))[start:start + kb]
            out.append(self._solve_rhs(b, kb, pp, d, ld))
        X = np.concatenate(out)
        return X[0] if single else X

    def source_displacements(self, source_frames):
        """(k, n_components, 3): centroid motion of the source triangles paired with each component."""
        self._prepare_source_rhs()
        Xs = np.asarray(source_frames, dtype=np.float64).reshape(-1, len(self.source_vertices), 3)
        if self.source_map is not None:
            Xs = Xs @ self.source_map.T
        k = len(Xs)
        d = self._D @ (Xs - self.source_vertices).transpose(1, 0, 2).reshape(len(self.source_vertices), 3 * k)
        return self.motion_scale * d.reshape(self.n_components, k, 3).transpose(1, 0, 2)

    def transfer(self, source_frames, pinned_positions=None, progress=None, out=None):
        """Target vertices (k, n, 3) for posed source vertices (k, n_s, 3) (or (n_s, 3) -> (n, 3)).

        The source gradients are taken from the source reference mesh; each target component follows
        the centroid motion of the source triangles it is paired with. ``progress(fraction, message)``
        is called per batch and may raise to cancel. ``out``: an optional C-contiguous float64
        array of the result's shape the frames are written into (and returned): a caller that
        streams a long shot batch by batch reuses one, so no batch touches new memory (a first
        write to fresh pages costs more than the placement itself on a large target).
        """
        return self._transfer(source_frames, pinned_positions, progress, out)

    def _transfer(self, source_frames, pinned_positions=None, progress=None, out=None):
        self._prepare_source_rhs()
        self._release_setup_arrays()
        Xs, single = self._checked_source_frames(source_frames)
        shape = (len(Xs), self.n, 3)
        if out is None:
            X = np.empty(shape)
        else:
            X = out[None] if single and isinstance(out, np.ndarray) else out
            if not isinstance(X, np.ndarray) or X.shape != shape or X.dtype != np.float64 \
                    or not X.flags.c_contiguous:
                raise MeshError("out must be a C-contiguous float64 array of shape "
                                f"{shape[1:] if single else shape}, got {np.shape(out)}")
        done = [0]

        def pins(start, kb):
            return pinned_positions if pinned_positions is None or np.ndim(pinned_positions) == 2 \
                else np.asarray(pinned_positions)[start:start + kb]

        def place(start, kb, d, g, solved, U=None):
            self._place(*solved, kb, d, g, out=X[start:start + kb], X=U)
            done[0] += kb
            if progress is not None:
                progress(min(1.0, done[0] / len(Xs)), f"solved frame {done[0]} of {len(Xs)}")

        self._batch = self._frames_per_batch()
        starts = range(0, len(Xs), self._batch)
        # one BLAS thread for the whole call: after a threaded product OpenBLAS's idle workers spin
        # for about 0.1 s on the cores the back-substitution's threads need (87k unknowns, 24
        # columns: 87 ms right after a 136k x 3 matrix product, 47 ms without one). A caller that
        # streams a shot may hold it across its loop too (the command line does; the Blender
        # pipeline does not: its frames' transforms at 700k vertices want both BLAS threads).
        try:
            with single_threaded_blas():
                # cholespy's own solve holds the GIL, and the CHOLMOD factor (solver/cholmod.py)
                # already solves on both cores: a second thread here would only add hand-overs
                if len(starts) < 2 or self._factor.name != "superlu":
                    for start in starts:
                        kb = min(self._batch, len(Xs) - start)
                        U = self._work.get("unknowns", (self._n_unknowns(), 3 * kb))
                        # the right-hand sides in the free unknowns' own rows when they come
                        # first: the back-substitution reads all of a column block before it
                        # writes it, so the solutions replace them in place (one (N, 3k) array a
                        # batch, not two)
                        b = U[:self.system_size] if self._split.free_is_prefix else \
                            self._work.get("rhs", (self.system_size, 3 * kb))
                        b, d, g, kb = self._batch_rhs(Xs, start, out=b)
                        place(start, kb, d, g, self._solve_free(b, kb, pins(start, kb), into=U), U)
                else:
                    self._pipelined(Xs, starts, pins, place)
        finally:  # the batches of one call share the scratch; a kept solver holds no large one
            if not self._streaming:
                self._drop_scratch()
        if out is not None:
            return out
        return X[0] if single else X

    @contextlib.contextmanager
    def streaming(self):
        """Context for a caller that calls :meth:`transfer` batch after batch (a long shot): the
        batches' scratch (right-hand sides, unknowns, stacked source rows, the factor's solve
        buffers) is kept from one call to the next instead of freed after each, and freed on
        exit. With ``transfer(..., out=buffer)`` reusing one output array, no batch after the
        first touches new memory (at 1.4M target vertices first writes to fresh pages cost more
        than the placement and the right-hand sides themselves)."""
        self._streaming += 1
        try:
            yield self
        finally:
            self._streaming -= 1
            if not self._streaming:
                self._drop_scratch()

    def _drop_scratch(self):
        """Free the scratch arrays of at least ``_KEEP_SCRATCH_BYTES`` (also the factor's)."""
        for work in (self._work, self._work_helper):
            work.drop_large(_KEEP_SCRATCH_BYTES)
        factor = self._factor.finished if isinstance(self._factor, BackgroundFactor) else self._factor
        if getattr(factor, "workspace_bytes", lambda: 0)() >= _KEEP_SCRATCH_BYTES:
            factor.drop_workspace()

    def _frames_per_batch(self):
        """Frames per batch of :meth:`transfer`: one (unknowns, 3k) array within ``_BATCH_BYTES``
        and the stacked source rows (vertices and the triangles the right-hand sides read, one
        array a batch) within ``_STACKED_BYTES``."""
        k = int(_BATCH_BYTES // (24.0 * max(self._n_unknowns(), 1)))
        if self.source_vertices is not None:
            rows = len(self.source_vertices) + len(getattr(self, "_src_tri", self.source_triangles))
            k = min(k, int(_STACKED_BYTES // (24.0 * max(rows, 1))))
        block = max(1, RHS_BLOCK // 3)
        if k >= block:
            k -= k % block
        return max(1, min(FRAME_BATCH, k))

    def _checked_source_frames(self, source_frames):
        """(k, n_s, 3) float64 posed source vertices and whether one frame (n_s, 3) was given."""
        Xs = np.asarray(source_frames, dtype=np.float64)
        single = Xs.ndim == 2
        Xs = Xs[None] if single else Xs
        ns = len(self.source_vertices)
        if Xs.ndim != 3 or Xs.shape[1:] != (ns, 3):
            raise MeshError(f"source frames must have shape (k, {ns}, 3), got {np.shape(source_frames)}")
        if not np.isfinite(Xs).all():
            raise MeshError("source frames contain non-finite coordinates")
        return Xs, single

    def _batch_rhs(self, Xs, start, out=None):
        """Right-hand sides of the frames ``Xs[start:start + batch]`` (``self._batch`` frames,
        set by :meth:`transfer`): ``(b (Nf, 3kb),
        component displacements (kb, c, 3), global displacement (kb, 3), kb)``; adds to
        ``timings["rhs"]``."""
        t0 = time.perf_counter()
        batch = Xs[start:start + self._batch]
        if self.source_map is not None:  # per batch: memory stays bounded
            batch = batch @ self.source_map.T
        kb, ns = len(batch), batch.shape[1]
        # one sparse product b = [B1 B2] @ [Xs; Ns] in the layout of _setup_source_layout: the
        # stacked rows are written in place (the source vertices, then the fourth-vertex offsets
        # of the triangles B reads, in its order), and b is made in one pass; the offsets and
        # the product run in halves on two threads (numpy's and scipy's loops release the GIL)
        tri = self._src_tri
        S = self._work.get("stacked", (ns + len(tri), 3 * kb))
        cols_x = S[:ns]
        _vertex_rows(batch, cols_x)
        b = np.empty((self.system_size, 3 * kb)) if out is None else out
        rows = self._rhs_rows
        threads = len(tri) * kb >= _RHS_THREAD_MIN
        h = len(tri) // 2 if threads else 0
        works = (self._work_helper, self._work)

        def offsets(i):
            lo, hi = (0, h) if i == 0 else (h, len(tri))
            _fourth_vertex_offsets_rows(cols_x, tri[lo:hi], S[ns + lo:ns + hi], works[i])

        brows = b.view(np.dtype((np.void, b.itemsize * b.shape[1])))[:, 0]  # b's rows as elements

        def product(i):  # rows r0:r1 of the reordered product, put back in the unknowns' order
            r0, r1, blk = self._B_blocks[i]
            if rows is None:
                b[r0:r1] = blk @ S
                return
            y = np.ascontiguousarray(blk @ S)
            np.put(brows, rows[r0:r1], y.view(brows.dtype)[:, 0], mode="clip")

        _in_parallel(offsets, 2, threads)
        _in_parallel(product, len(self._B_blocks), threads)
        if len(self._b0_rows):  # unpaired triangles' identity part: only the rows it touches
            b.reshape(-1, kb, 3)[self._b0_rows] += self._b0[self._b0_rows, None, :]
        d = (self._D @ cols_x).reshape(self.n_components, kb, 3) - self._D_ref[:, None, :]
        g = (self._Dglobal @ cols_x).reshape(kb, 3) - self._Dglobal_ref
        self.timings["rhs"] = self.timings.get("rhs", 0.0) + time.perf_counter() - t0
        return b, self.motion_scale * d.transpose(1, 0, 2), self.motion_scale * g, kb

    def _pipelined(self, Xs, starts, pins, place):
        """SuperLU (it releases the GIL): two threads. A worker does the back-substitutions in
        order (after a background factorization), this thread the right-hand sides of the next
        batches and the placement of the solved ones, and, once it has made every right-hand side,
        it also solves queued batches the worker has not started (SuperLU's solve is reentrant;
        cholespy's shares one workspace). Queued batches are bounded by _IN_FLIGHT_BYTES (at least
        one), so memory stays bounded on long shots."""
        batch_bytes = 8.0 * self.system_size * 3 * min(self._batch, len(Xs))
        in_flight = int(max(1, min(_IN_FLIGHT, _IN_FLIGHT_BYTES // max(batch_bytes, 1.0))))
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="deformation-transfer-solve")
        queued = deque()
        # one BLAS thread around the whole pipeline: each SuperLU solve limits it again, and the
        # nested limits of two threads then save and restore the same value
        with single_threaded_blas():
            try:
                for start in starts:
                    b, d, g, kb = self._batch_rhs(Xs, start)
                    pp = pins(start, kb)
                    queued.append((start, kb, d, g, b, pp, pool.submit(self._solve_free, b, kb, pp)))
                    del b
                    while len(queued) >= in_flight or (queued and queued[0][-1].done()):
                        start_, kb_, d_, g_, _, _, fut = queued.popleft()
                        place(start_, kb_, d_, g_, fut.result())
                while queued:
                    if len(queued) > 1 and queued[-1][-1].cancel():
                        start_, kb_, d_, g_, b_, pp_, _ = queued.pop()
                        place(start_, kb_, d_, g_, self._solve_free(b_, kb_, pp_))
                        continue
                    start_, kb_, d_, g_, _, _, fut = queued.popleft()
                    place(start_, kb_, d_, g_, fut.result())
            finally:  # also on cancel (progress raised) or an error: drop what is queued, and
                # wait for a running solve so that it ends inside the BLAS limit
                pool.shutdown(wait=True, cancel_futures=True)


class TransferSolver(_TransferSystem):
    """Vertex-only (reduced) deformation-transfer system; exact minimiser of Sumner's energy.

    Build once from the target reference mesh, the triangle pairs and optional pinned vertices; then
    :meth:`transfer` (posed source vertices) or :meth:`solve` (source gradients) for many frames.
    ``target_frames`` (m, 3, 3) replaces the reference triangles by per-triangle frames (editing);
    only their first two columns matter here. ``motion_scale`` multiplies the source's centroid
    motion before it is given to the target's components: the target/source size ratio
    (``Correspondence.motion_scale``), so a target twice the source's size walks twice as far per
    step and its feet do not slide; the deformation gradients themselves are scale-free.
    ``source_map`` (3, 3), optional: the linear part ``s R`` of the similarity taking the source
    into the target's frame (``Correspondence.source_map``). The source reference and every posed
    frame are mapped by it before use, so the source's gradients reach the target conjugated by
    the rotation (``R S R^T``) and its centroid motion rotated and scaled (``s R d``); with it,
    pass ``motion_scale=1``. ``solve(gradients)`` takes gradients already in the target's frame.
    """

    _FRAME_COLUMNS = 2

    def _n_unknowns(self):
        return self.n

    def _unknown_positions(self):
        return self.target_vertices

    def _operators(self, frames):
        U, UtE = _in_plane_basis(frames[:, :, :2])
        # Inverse of the upper-triangular [[l1, p], [0, l2]] in closed form; zero for degenerate.
        l1, p, l2 = UtE[:, 0, 0], UtE[:, 0, 1], UtE[:, 1, 1]
        ok = self.ok_triangles
        s1, s2 = np.where(ok, l1, 1.0), np.where(ok, l2, 1.0)
        M = np.zeros_like(UtE)
        M[:, 0, 0], M[:, 0, 1], M[:, 1, 1] = 1.0 / s1, -p / (s1 * s2), 1.0 / s2
        M[~ok] = 0.0
        return M, U


class FullTransferSolver(_TransferSystem):
    """Reference implementation: Sumner's (n + m)-unknown system with explicit fourth vertices."""

    def _n_unknowns(self):
        return self.n + self.m

    def _unknown_positions(self):
        return np.vstack([self.target_vertices, triangle_centroids(self.target_vertices, self.target_triangles)])

    def _operators(self, frames):
        if frames.shape[2] != 3:
            raise MeshError("the full system needs (m, 3, 3) frames")
        inv, _ = invert_frames(np.where(self.ok_triangles[:, None, None], frames, np.eye(3)))
        inv[~self.ok_triangles] = 0.0
        return inv, np.broadcast_to(np.eye(3), (self.m, 3, 3)).copy()
