"""Coarse-to-fine fitting for production-size meshes (issue 14). No bpy.

A fit does not need every vertex of a million-triangle sculpt to place correspondences that a
proxy of a few ten thousand triangles already pins down. Above ``COARSE_ABOVE`` fitted
triangles, ``correspond.fit_correspondence`` hands the work to :func:`fit_coarse_to_fine`:

1. **Proxy** (:func:`cluster_decimate`): vertex clustering on a uniform grid; a cell never
   spans two connected components, and a cell whose normals spread widely is split in two
   across the direction of largest spread (so the two sides of a thin part -- lips,
   eyelids, a tail against a leg -- never merge); each cluster is represented by one of its own vertices
   (the one nearest the cluster's mean, or its marker vertex: a marker is always a proxy
   vertex, so markers stay hard constraints). Triangles whose corners fall in three
   different clusters survive (orientation kept, duplicates dropped). The grid is sized by
   the surface area for about ``proxy_triangles`` triangles (two refinements of the cell).
2. **Coarse fit**: the proxy is fitted with the existing method (thesis chapter 3, the same
   settings and schedule) onto the other surface -- itself through a proxy of
   ``OTHER_PROXY_TRIANGLES`` when it has more than ``OTHER_PROXY_ABOVE`` triangles (marker
   partners kept as proxy vertices), since far from a surface a closest-point query costs
   in proportion to the surface's density.
3. **Interpolation** (a linear operator plus a per-triangle affine map): every fitted-mesh
   vertex is projected onto the proxy's reference surface (normal-compatible closest point
   among the proxy triangles with the nearest centroids, ``closest.NearbySurface``);
   its fitted position is the barycentric combination of the proxy triangle's fitted corners
   plus its offset from the proxy surface mapped by that triangle's deformation gradient
   (the Sumner frame with the scaled normal as third column), so surface detail finer than
   the proxy rides along.
4. **Refinement at full resolution** (``REFINE_PASSES`` passes): closest points on the other
   surface (``NearbySurface``: local, the points are near it; candidate sets kept between the
   passes), then the cheap vertex-only solve ``(H + lambda L + eps I) u = H (c - x)`` for the
   displacement u (H: 1 where a closest point exists, L: the graph Laplacian of the fitted
   mesh), by block Jacobi-preconditioned conjugate gradients (three coordinates at once);
   marker vertices are held exactly at their partners (u = 0 there).
5. **Pairing** runs at full resolution, as in the direct fit (the other mesh's centroids,
   normals and centroid tree reused from its ``NearbySurface``).

A small fitted mesh onto a dense other mesh (more than ``OTHER_PROXY_ABOVE`` triangles) takes
steps 2, 4 and 5 with the fitted mesh as its own proxy (``fit_coarse_to_fine`` with
``proxy_triangles=0``): the schedule runs against the dense mesh's proxy, the passes and the
pairing against the dense mesh itself.

Memory and time grow with the mesh (the proxy fit is of fixed size); the direct fit's
fourth-vertex system is never formed at full resolution.

Units: as in ``fitting.py``: the other mesh's coordinates divided by its bounding-box
diagonal ("normalised") during refinement; results in the other mesh's frame and units.
"""

import math
import time
from dataclasses import replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import CorrespondenceError
from ..solver.gradients import invert_frames, triangle_frames
from ..solver.mesh import (bounding_box_diagonal, degenerate_triangles, triangle_areas, triangle_normals,
                           triangle_quality, vertex_normals)
from .closest import NearbySurface
from .fitting import FitInputs, fit_direct, fit_stats, fitted_markers, pair_fitted

__all__ = ["COARSE_ABOVE", "PROXY_TRIANGLES", "proxy_size", "other_proxy_size", "cluster_decimate",
           "interpolation", "fit_coarse_to_fine"]

# fitted triangles above which the fit goes through a proxy, and the proxy's size
COARSE_ABOVE = 60_000
PROXY_TRIANGLES = 20_000
# the other mesh's proxy for the proxy fit (when it is larger than OTHER_PROXY_ABOVE)
OTHER_PROXY_ABOVE = 120_000
OTHER_PROXY_TRIANGLES = 60_000
REFINE_PASSES = 2
REFINE_SMOOTH = 1.0        # lambda: weight of the Laplacian of the refinement displacement
_CG_ITERATIONS = 30
_CG_RTOL = 1e-4


