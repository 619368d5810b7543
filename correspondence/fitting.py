"""Marker-driven fitting of one reference mesh onto another (thesis ch. 3, Eq. 3.3-3.6).

The fitted mesh's vertices plus one fourth vertex per triangle are the unknowns. With
``V_i = [v2-v1, v3-v1, v4-v1]`` the reference frame of triangle i and ``Ṽ_i`` the same for
the unknowns, the deformation gradient ``T_i = Ṽ_i V_i^{-1}`` is linear in the unknowns;
row c of T_i depends only on coordinate c of the unknowns through the same 3x4 operator,
so one sparse matrix ``G`` (3m x (n+m)) serves all three coordinates.

    E_S = sum_i sum_{j in adj(i)} ||T_i - T_j||_F^2   (adj: triangles sharing a vertex)
    E_I = sum_i ||T_i - I||_F^2
    E_C = sum_v ||ṽ_v - c_v||^2   (c_v: closest valid point on the other surface)

minimised for w_S E_S + w_I E_I + w_C E_C with the marker vertices held exactly at their
partners' positions (eliminated from the unknowns). Normal matrix:

    (2 w_S G^T (L (x) I3) G + w_I G^T G + w_C S^T S) x = w_I G^T b_I + w_C S^T c

(L: graph Laplacian of the triangle adjacency; the factor 2 because the double sum counts
every neighbour pair twice). Only the E_C diagonal changes between weight steps, so the
constant part is assembled once and the free/fixed split is done once.

Normalisations (refinements over the thesis, documented in ARCHITECTURE.md):
* the fitted mesh's reference is first mapped by the similarity (scale, rotation,
  translation) that best maps its marker vertices onto their partners, so that ``T = I``
  means "same shape as placed by the markers" whatever the two meshes' units/placements;
* coordinates are divided by the other mesh's bounding-box diagonal, so the weights mean
  the same for every model size;
* a tiny Tikhonov term (1e-9 of the mean diagonal, towards the previous iterate) keeps
  marker-free components and loose vertices from making the matrix singular.
"""

import math
import time
from dataclasses import dataclass, asdict

import numpy as np
import scipy.sparse as sp

from ..solver.gradients import invert_frames, triangle_frames
from ..solver.mesh import bounding_box_diagonal, degenerate_triangles, triangle_centroids, vertex_normals
from ..solver.sparse import BACKENDS, FixedFreeSplit, cholespy_available, factorize, with_stored_diagonal
from .errors import CorrespondenceError, MarkerError
from .geometry import as_mesh, SurfaceIndex
from .orientation import check_orientable, marker_similarity, orientation_record, similarity_from_markers
from .pairing import pair_triangles

__all__ = ["FitSettings", "FitInputs", "fit_direct", "fitted_markers", "parse_markers", "similarity_from_markers"]

_TIKHONOV = 1e-9


@dataclass(frozen=True)
class FitSettings:
    """Parameters of the correspondence fitting and pairing.

    w_smooth: weight of E_S (dimensionless). w_identity: weight of E_I.
    w_closest: the schedule of E_C weights, one solve per entry; closest points are
        recomputed before every solve whose weight is non-zero. Distances are measured in
        units of the other mesh's bounding-box diagonal.
    pair_threshold: largest centroid distance of a triangle pair, as a fraction of the
        source's bounding-box diagonal (source as placed for the comparison).
    fitted: "auto" (the mesh with fewer triangles; the source on ties), "source" or "target".
    max_normal_angle_deg: largest angle between normals for closest points and pairs.
    align: pre-map the fitted reference by the marker similarity (see module docstring).
    backend: sparse Cholesky for the fitting system, one of ``solver.sparse.BACKENDS``; "auto"
        follows the one rule of ``solver.sparse.resolve_backend`` (the fitting refactors its
        matrix every weight step: multifrontal, on a minimum degree order, see
        solver/multifrontal.py).
    orient: automatic orientation: the transfer expresses the source's deformation in the
        target's frame using the marker similarity (orientation.py); the markers must then fix
        a rotation (>= 3 pairs, not on one line), else MarkerError. False: the two are known to
        face the same way; only their size ratio is used.
    settle: after the schedule, repeat its last weight until the closest points stop moving:
        RMS displacement of the closest points between two passes below ``settle_tolerance``
        (fraction of the other mesh's bounding-box diagonal), or a pass that moved the vertices
        (those with a closest point) by less than that, at most ``settle_passes`` extra
        passes. False: exactly the thesis's schedule.
    """

    w_smooth: float = 1.0
    w_identity: float = 0.001
    w_closest: tuple = (0.0, 1.0, 50.0, 500.0, 5000.0)
    pair_threshold: float = 0.05
    fitted: str = "auto"
    max_normal_angle_deg: float = 90.0
    align: bool = True
    backend: str = "auto"
    orient: bool = True
    settle: bool = True
    settle_tolerance: float = 1e-4
    settle_passes: int = 3  # the issue: three more passes lower the error by ~5 %

    def validated(self):
        """Return a normalised copy (w_closest as a tuple of floats) or raise CorrespondenceError."""
        wc = self.w_closest
        if np.isscalar(wc):
            wc = (wc,)
        try:
            wc = tuple(float(w) for w in wc)
        except (TypeError, ValueError):
            raise CorrespondenceError("w_closest must be a sequence of numbers") from None
        for name, val in (("w_smooth", self.w_smooth), ("w_identity", self.w_identity),
                          ("pair_threshold", self.pair_threshold),
                          ("max_normal_angle_deg", self.max_normal_angle_deg)):
            if not (isinstance(val, (int, float, np.floating, np.integer))
                    and math.isfinite(float(val)) and float(val) >= 0):
                raise CorrespondenceError(f"{name} must be a finite number >= 0, got {val!r}")
        if len(wc) == 0 or any((not math.isfinite(w)) or w < 0 for w in wc):
            raise CorrespondenceError("w_closest must be a non-empty list of finite weights >= 0")
        if float(self.w_smooth) == 0 and float(self.w_identity) == 0:
            raise CorrespondenceError("w_smooth and w_identity cannot both be zero")
        if not 0 < float(self.max_normal_angle_deg) <= 180:
            raise CorrespondenceError("max_normal_angle_deg must be in (0, 180]")
        if self.fitted not in ("auto", "source", "target"):
            raise CorrespondenceError(
                f"fitted must be 'auto', 'source' or 'target', got {self.fitted!r}")
        if self.backend not in BACKENDS:
            raise CorrespondenceError(
                f"backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.backend == "cholespy" and not cholespy_available():
            raise CorrespondenceError("backend 'cholespy' requested but cholespy is not installed")
        tol = self.settle_tolerance
        if not (isinstance(tol, (int, float, np.floating, np.integer)) and math.isfinite(float(tol))
                and float(tol) > 0):
            raise CorrespondenceError(f"settle_tolerance must be a finite number > 0, got {tol!r}")
        passes = self.settle_passes
        if (isinstance(passes, bool) or not isinstance(passes, (int, np.integer))
                or not 0 <= int(passes) <= 100):
            raise CorrespondenceError(f"settle_passes must be an integer in 0..100, got {passes!r}")
        return FitSettings(float(self.w_smooth), float(self.w_identity), wc,
                           float(self.pair_threshold), self.fitted,
                           float(self.max_normal_angle_deg), bool(self.align), self.backend,
                           bool(self.orient), bool(self.settle), float(tol), int(passes))

    def to_dict(self):
        d = asdict(self)
        d["w_closest"] = list(d["w_closest"])
        return d


def parse_markers(markers, n_source, n_target):
    """Validate marker pairs.

    markers: (K, 2) integer array-like of (source_vertex, target_vertex); rows may be
    unsorted and repeated. Returns the deduplicated (K', 2) int64 array (sorted rows).
    Raises MarkerError for a wrong shape, non-integers or out-of-range indices.
    """
    try:
        M = np.asarray(markers)
    except (TypeError, ValueError):
        raise MarkerError("markers must be a (K, 2) array of vertex indices") from None
    if M.size == 0:
        raise MarkerError("no marker pairs given (at least one is needed)")
    if M.ndim != 2 or M.shape[1] != 2:
        raise MarkerError(f"markers must have shape (K, 2), got {M.shape}")
    if not np.issubdtype(M.dtype, np.integer):
        if np.issubdtype(M.dtype, np.floating) and np.all(np.isfinite(M)) and np.all(M == np.round(M)):
            M = M.astype(np.int64)
        else:
            raise MarkerError("marker indices must be integers")
    M = M.astype(np.int64)
    for col, n, name in ((0, n_source, "source"), (1, n_target, "target")):
        bad = (M[:, col] < 0) | (M[:, col] >= n)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise MarkerError(
                f"marker {r}: {name} vertex {int(M[r, col])} is out of range "
                f"(the {name} mesh has {n} vertices)")
    return np.unique(M, axis=0)


def _gradient_operator(Vref, Fv):
    """G (3m, n+m) CSR: row 3j+k of triangle j's deformation gradient ``T_j = Ṽ_j V_j^-1`` in terms
    of the unknowns (v1, v2, v3 of the triangle and its fourth vertex, column n + j), the same
    operator for each coordinate. Vref (n, 3), Fv (m, 3) usable triangles. Also returns the
    reference fourth vertices (m, 3)."""
    n, m = Vref.shape[0], Fv.shape[0]
    frames = triangle_frames(Vref, Fv)                  # (m, 3, 3) columns e1, e2, e4
    Vinv, _ = invert_frames(frames)                     # (m, 3, 3)
    coef = np.empty((m, 3, 4))
    coef[:, :, 1] = Vinv[:, 0, :]
    coef[:, :, 2] = Vinv[:, 1, :]
    coef[:, :, 3] = Vinv[:, 2, :]
    coef[:, :, 0] = -Vinv.sum(axis=1)
    cols = np.empty((m, 4), dtype=np.int64)
    cols[:, :3] = Fv
    cols[:, 3] = n + np.arange(m)
    rows = np.repeat(np.arange(3 * m), 4)
    colr = np.repeat(cols[:, None, :], 3, axis=1).ravel()
    G = sp.csr_matrix((coef.ravel(), (rows, colr)), shape=(3 * m, n + m))
    return G, Vref[Fv[:, 0]] + frames[:, :, 2]


def _adjacency_laplacian(Fv, n):
    """Graph Laplacian (m, m) of the triangles' adjacency (sharing >= 1 vertex)."""
    m = Fv.shape[0]
    T2V = sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), Fv.ravel())), shape=(m, n))
    Adj = (T2V @ T2V.T).tocsr()
    Adj.setdiag(0)
    Adj.eliminate_zeros()
    Adj.data[:] = 1.0
    degree = np.asarray(Adj.sum(axis=1)).ravel()
    return sp.diags(degree) - Adj