def proxy_size(fitted_triangles, coarse=None):
    """Proxy triangle count for a fit of ``fitted_triangles``, or 0 for a direct fit.

    coarse: None = automatic (``PROXY_TRIANGLES`` above ``COARSE_ABOVE``), False/0 = never,
    an int = always, with that many proxy triangles (when smaller than the mesh).
    """
    if coarse is None:
        return PROXY_TRIANGLES if fitted_triangles > COARSE_ABOVE else 0
    if coarse is False or coarse is True:
        return PROXY_TRIANGLES if coarse and fitted_triangles > PROXY_TRIANGLES else 0
    try:
        c = int(coarse)
    except (TypeError, ValueError):
        raise CorrespondenceError(f"coarse must be None, False or a triangle count, got {coarse!r}") from None
    if c < 0:
        raise CorrespondenceError(f"coarse proxy size must be >= 0, got {c}")
    return c if 0 < c < fitted_triangles else 0


def _clusters(V, nrm, comp, h):
    """Cluster id (n,) of each vertex for grid cell size h, and the count.

    Cells never span two connected components (comp (n,)); a cell whose vertex normals
    spread widely (the two sides of a thin part, a sharp crease) is split in two across the
    direction of largest spread (principal axis of the normals' covariance)."""
    lo = V.min(axis=0)
    cell = np.floor((V - lo) / h).astype(np.int64)
    dims = cell.max(axis=0) + 1
    key = ((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]) * (int(comp.max()) + 1) + comp
    _, c0 = np.unique(key, return_inverse=True)
    c0 = c0.reshape(-1)
    k0 = int(c0.max()) + 1
    cnt = np.maximum(np.bincount(c0, minlength=k0), 1).astype(np.float64)
    mean = np.stack([np.bincount(c0, weights=nrm[:, a], minlength=k0) for a in range(3)], 1)
    mean /= cnt[:, None]
    dev = nrm - mean[c0]
    cov = np.empty((k0, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(c0, weights=dev[:, a] * dev[:, b],
                                                      minlength=k0) / cnt
    w, v = np.linalg.eigh(cov)
    spread = w[:, -1] > _NORMAL_SPREAD
    side = spread[c0] & (np.einsum("ij,ij->i", dev, v[c0, :, -1]) > 0)
    _, cid = np.unique(c0 * 2 + side, return_inverse=True)
    cid = cid.reshape(-1)
    return cid, int(cid.max()) + 1


_NORMAL_SPREAD = 0.1      # largest normal variance in a cell before it is split


def cluster_decimate(V, F, proxy_triangles, keep=None, normals=None):
    """Vertex-clustering proxy of (V (n,3), F (m,3)) with about ``proxy_triangles`` triangles.

    keep: (q,) vertex ids that must be proxy vertices (markers); each is the representative
    of its own cluster. normals: the mesh's vertex normals (n, 3) if the caller has them.
    Returns (rep (c,) int64 vertex id representing each cluster, cluster
    (n,) int64 cluster of each vertex, Fc (mc,3) int64 proxy triangles in cluster ids).
    The proxy's reference vertices are V[rep] (a subset of the mesh's vertices).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    cid, count = _sized_clusters(V, F, proxy_triangles, normals)
    keep = np.unique(np.asarray([] if keep is None else keep, dtype=np.int64))
    if keep.size:
        cid, count = _split_marker_clusters(V, cid, count, keep)
    rep = _representatives(V, cid, count, keep)
    return rep, cid, _proxy_faces(cid[F], count)


def _sized_clusters(V, F, proxy_triangles, nrm=None):
    """(cid (n,), count): normal-split grid clusters whose cell size h is tuned (a few rounds, the
    count goes as 1/h^2) to give about proxy_triangles / 2 clusters (closed surface: T/2).
    nrm: the mesh's vertex normals (n, 3) when the caller has them."""
    n = V.shape[0]
    nrm = vertex_normals(V, F) if nrm is None else nrm
    adj = sp.csr_matrix((np.ones(2 * F.shape[0]), (np.r_[F[:, 0], F[:, 1]], np.r_[F[:, 1], F[:, 2]])),
                        shape=(n, n))
    comp = connected_components(adj, directed=False)[1].astype(np.int64)
    del adj
    used = np.zeros(n, bool)
    used[F.ravel()] = True
    area = float(triangle_areas(V, F).sum())
    want = max(int(proxy_triangles) // 2, 4)          # proxy vertices (closed surface: T/2)
    h = math.sqrt(max(area, 1e-300) / want)
    if not h > 0:
        h = bounding_box_diagonal(V) / max(want, 1) ** 0.5 or 1.0
    for _ in range(3):                                 # the count depends on h ~ 1/h^2
        cid, count = _clusters(V, nrm, comp, h)
        got = max(int(np.count_nonzero(np.bincount(cid[used], minlength=count))), 1)
        if abs(got - want) < 0.05 * want:
            return cid, count
        h *= math.sqrt(got / want)
    return _clusters(V, nrm, comp, h)


def _split_marker_clusters(V, cid, count, keep):
    """Markers keep (q,) unique vertex ids each get a cluster of their own: a cluster holding
    several is split, each member joining its nearest marker. Returns (cid, count)."""
    kc = cid[keep]
    order = np.argsort(kc, kind="stable")
    kc_s, keep_s = kc[order], keep[order]
    multi = np.unique(kc_s[np.r_[False, kc_s[1:] == kc_s[:-1]]])
    for cl in multi.tolist():                       # rare: a few clusters at most
        ks = keep_s[kc_s == cl]
        members = np.flatnonzero(cid == cl)
        d = ((V[members, None, :] - V[None, ks, :]) ** 2).sum(-1)
        nearest = np.argmin(d, axis=1)
        new_ids = np.r_[cl, count + np.arange(ks.size - 1)]
        cid[members] = new_ids[nearest]
        count += ks.size - 1
    return cid, count


def _representatives(V, cid, count, keep):
    """(count,) vertex representing each cluster: a marker vertex, else the member nearest the
    cluster mean."""
    cnt = np.bincount(cid, minlength=count).astype(np.float64)
    mean = np.stack([np.bincount(cid, weights=V[:, a], minlength=count) for a in range(3)], 1)
    mean /= np.maximum(cnt, 1.0)[:, None]
    d2 = ((V - mean[cid]) ** 2).sum(1)
    if keep.size:
        d2[keep] = -1.0
    o = np.lexsort((d2, cid))
    first = o[np.r_[True, cid[o][1:] != cid[o][:-1]]]
    rep = np.full(count, -1, np.int64)
    rep[cid[first]] = first
    return rep


def _proxy_faces(Fc, count):
    """The proxy's triangles from the mesh's triangles in cluster ids Fc (m, 3): collapsed ones
    dropped, duplicates (any corner order) kept once, in first-seen order."""
    ok = (Fc[:, 0] != Fc[:, 1]) & (Fc[:, 1] != Fc[:, 2]) & (Fc[:, 0] != Fc[:, 2])
    Fc = Fc[ok]
    if Fc.shape[0] == 0:
        raise CorrespondenceError("the coarse proxy of the fitted mesh has no triangle "
                                  "(the mesh is too small for coarse-to-fine fitting)")
    s = np.sort(Fc, axis=1)
    key = (s[:, 0] * count + s[:, 1]) * count + s[:, 2]
    _, idx = np.unique(key, return_index=True)
    return Fc[np.sort(idx)]


_MIN_QUALITY = 0.1


def _barycentric(Q, Vc, Fc, tri):
    """(n, 3) barycentric coordinates of points Q (n, 3) in their proxy triangles Fc[tri] of
    Vc; (1, 0, 0) where a triangle has no area (its first corner carries the point)."""
    A, B, C = Vc[Fc[tri, 0]], Vc[Fc[tri, 1]], Vc[Fc[tri, 2]]
    e1, e2, q = B - A, C - A, Q - A
    del A, B, C
    d11 = np.einsum("ij,ij->i", e1, e1)
    d12 = np.einsum("ij,ij->i", e1, e2)
    d22 = np.einsum("ij,ij->i", e2, e2)
    q1 = np.einsum("ij,ij->i", q, e1)
    q2 = np.einsum("ij,ij->i", q, e2)
    del e1, e2, q
    den = d11 * d22 - d12 * d12
    good = den > 1e-300
    den = np.where(good, den, 1.0)
    l1 = np.where(good, (d22 * q1 - d12 * q2) / den, 0.0)
    l2 = np.where(good, (d11 * q2 - d12 * q1) / den, 0.0)
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def interpolation(V, F, Vc, Fc, fallback_linear, normals=None):
    """Operator taking proxy positions to full-resolution positions.

    V (n,3), F (m,3): the full mesh (reference); Vc (c,3), Fc (mc,3): the proxy (reference).
    fallback_linear (3,3): deformation used for a degenerate proxy triangle. normals: the full
    mesh's vertex normals (n, 3) if the caller has them.
    Returns a function ``apply(Xc (c,3)) -> (n,3)`` (barycentric combination of the proxy
    triangle's corners plus the offset from the proxy surface mapped by that triangle's
    deformation gradient) and the (n,) proxy triangle of each vertex.

    Each vertex's proxy triangle is the normal-compatible one nearest to it among the proxy
    triangles with the 8 nearest centroids (``closest.NearbySurface``: the vertices lie within
    a fraction of a proxy triangle of the proxy surface); a vertex with none compatible takes
    the nearest one whatever its normal.
    """
    usable = np.flatnonzero(~degenerate_triangles(Vc, Fc))   # barycentrics need an area
    surf = NearbySurface(Vc, Fc, triangles=usable, workers=_WORKERS)
    nrm = vertex_normals(V, F) if normals is None else normals
    Q, tri, _ = surf.query(V, nrm, 90.0)
    miss = tri < 0
    if miss.any():
        Q[miss], tri[miss], _ = surf.query(V[miss], None)
    del surf
    W = _barycentric(Q, Vc, Fc, tri)                         # (n, 3)
    offset = V - Q                                            # (n, 3)
    del Q
    Rf = triangle_frames(Vc, Fc)
    poor = triangle_quality(Vc, Fc) < _MIN_QUALITY       # slivers: an ill-conditioned gradient
    Rf[poor] = np.eye(3)
    Rinv, _ = invert_frames(Rf)
    corners = Fc[tri]                                         # (n, 3) proxy vertex ids
    lin = np.asarray(fallback_linear, dtype=np.float64)
    lin_norm = float(np.linalg.norm(lin))

    def apply(Xc):
        Xc = np.asarray(Xc, dtype=np.float64)
        T = triangle_frames(Xc, Fc) @ Rinv                            # (mc, 3, 3)
        # proxy triangles poorly shaped before or after the fit, or stretched far beyond
        # the markers' similarity, carry their offsets by that similarity instead
        bad = poor | (triangle_quality(Xc, Fc) < _MIN_QUALITY) | ~np.isfinite(T).all(axis=(1, 2))
        bad |= np.linalg.norm(np.where(np.isfinite(T), T, 0.0), axis=(1, 2)) > 4.0 * lin_norm
        T[bad] = lin
        X = np.einsum("nk,nkd->nd", W, Xc[corners])
        X += np.einsum("nij,nj->ni", T[tri], offset)
        return X

    return apply, tri


# cKDTree query threads of the full-resolution phases (-1: every core)
_WORKERS = -1


def _adjacency(F, n):
    """The mesh's vertex adjacency (n, n) CSR (ones, each edge once per direction) and the degree
    (n,) of each vertex: the graph Laplacian is ``diag(degree) - adjacency``."""
    i = F.ravel()
    j = F[:, [1, 2, 0]].ravel()
    A = sp.csr_matrix((np.ones(2 * i.size), (np.r_[i, j], np.r_[j, i])), shape=(n, n))
    A.sum_duplicates()
    A.data[:] = 1.0
    return A, np.diff(A.indptr).astype(np.float64)


def _block_pcg(apply, B, dinv, iterations, rtol):
    """Jacobi-preconditioned conjugate gradients on the columns of B (n, k) at once (one
    sparse product per iteration for all columns): X (n, k) with ``apply(X) = B``; dinv (n,)
    the inverse diagonal (0 on rows held at 0, which B and apply leave at 0). Stops when every
    column's residual is below rtol of its right-hand side (as ``scipy.sparse.linalg.cg``), or
    after ``iterations``."""
    X = np.zeros_like(B)
    R = B.copy()
    Z = dinv[:, None] * R
    Pd = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    tol2 = rtol * rtol * np.einsum("ij,ij->j", B, B)
    for _ in range(iterations):
        if not (np.einsum("ij,ij->j", R, R) > tol2).any():
            break
        AP = apply(Pd)
        pap = np.einsum("ij,ij->j", Pd, AP)
        alpha = np.divide(rz, pap, out=np.zeros_like(rz), where=pap > 0)
        X += alpha * Pd
        AP *= alpha
        R -= AP
        del AP
        np.multiply(dinv[:, None], R, out=Z)
        rz_new = np.einsum("ij,ij->j", R, Z)
        beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
        Pd *= beta
        Pd += Z
        rz = rz_new
    return X


def _refine(x, Ff, fixed, fixed_pos, surface, max_angle, passes, report):
    """Full-resolution closest-point passes with the cheap vertex solve (normalised units).

    x: (n,3) start positions (changed in place and returned); fixed: (q,) marker vertex ids
    held at fixed_pos (q,3); surface: the other surface's ``NearbySurface``. Each pass solves
    ``(H + lambda L + eps I) u = H (c - x)`` on the free vertices (u = 0 on the fixed ones) to
    ``_CG_RTOL`` (the displacement to a small fraction of itself: far below the fit's
    distances).
    Returns (x, tri of the last closest points, seconds per pass).
    """
    n = x.shape[0]
    x[fixed] = fixed_pos
    free = np.ones(n, bool)
    free[fixed] = False
    t0 = time.perf_counter()
    adj, degree = _adjacency(Ff, n)
    t_adj = time.perf_counter() - t0
    tri = None
    times = []
    for p in range(passes):
        report(p, passes)
        t0 = time.perf_counter()
        nrm = vertex_normals(x, Ff)
        c, tri, _ = surface.query(x, nrm, max_angle, warm=p > 0)   # moved little: warm
        del nrm
        has = ((tri >= 0) & free).astype(np.float64)
        rhs = np.where(np.isfinite(c), c - x, 0.0)
        rhs *= has[:, None]
        del c
        diag = has + 1e-6 + REFINE_SMOOTH * degree
        dinv = np.where(free, 1.0 / diag, 0.0)

        def apply(U):
            out = adj @ U
            out *= -REFINE_SMOOTH
            out += diag[:, None] * U
            out[fixed] = 0.0                      # u = 0 on the fixed vertices
            return out

        x += _block_pcg(apply, rhs, dinv, _CG_ITERATIONS, _CG_RTOL)
        times.append(time.perf_counter() - t0 + (t_adj if p == 0 else 0.0))
    return x, tri, times


def other_proxy_size(other_triangles, coarse=None):
    """Triangles of the other mesh's proxy for the proxy fit (``OTHER_PROXY_TRIANGLES`` when it
    has more than ``OTHER_PROXY_ABOVE``), or 0; coarse False: 0 (the direct fit)."""
    if coarse is False:
        return 0
    return OTHER_PROXY_TRIANGLES if other_triangles > OTHER_PROXY_ABOVE else 0


def fit_coarse_to_fine(Vs, Fs, Vt, Ft, M, settings, fitted, proxy_triangles, progress=None,
                       t_start=None, other_triangles=None):
    """The coarse-to-fine fit (module docstring). Arguments as ``fit_correspondence`` after
    its validation: meshes checked (float64 / int64), M (q,2) deduplicated markers, settings
    validated, fitted "source" | "target"; proxy_triangles: the fitted mesh's proxy size, 0 =
    the fitted mesh itself is fitted (a small mesh onto a dense one); other_triangles: the other
    mesh's proxy size, None = ``other_proxy_size``, 0 = none. Returns a Correspondence.
    """

    t_start = time.perf_counter() if t_start is None else t_start
    timings = {}

    def report(frac, msg):
        if progress is not None:
            progress(float(frac), msg)

    if fitted == "source":
        Vf, Ff, Vo, Fo = Vs, Fs, Vt, Ft
    else:
        Vf, Ff, Vo, Fo = Vt, Ft, Vs, Fs
    if other_triangles is None:
        other_triangles = other_proxy_size(Fo.shape[0])
    fv, ov = fitted_markers(M, fitted, Vo)
    meshes = (Vs, Fs, Vt, Ft)
    t0 = time.perf_counter()
    deg_f = degenerate_triangles(Vf, Ff)
    deg_o = degenerate_triangles(Vo, Fo)
    timings["degenerate"] = time.perf_counter() - t0
    X, cc, proxy_f, other_size = _proxy_fit(meshes, M, settings, fitted, proxy_triangles,
                                            other_triangles, fv, ov, report, timings)

    # refinement and pairing in the normalised frame (as in the direct fit)
    t0 = time.perf_counter()
    center = 0.5 * (Vo.max(0) + Vo.min(0))
    L = bounding_box_diagonal(Vo)
    Vo_n = (Vo - center) / L
    surface = NearbySurface(Vo_n, Fo, triangles=np.flatnonzero(~deg_o), workers=_WORKERS)
    timings["surface_index"] = time.perf_counter() - t0
    x = (X - center) / L
    del X
    x, tri, ptimes = _refine(
        x, Ff, fv, Vo_n[ov], surface, settings.max_normal_angle_deg, REFINE_PASSES,
        lambda p, P: report(0.65 + 0.2 * p / P, f"coarse-to-fine: full-resolution pass {p + 1}/{P}"))
    for i, t in enumerate(ptimes):
        timings[f"refine_{i}"] = t
    if not np.all(np.isfinite(x)):
        raise CorrespondenceError("coarse-to-fine fitting produced non-finite positions")

    report(0.87, "pairing triangles")
    t0 = time.perf_counter()
    pairs = _pair_full(x, Ff, deg_f, surface, Fo, fitted, Ft.shape[0], settings)
    timings["pairing"] = time.perf_counter() - t0

    report(0.95, "measuring the fit")
    corr = _coarse_correspondence(meshes, M, settings, fitted, x, tri, surface, (center, L), pairs,
                                  fv, cc, (proxy_f, other_size), deg_f, timings, t_start)
    report(1.0, "done")
    return corr


def _pair_full(x, Ff, deg_f, other, Fo, fitted, mt, settings):
    """Triangle pairs (K, 2) at full resolution: the fitted mesh's positions x (n_f, 3) against
    the other mesh (triangles Fo), whose centroids, unit normals and centroid tree come from its
    ``NearbySurface`` ``other`` (built on the triangles not degenerate in the other's reference):
    the pairs of ``fitting.pair_fitted`` (thesis 3.2) without recomputing the other side.
    deg_f (m_f,): the fitted mesh's degenerate triangles (reference); mt: the target's
    triangle count."""
    from .pairing import pair_centroids
    tid_f = np.flatnonzero(~deg_f)
    Fv = Ff[tid_f]
    cf = x[Fv].mean(axis=1)
    nf = triangle_normals(x, Fv)
    del Fv
    co, no, tid_o, tree_o = other.centroids, other.unit_normals, other.ids, other.tree
    tree_f = cKDTree(cf, balanced_tree=False)     # (exact neighbours; faster to build here)
    cos_min = 0.0 if settings.max_normal_angle_deg == 90.0 else \
        float(np.cos(np.radians(settings.max_normal_angle_deg)))
    # the radius: a fraction of the source's box (as placed; the vertices of its triangles)
    Vsrc, Fsrc = (x, Ff) if fitted == "source" else (other.V, Fo)
    used = np.zeros(Vsrc.shape[0], bool)
    used[Fsrc.ravel()] = True
    radius = settings.pair_threshold * bounding_box_diagonal(Vsrc[used])
    if fitted == "source":
        return pair_centroids(cf, nf, tid_f, co, no, tid_o, radius, cos_min, mt, tree_s=tree_f,
                              tree_t=tree_o, workers=_WORKERS)
    return pair_centroids(co, no, tid_o, cf, nf, tid_f, radius, cos_min, mt, tree_s=tree_o,
                          tree_t=tree_f, workers=_WORKERS)


def _proxy_fit(meshes, M, settings, fitted, proxy_triangles, other_triangles, fv, ov, report,
               timings):
    """The direct fit of the fitted mesh's proxy (the mesh itself when proxy_triangles is 0)
    onto the other mesh's proxy (the mesh itself when other_triangles is 0), interpolated to
    the full fitted mesh. Returns (X (n_f, 3) in the other mesh's frame and units, the proxy
    fit's Correspondence, (Vc, Fc) the fitted proxy or None, the other's proxy size or 0)."""
    from .orientation import similarity_from_markers
    Vs, Fs, Vt, Ft = meshes
    col = 0 if fitted == "source" else 1
    Vf, Ff, Vo, Fo = (Vs, Fs, Vt, Ft) if fitted == "source" else (Vt, Ft, Vs, Fs)
    Mc = M.copy()
    nrm = None
    if proxy_triangles:
        report(0.0, "coarse-to-fine: building the proxy")
        t0 = time.perf_counter()
        nrm = vertex_normals(Vf, Ff)
        rep, cid, Fc = cluster_decimate(Vf, Ff, proxy_triangles, keep=fv, normals=nrm)
        Vc = Vf[rep]
        Mc[:, col] = cid[M[:, col]]
        timings["proxy"] = time.perf_counter() - t0
    else:
        Vc, Fc = Vf, Ff

    def coarse_progress(frac, msg):
        report(0.05 + 0.55 * frac, f"coarse-to-fine: proxy fit: {msg}")

    # a dense other mesh gets a proxy too: the proxy fit's closest points then cost what a
    # proxy-size fit costs (far from a surface a query's work grows with the surface's
    # density); the full-resolution passes use the full other surface
    ocol = 1 - col
    if other_triangles:
        t0 = time.perf_counter()
        orep, ocid, Foc = cluster_decimate(Vo, Fo, other_triangles, keep=ov)
        Voc = Vo[orep]
        Mc[:, ocol] = ocid[M[:, ocol]]
        timings["proxy_other"] = time.perf_counter() - t0
    else:
        Voc, Foc = Vo, Fo
    t0 = time.perf_counter()
    cset = replace(settings, fitted=fitted)
    # only the proxy fit's positions and distance figures are used: no pairing
    if fitted == "source":
        cc = fit_direct(FitInputs(Vc, Fc, Voc, Foc, Mc, cset), coarse_progress, pair=False)
    else:
        cc = fit_direct(FitInputs(Voc, Foc, Vc, Fc, Mc, cset), coarse_progress, pair=False)
    timings["coarse_fit"] = time.perf_counter() - t0
    for k, v in cc.timings.items():
        timings[f"coarse_{k}"] = v
    if not proxy_triangles:
        return cc.fitted_vertices, cc, None, Foc.shape[0] if other_triangles else 0

    report(0.62, "coarse-to-fine: interpolating to full resolution")
    t0 = time.perf_counter()
    s_, R_, _ = similarity_from_markers(Vf[fv], Vo[ov])
    apply, _ = interpolation(Vf, Ff, Vc, Fc, s_ * R_, normals=nrm)
    X = apply(cc.fitted_vertices)                      # other mesh's frame and units
    timings["interpolate"] = time.perf_counter() - t0
    return X, cc, (Vc, Fc), Foc.shape[0] if other_triangles else 0


def _coarse_correspondence(meshes, M, settings, fitted, x, tri, surface, frame, pairs, fv, cc, proxy,
                           deg_f, timings, t_start):
    """The Correspondence of a coarse-to-fine fit: x (n_f, 3) the refined fit in the normalised
    frame ``frame`` = (center (3,), L), tri (n_f,) its last closest triangles, statistics as the
    direct fit's plus the proxy's; deg_f (m_f,) the fitted mesh's degenerate triangles."""
    from .store import Correspondence, mesh_fingerprint
    Vs, Fs, Vt, Ft = meshes
    Vf, Ff = (Vs, Fs) if fitted == "source" else (Vt, Ft)
    center, L = frame
    proxy_f, other_size = proxy
    t0 = time.perf_counter()
    n_without = int((tri < 0).sum()) if tri is not None else 0
    on_surface = np.zeros(Vf.shape[0], dtype=bool)
    on_surface[Ff[~deg_f].ravel()] = True
    dist = surface.query(x, None, warm=True)[2][on_surface]     # the last pass's candidates
    stats = fit_stats(pairs, Vs, Fs, Vt, Ft, M, dist, L, n_markers=fv.size,
                      n_degenerate_fitted=deg_f.sum(), n_without_closest_point=n_without,
                      n_unknowns=cc.stats.get("n_unknowns", 0), n_measured_vertices=on_surface.sum())
    if proxy_f is not None:
        Vc, Fc = proxy_f
        stats.update({"coarse_proxy_vertices": int(Vc.shape[0]),
                      "coarse_proxy_triangles": int(Fc.shape[0])})
    if other_size:
        stats["coarse_other_proxy_triangles"] = int(other_size)
    stats["coarse_proxy_mean_distance_relative"] = float(cc.stats.get("mean_distance_relative", 0.0))
    timings["stats"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    return Correspondence(
        pairs=pairs, fitted_vertices=x * L + center, fitted=fitted, stats=stats,
        timings=timings, source_fingerprint=mesh_fingerprint(Vs, Fs),
        target_fingerprint=mesh_fingerprint(Vt, Ft), settings=settings.to_dict(),
        markers=M)