class _FitSystem:
    """The constant part of the fitting system for one reference mesh (normalised units).

    Vref: (n, 3) reference vertices (already aligned and normalised); F: (m, 3).
    fixed: (q,) unique vertex indices held by markers. backend: a ``solver.sparse`` backend name.
    """

    def __init__(self, Vref, F, fixed, w_smooth, w_identity, backend="auto"):
        n = Vref.shape[0]
        self.n = n
        deg = degenerate_triangles(Vref, F)
        self.n_degenerate = int(deg.sum())
        tv = np.flatnonzero(~deg)
        if tv.size == 0:
            raise CorrespondenceError("the fitted mesh has no usable triangle (all are degenerate)")
        Fv = F[tv]
        m = Fv.shape[0]
        self.F_valid = Fv
        self.m = m
        N = n + m
        self.N = N
        self.Vref = Vref
        self.centroids = triangle_centroids(Vref, Fv)
        self.backend = backend
        self._factor = None
        G, self.v4_ref = _gradient_operator(Vref, Fv)
        L3 = sp.kron(_adjacency_laplacian(Fv, n), sp.eye(3), format="csr")
        GT = G.T.tocsr()
        K = (2.0 * w_smooth) * (GT @ (L3 @ G)) + w_identity * (GT @ G)
        # E_I right-hand side: b_c has ones at rows 3j+c
        bI = np.zeros((3 * m, 3))
        for cc in range(3):
            bI[cc::3, cc] = 1.0
        self.rhs_I = w_identity * (GT @ bI)             # (N, 3)
        # free / fixed split (fixed = marker vertices); every free diagonal entry stored, so
        # each weight step only rewrites the diagonal
        is_fixed = np.zeros(N, dtype=bool)
        is_fixed[fixed] = True
        self.split = FixedFreeSplit.of_matrix(K.tocsc(), np.flatnonzero(~is_fixed), np.asarray(fixed, dtype=np.int64))
        self.free, self.fixed = self.split.free, self.split.fixed
        nf = self.free.size
        self.K_ff, self.diag_pos = with_stored_diagonal(self.split.K_ff)
        self.diag_base = self.K_ff.data[self.diag_pos].copy()
        self.eps = _TIKHONOV * float(np.mean(np.abs(self.diag_base))) if nf else 0.0
        # mask of free unknowns that are fitted-mesh vertices (not fourth vertices)
        self.free_is_vertex = self.free < n
        self.free_vertex_ids = self.free[self.free_is_vertex]

    def solve(self, x_prev, fixed_pos, w_c, targets, has_target, reuse_factor=False):
        """One weight step. x_prev: (N, 3) previous unknowns (for the Tikhonov term);
        fixed_pos: (q, 3); targets: (n, 3) closest points; has_target: (n,) bool.
        reuse_factor: the matrix equals the previous call's (same w_c and has_target): keep the
        factor and only solve. Returns (x (N, 3), factor_seconds, solve_seconds)."""
        nf = self.free.size
        d_extra = np.full(nf, self.eps)
        rhs = self.rhs_I[self.free] + self.eps * x_prev[self.free]
        if w_c > 0:
            fv = self.free_vertex_ids
            sel = has_target[fv]
            pos = np.flatnonzero(self.free_is_vertex)[sel]
            d_extra[pos] += w_c
            rhs[pos] += w_c * targets[fv[sel]]
        rhs = np.ascontiguousarray(self.split.reduce(rhs, fixed_pos))
        data = self.K_ff.data.copy()
        data[self.diag_pos] = self.diag_base + d_extra
        t0 = time.perf_counter()
        if self._factor is None:
            A = sp.csc_matrix((data, self.K_ff.indices, self.K_ff.indptr), shape=self.K_ff.shape)
            positions = np.vstack([self.Vref, self.centroids])[self.free]
            self._factor = factorize(A, self.backend, positions, refactored=True)
        elif not reuse_factor:
            self._factor.refactor(data)
        t1 = time.perf_counter()
        xf = self._factor.solve(rhs)
        t2 = time.perf_counter()
        return self.split.scatter(xf, fixed_pos, x_prev.copy()), t1 - t0, t2 - t1


def fitted_markers(M, fitted, Vo):
    """(fv, ov): the fitted mesh's marker vertices (sorted, unique) and their partners on the other
    mesh Vo (n_o, 3), from the deduplicated markers M (q, 2) (``fitted``: "source" | "target").
    Raises MarkerError when one fitted vertex has partners at different positions."""
    fcol, ocol = (0, 1) if fitted == "source" else (1, 0)
    order = np.argsort(M[:, fcol], kind="stable")
    fv, ov = M[order, fcol], M[order, ocol]
    if fv.size <= 1:
        return fv, ov
    same = fv[1:] == fv[:-1]
    diag_o = max(bounding_box_diagonal(Vo), 1e-300)
    dpos = np.linalg.norm(Vo[ov[1:]] - Vo[ov[:-1]], axis=1)
    bad = same & (dpos > 1e-9 * diag_o)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        other = "target" if fitted == "source" else "source"
        raise MarkerError(
            f"conflicting markers: {fitted} vertex {int(fv[r])} is paired with {other} "
            f"vertices {int(ov[r])} and {int(ov[r + 1])} (the fitted {fitted} mesh "
            f"can follow only one partner per vertex)")
    keep = np.concatenate([[True], ~same])
    return fv[keep], ov[keep]


def _closest_step(surface, x, Ff, n, max_angle, hint):
    """Closest points of the current fit's vertices x[:n] on the other surface: (targets (n, 3),
    tri (n,), seconds)."""
    t0 = time.perf_counter()
    Xv = x[:n]
    targets, tri, _ = surface.query(Xv, vertex_normals(Xv, Ff), max_angle, hint=hint)
    return targets, tri, time.perf_counter() - t0


def _checked_step(system, x, partner, wc, targets, has_target, reuse=False):
    """One solve of the weight step wc; non-finite positions are a CorrespondenceError."""
    x, tf, ts = system.solve(x, partner, wc, targets, has_target, reuse_factor=reuse)
    if not np.all(np.isfinite(x)):
        raise CorrespondenceError(
            "fitting produced non-finite positions (the fitting system is singular)")
    return x, tf, ts


def _settle(system, surface, x, partner, Ff, n, settings, targets, has_target,
            last_tri, n_without, timings):
    """Repeat the schedule's last weight until the closest points stop moving.

    Each pass recomputes the closest points of the current fit (normalised units) and solves
    again; it stops when the RMS movement of the closest points since the previous pass is below
    ``settings.settle_tolerance`` (fraction of the other mesh's diagonal), when the pass's solve
    moved the vertices that have a closest point by less than that (RMS; their closest points,
    projections onto the surface, then move no more: no further query is needed to see it), or
    after ``settings.settle_passes`` passes. When the set of vertices with a closest point is
    unchanged the matrix is too, and the factor of the previous pass is reused (solve only).
    Returns (x, last_tri, targets, has_target, n_without, closest-point seconds, info dict).
    """
    wc = settings.w_closest[-1]
    t_closest = 0.0
    movement = None
    passes = 0
    for p in range(settings.settle_passes):
        t_it = time.perf_counter()
        new_targets, tri, tc = _closest_step(surface, x, Ff, n, settings.max_normal_angle_deg, last_tri)
        new_has = tri >= 0
        t_closest += tc
        both = new_has & has_target
        moved = np.linalg.norm(new_targets[both] - targets[both], axis=1) if both.any() else np.zeros(1)
        changed = int((new_has != has_target).sum())
        movement = float(np.sqrt(np.mean(moved ** 2)))
        if changed == 0 and movement < settings.settle_tolerance:
            timings[f"settle_closest_points_{p}"] = tc
            break
        targets, has_target, last_tri = new_targets, new_has, tri
        n_without = int(n - has_target.sum())
        x_before = x[:n][has_target]
        x, tf, ts = _checked_step(system, x, partner, wc, targets, has_target, reuse=changed == 0)
        passes += 1
        timings[f"settle_{p}"] = time.perf_counter() - t_it
        timings[f"settle_closest_points_{p}"] = tc
        timings[f"settle_factor_{p}"] = tf
        timings[f"settle_solve_{p}"] = ts
        if x_before.size:
            step = float(np.sqrt(np.mean(((x[:n][has_target] - x_before) ** 2).sum(1))))
            if step < settings.settle_tolerance:
                movement = step
                break
    return x, last_tri, targets, has_target, n_without, t_closest, {
        "settle_passes": passes, "settle_movement": movement}


def pair_fitted(X, Vo_n, fitted, Vs, Fs, Vt, Ft, settings):
    """Triangle pairs (K, 2) of the fitted mesh's positions X (n_f, 3) against the other mesh
    Vo_n (n_o, 3), both in the fit's normalised units; ``fitted`` says which of source/target X
    is. Triangles degenerate in their own reference mesh are never paired."""
    Sp, Tp = (X, Vo_n) if fitted == "source" else (Vo_n, X)
    return pair_triangles(Sp, Fs, Tp, Ft, threshold=settings.pair_threshold,
                          max_normal_angle_deg=settings.max_normal_angle_deg,
                          source_mask=~degenerate_triangles(Vs, Fs),
                          target_mask=~degenerate_triangles(Vt, Ft))


def _paired_fraction(ids, m):
    """Fraction of the m triangles that appear in ids (k,) (a count, not a hash: production-size
    pair lists, issue 14)."""
    return float(np.count_nonzero(np.bincount(ids, minlength=m)) / m) if ids.size else 0.0


def fit_stats(pairs, Vs, Fs, Vt, Ft, M, dist, L, **counts):
    """Coverage and distance statistics of a fit (the ``stats`` of a Correspondence).

    pairs (K, 2); Vs/Fs, Vt/Ft the reference meshes; M (q, 2) markers; dist (p,) distances of the
    fitted surface's vertices to the other surface in units of L, the other mesh's diagonal
    (world units); ``counts``: further integer statistics (n_markers, n_unknowns, ...)."""
    # world-unit size ratio target / source from the markers (whichever mesh is fitted)
    motion_scale = float(similarity_from_markers(Vs[M[:, 0]], Vt[M[:, 1]])[0])
    if not (math.isfinite(motion_scale) and motion_scale > 0):
        motion_scale = 1.0
    stats = {
        "target_paired_fraction": _paired_fraction(pairs[:, 1], Ft.shape[0]),
        "source_paired_fraction": _paired_fraction(pairs[:, 0], Fs.shape[0]),
        "mean_distance": float(dist.mean() * L),
        "max_distance": float(dist.max() * L),
        "mean_distance_relative": float(dist.mean()),
        "max_distance_relative": float(dist.max()),
        "other_diagonal": float(L),
        "n_pairs": int(pairs.shape[0]),
    }
    stats.update({k: int(v) for k, v in counts.items()})
    stats["motion_scale"] = motion_scale
    return stats


def fit_direct(fit, progress=None, t_start=None, pair=True):
    """The direct fit (thesis ch. 3) of checked inputs ``fit`` (:class:`FitInputs`): the fitted
    mesh deformed onto the other by the weight schedule (then settled), its triangles paired
    (pair=False: no pairs, for a proxy fit whose positions alone are used).

    progress: optional ``progress(fraction in [0, 1], message)``; exceptions it raises propagate.
    t_start: perf_counter() when the caller started (the total time includes validation).
    Returns a ``Correspondence`` (pairs, fitted vertices in the other mesh's frame and units,
    which mesh was fitted, coverage statistics, phase timings in seconds).
    """
    t_start = time.perf_counter() if t_start is None else t_start

    def report(frac, msg):
        if progress is not None:
            progress(float(frac), msg)

    fit.normalise()
    report(0.05, "building the fitting system")
    fit.build()
    x, state = _run_schedule(fit, report)
    pairs = np.zeros((0, 2), np.int64)
    if pair:
        report(0.87, "pairing triangles")
        t0 = time.perf_counter()
        pairs = pair_fitted(x[:fit.n], fit.Vo_n, fit.fitted, fit.Vs, fit.Fs, fit.Vt, fit.Ft, fit.settings)
        fit.timings["pairing"] = time.perf_counter() - t0
    report(0.95, "measuring the fit")
    corr = _measured_correspondence(fit, x[:fit.n], pairs, state, t_start)
    report(1.0, "done")
    return corr


class FitInputs:
    """The checked inputs of one direct fit and what is derived from them step by step.

    ``settings``: FitSettings or None (the defaults), validated here. After ``__init__``: meshes (Vs, Fs, Vt, Ft float64/int64), M (q, 2) deduplicated markers,
    ``fitted`` "source" | "target", Vf/Ff the fitted mesh, Vo/Fo the other, fv/ov (p,) marker
    vertices and partners, ``similarity`` (orientation.py), ``timings``. ``normalise()`` adds
    center (3,), L (the other mesh's diagonal), Vo_n, partner (p, 3), Vref (n, 3) in the fit's
    normalised units; ``build()`` adds ``system`` (_FitSystem) and ``surface`` (SurfaceIndex).
    """

    def __init__(self, Vs, Fs, Vt, Ft, markers, settings=None):
        t0 = time.perf_counter()
        settings = (settings or FitSettings()).validated()
        self.settings = settings
        self.timings = {}
        self.Vs, self.Fs = as_mesh(Vs, Fs, "source")
        self.Vt, self.Ft = as_mesh(Vt, Ft, "target")
        self.M = parse_markers(markers, self.Vs.shape[0], self.Vt.shape[0])
        fitted = settings.fitted
        if fitted == "auto":
            fitted = "source" if self.Fs.shape[0] <= self.Ft.shape[0] else "target"
        self.fitted = fitted
        if fitted == "source":
            self.Vf, self.Ff, self.Vo, self.Fo = self.Vs, self.Fs, self.Vt, self.Ft
        else:
            self.Vf, self.Ff, self.Vo, self.Fo = self.Vt, self.Ft, self.Vs, self.Fs
        self.n = self.Vf.shape[0]
        self.fv, self.ov = fitted_markers(self.M, fitted, self.Vo)
        if degenerate_triangles(self.Vf, self.Ff).all():  # before the marker checks: the plainer reason
            raise CorrespondenceError("the fitted mesh has no usable triangle (all are degenerate)")
        self.similarity = (check_orientable if settings.orient else marker_similarity)(self.Vs, self.Vt, self.M)
        if not bounding_box_diagonal(self.Vo) > 0:
            raise CorrespondenceError(f"the {'target' if fitted == 'source' else 'source'} "
                                      "mesh has zero size (all vertices coincide)")
        if not bounding_box_diagonal(self.Vf) > 0:
            raise CorrespondenceError(f"the {fitted} mesh has zero size (all vertices coincide)")
        self.timings["validate"] = time.perf_counter() - t0

    def normalise(self):
        """Alignment and normalisation (module docstring): the other mesh centred and divided by
        its diagonal L; the fitted reference mapped by the marker similarity (``settings.align``)."""
        t0 = time.perf_counter()
        Vo = self.Vo
        self.center = 0.5 * (Vo.max(0) + Vo.min(0))
        self.L = L = bounding_box_diagonal(Vo)
        self.Vo_n = (Vo - self.center) / L
        self.partner = self.Vo_n[self.ov]                   # (p, 3)
        Vf_n0 = self.Vf / L
        if self.settings.align:
            s, R, t = similarity_from_markers(Vf_n0[self.fv], self.partner)
        else:
            s, R, t = 1.0, np.eye(3), -self.center / L
        self.Vref = s * (Vf_n0 @ R.T) + t
        self.timings["align"] = time.perf_counter() - t0

    def build(self):
        """The fitting system of the normalised reference and the other surface's index."""
        st = self.settings
        t0 = time.perf_counter()
        self.system = _FitSystem(self.Vref, self.Ff, self.fv, st.w_smooth, st.w_identity, st.backend)
        self.timings["build"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        self.surface = SurfaceIndex(self.Vo_n, self.Fo)
        self.timings["surface_index"] = time.perf_counter() - t0


def _run_schedule(fit, report):
    """The weight schedule (one solve per ``w_closest`` entry, closest points before each
    non-zero one), then the settle passes. Returns (x (N, 3) unknowns, state dict: last_tri,
    n_without, settle_info)."""
    settings, system, timings, n = fit.settings, fit.system, fit.timings, fit.n
    x = np.vstack([fit.Vref, system.v4_ref])            # (N, 3) unknowns
    targets = np.zeros((n, 3))
    has_target = np.zeros(n, dtype=bool)
    n_steps = len(settings.w_closest)
    t_closest_total = 0.0
    n_without = 0
    last_tri = None
    for it, wc in enumerate(settings.w_closest):
        report(0.1 + 0.75 * it / n_steps, f"fitting: step {it + 1}/{n_steps} (w_C = {wc:g})")
        t_it = time.perf_counter()
        tc = 0.0
        if wc > 0:
            targets, last_tri, tc = _closest_step(fit.surface, x, fit.Ff, n, settings.max_normal_angle_deg,
                                                  None if it == 0 else last_tri)
            has_target = last_tri >= 0
            n_without = int(n - has_target.sum())
            t_closest_total += tc
        x, tf, ts = _checked_step(system, x, fit.partner, wc, targets, has_target)
        timings[f"iteration_{it}"] = time.perf_counter() - t_it
        timings[f"closest_points_{it}"] = tc
        timings[f"factor_{it}"] = tf
        timings[f"solve_{it}"] = ts
    settle_info = {"settle_passes": 0, "settle_movement": None}
    if settings.settle and settings.settle_passes > 0 and settings.w_closest[-1] > 0:
        report(0.85, "fitting: settling")
        x, last_tri, targets, has_target, n_without, t_c, settle_info = _settle(
            system, fit.surface, x, fit.partner, fit.Ff, n, settings, targets, has_target,
            last_tri, n_without, timings)
        t_closest_total += t_c
    timings["closest_points"] = t_closest_total
    return x, {"last_tri": last_tri, "n_without": n_without, "settle_info": settle_info}


def _measured_correspondence(fit, Xn, pairs, state, t_start):
    """The Correspondence of a direct fit: fitted vertices Xn (n, 3) (normalised units) back in the
    other mesh's units, the statistics (distances of the fitted surface to the other surface),
    the orientation record and the timings."""
    from .store import Correspondence, mesh_fingerprint
    settings, system, timings, n = fit.settings, fit.system, fit.timings, fit.n
    last_tri, settle_info = state["last_tri"], state["settle_info"]
    t0 = time.perf_counter()
    # the fitted surface: vertices of the fitted mesh's usable triangles (loose vertices and
    # ones only on degenerate triangles never move and are not part of the fit)
    on_surface = np.zeros(n, dtype=bool)
    on_surface[system.F_valid.ravel()] = True
    dist = fit.surface.query(Xn[on_surface], None,
                             hint=None if last_tri is None else last_tri[on_surface])[2]
    stats = fit_stats(pairs, fit.Vs, fit.Fs, fit.Vt, fit.Ft, fit.M, dist, fit.L, n_markers=fit.fv.size,
                      n_degenerate_fitted=system.n_degenerate, n_without_closest_point=state["n_without"],
                      n_unknowns=system.free.size, n_measured_vertices=on_surface.sum())
    stats["settle_passes"] = int(settle_info["settle_passes"])
    orientation_stats, orientation = orientation_record(fit.similarity, fit.Vs, fit.M, settings.orient)
    stats.update(orientation_stats)
    if settle_info["settle_movement"] is not None:
        stats["settle_movement_relative"] = float(settle_info["settle_movement"])
    timings["stats"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    corr = Correspondence(
        pairs=pairs, fitted_vertices=Xn * fit.L + fit.center, fitted=fit.fitted, stats=stats,
        timings=timings, source_fingerprint=mesh_fingerprint(fit.Vs, fit.Fs),
        target_fingerprint=mesh_fingerprint(fit.Vt, fit.Ft), settings=settings.to_dict(),
        markers=fit.M, orientation=orientation)
    # transient (not saved): each fitted vertex's distance to the other surface, fraction of the
    # other diagonal (NaN off the fitted surface); quality.fit_quality reuses it (issue 12)
    corr.fitted_gaps = np.full(n, np.nan)
    corr.fitted_gaps[on_surface] = dist
    return corr
