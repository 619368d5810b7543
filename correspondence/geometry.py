"""Geometry helpers for the correspondence fitting: mesh checks, normals, closest points.

Conventions: vertices ``V`` are ``(n, 3)`` float64, triangles ``F`` are ``(m, 3)`` int64.
Lengths are in the mesh's own units. Everything is vectorised over points/triangles.
"""

import numpy as np
from scipy.spatial import cKDTree

from .errors import CorrespondenceError

__all__ = [
    "as_mesh",
    "closest_points_on_triangles",
    "SurfaceIndex",
    "closest_points",
]

# cKDTree query threads (more threads were slower here: small batches, shared cores)
_WORKERS = 1


def as_mesh(V, F, name="mesh"):
    """Validate and convert a triangle mesh.

    V: (n, 3) finite coordinates; F: (m, 3) indices into V. Returns (V float64, F int64),
    both C-contiguous. Raises CorrespondenceError with a one-line message otherwise.
    """
    try:
        V = np.ascontiguousarray(V, dtype=np.float64)
    except (TypeError, ValueError):
        raise CorrespondenceError(f"{name}: vertices are not a numeric (n, 3) array") from None
    if V.ndim != 2 or V.shape[1] != 3:
        raise CorrespondenceError(f"{name}: vertices must have shape (n, 3), got {V.shape}")
    if V.shape[0] == 0:
        raise CorrespondenceError(f"{name}: the mesh has no vertices")
    if not np.all(np.isfinite(V)):
        raise CorrespondenceError(f"{name}: vertex coordinates contain NaN or infinity")
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3:
        raise CorrespondenceError(f"{name}: triangles must have shape (m, 3), got {F.shape}")
    if F.shape[0] == 0:
        raise CorrespondenceError(f"{name}: the mesh has no triangles")
    if not np.issubdtype(F.dtype, np.integer):
        if np.issubdtype(F.dtype, np.floating) and np.all(F == np.round(F)):
            F = F.astype(np.int64)
        else:
            raise CorrespondenceError(f"{name}: triangle indices must be integers")
    F = np.ascontiguousarray(F, dtype=np.int64)
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise CorrespondenceError(
            f"{name}: triangle index out of range (mesh has {V.shape[0]} vertices, "
            f"indices span {int(F.min())}..{int(F.max())})")
    return V, F


def closest_points_on_triangles(P, A, B, C):
    """Closest point to each P[i] on triangle (A[i], B[i], C[i]).

    P, A, B, C: (k, 3). Returns Q (k, 3). Exact (Voronoi-region method); degenerate
    triangles give a point on the triangle's edges/vertices, never NaN.
    """
    ab = B - A
    ac = C - A
    ap = P - A
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = P - B
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = P - C
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    def safe_div(num, den):
        out = np.zeros_like(num)
        ok = den != 0
        out[ok] = num[ok] / den[ok]
        return np.clip(out, 0.0, 1.0)

    # interior (barycentric), computed first and overwritten by boundary regions
    den = va + vb + vc
    v = safe_div(vb, den)
    w = safe_div(vc, den)
    Q = A + ab * v[:, None] + ac * w[:, None]
    done = np.zeros(P.shape[0], dtype=bool)

    def put(mask, value):
        m = mask & ~done
        if m.any():
            Q[m] = value(m)
            done[m] = True

    put((d1 <= 0) & (d2 <= 0), lambda m: A[m])
    put((d3 >= 0) & (d4 <= d3), lambda m: B[m])
    put((d6 >= 0) & (d5 <= d6), lambda m: C[m])
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0),
        lambda m: A[m] + ab[m] * safe_div(d1[m], d1[m] - d3[m])[:, None])
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0),
        lambda m: A[m] + ac[m] * safe_div(d2[m], d2[m] - d6[m])[:, None])
    put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
        lambda m: B[m] + (C[m] - B[m]) * safe_div(d4[m] - d3[m],
                                                  (d4[m] - d3[m]) + (d5[m] - d6[m]))[:, None])
    # Degenerate triangles that fell into the "interior" branch (den == 0): use the best
    # of the three edge projections so that the point is still on the triangle.
    bad = (~done) & ~(den > 0)
    if bad.any():
        best = None
        bestd = None
        for U, W in ((A, B), (B, C), (C, A)):
            u, wv, p = U[bad], W[bad], P[bad]
            e = wv - u
            t = safe_div(np.einsum("ij,ij->i", p - u, e), np.einsum("ij,ij->i", e, e))
            q = u + e * t[:, None]
            d = ((p - q) ** 2).sum(1)
            if best is None:
                best, bestd = q, d
            else:
                sel = d < bestd
                best[sel] = q[sel]
                bestd[sel] = d[sel]
        Q[bad] = best
    return Q


class SurfaceIndex:
    """Exact closest-point queries on a fixed triangle surface, with an optional normal test.

    Built once per surface; each query returns, for every point, the closest point on the
    surface among the triangles whose unit normal n_t satisfies ``dot(n_t, n_p) > cos(angle)``
    for the point's normal n_p (or among all triangles without normals).

    Exactness: every triangle t is cut into s_t**2 congruent sub-triangles (s_t chosen so
    that their bounding radius about their centroid is at most r0, the median triangle
    radius; s_t <= 32) and a cKDTree holds the sub-triangle centroids. Every point of t is
    then within r_bound of one of t's samples, so a triangle none of whose samples is among
    the k nearest is at least (k-th sample distance) - r_bound away. The k nearest samples'
    triangles are evaluated exactly; the answer is accepted when the best distance is below
    that bound, otherwise k grows (x4) for the points still in doubt.

    Bounded work: with a normal test, a point whose normal is zero or non-finite (a loose
    vertex, or one with no area around) has no valid closest point and costs no tree query;
    a point with no normal-compatible triangle among its ``max_k`` nearest samples (default
    ``MAX_K``) is given up (no closest point) rather than growing k up to every sample.

    Counters (for tests and benchmarks): ``n_tree_queries`` (cKDTree.query calls) and
    ``n_neighbours`` (sum over queried points of the k asked for), cumulative.

    V: (n, 3), F: (m, 3). Zero-area triangles are ignored.
    """

    _MAX_SUB = 32
    _QUANTILE = 0.5
    MAX_K = 2048
    _BLOCK = 1 << 21          # (point, sample) entries per block of the exact completion

    def __init__(self, V, F):
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        self.V = V
        self.F = F
        tri = V[F]                                   # (m, 3, 3)
        c = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        cn = np.linalg.norm(c, axis=1)
        valid = cn > 0
        self.normals = np.zeros_like(c)
        self.normals[valid] = c[valid] / cn[valid, None]
        ids = np.flatnonzero(valid)
        if ids.size == 0:
            raise CorrespondenceError("surface has no triangle with non-zero area")
        g = tri.mean(axis=1)
        R = np.sqrt(((tri - g[:, None, :]) ** 2).sum(-1).max(axis=1))
        r0 = float(np.quantile(R[ids], self._QUANTILE))
        if not r0 > 0:
            r0 = float(R[ids].max())
        s = np.clip(np.ceil(R[ids] / r0 - 1e-9), 1, self._MAX_SUB).astype(np.int64)
        pts = [g[ids[s == 1]]]
        owner = [ids[s == 1]]
        Rs = R[ids] / s
        for sv in np.unique(s[s > 1]):
            t_ids = ids[s == sv]
            i, j = np.meshgrid(np.arange(sv), np.arange(sv), indexing="ij")
            up = (i + j) <= sv - 1
            dn = (i + j) <= sv - 2
            bu = np.stack([(i[up] + 1 / 3) / sv, (j[up] + 1 / 3) / sv], 1)
            bd = np.stack([(i[dn] + 2 / 3) / sv, (j[dn] + 2 / 3) / sv], 1)
            b = np.vstack([bu, bd])                  # (sv*sv, 2) barycentric (u, v)
            A_, B_, C_ = tri[t_ids, 0], tri[t_ids, 1], tri[t_ids, 2]
            P = (A_[:, None, :] + (B_ - A_)[:, None, :] * b[None, :, 0:1]
                 + (C_ - A_)[:, None, :] * b[None, :, 1:2])
            pts.append(P.reshape(-1, 3))
            owner.append(np.repeat(t_ids, b.shape[0]))
        self.sample_owner = np.concatenate(owner)
        rho = np.zeros(F.shape[0])
        rho[ids] = Rs
        self.sample_rho = rho[self.sample_owner] * (1 + 1e-9) + 1e-300
        self.r_bound = float(self.sample_rho.max())
        self.tree = cKDTree(np.vstack(pts))
        self.n_tree_queries = 0
        self.n_neighbours = 0
        self.n_samples = self.sample_owner.size
        self.A = np.ascontiguousarray(tri[:, 0])
        self.B = np.ascontiguousarray(tri[:, 1])
        self.C = np.ascontiguousarray(tri[:, 2])

    def _eval(self, P, tris, Np, cos_min):
        """Distances (k, c) and points (k, c, 3) of P (k, 3) to candidate triangles (k, c)."""
        k, cc = tris.shape
        t = tris.ravel()
        Pr = np.repeat(P, cc, axis=0)
        Q = closest_points_on_triangles(Pr, self.A[t], self.B[t], self.C[t])
        d = np.sqrt(((Pr - Q) ** 2).sum(1)).reshape(k, cc)
        if Np is not None:
            dots = np.einsum("ij,ij->i", self.normals[t], np.repeat(Np, cc, axis=0))
            d[(dots <= cos_min).reshape(k, cc)] = np.inf
        return d, Q.reshape(k, cc, 3)

    def query(self, P, normals=None, max_angle_deg=90.0, k=8, hint=None, max_k=None):
        """Closest valid surface points.

        P: (p, 3) query points; normals: (p, 3) normals for the normal test or None for no
        test; max_angle_deg: the largest accepted angle between a point's normal and a
        triangle's normal (strict; 90 means dot > 0). Returns (Q (p, 3), tri (p,) int64,
        dist (p,)); rows with no valid triangle have tri = -1, dist = inf and Q = P.
        hint: optional (p,) triangle ids (-1 = none), e.g. the previous answer; a valid
        hint only speeds the search up (the result is the same).
        max_k: with normals, the largest k tried for a first valid candidate (default
        ``MAX_K``); points with none within it, and points whose normal is zero or
        non-finite, get no closest point (tri = -1). Without normals every point gets one.

        Search: the k nearest samples give a first valid candidate at distance d (k grows
        x4 for points with none, up to max_k); then all samples within d + r_bound are
        examined, which contains every triangle that could be closer (exact).
        """
        P = np.asarray(P, dtype=np.float64)
        p = P.shape[0]
        Np = None if normals is None else np.asarray(normals, dtype=np.float64)
        cos_min = 0.0 if max_angle_deg == 90.0 else float(np.cos(np.radians(max_angle_deg)))
        Q = P.copy()
        tri = np.full(p, -1, dtype=np.int64)
        dist = np.full(p, np.inf)
        ns = self.n_samples
        pending = np.arange(p)
        cap = ns
        if Np is not None:
            # a zero or non-finite normal has no valid triangle: no query at all
            good = np.all(np.isfinite(Np), axis=1) & np.any(Np != 0, axis=1)
            pending = np.flatnonzero(good)
            cap = min(ns, int(self.MAX_K if max_k is None else max_k))
            cap = max(cap, min(k, ns))
        doubt = []
        # seen[i]: every sample closer than this to point i has had its triangle evaluated
        # (later, larger-k queries skip them)
        seen = np.zeros(p)
        if hint is not None:
            hint = np.asarray(hint, dtype=np.int64).reshape(p)
            has = pending[(hint[pending] >= 0) & (hint[pending] < self.F.shape[0])]
            if has.size:
                self._update(has, hint[has][:, None], P, Np, cos_min, Q, tri, dist)
                ok = np.isfinite(dist[pending])
                doubt.append(pending[ok])
                pending = pending[~ok]
        kk = min(k, cap)
        while pending.size:
            full = kk >= ns
            step = max(1, 300000 // kk)
            still = []
            for s0 in range(0, pending.size, step):
                rows = pending[s0:s0 + step]
                cd, ci = self.tree.query(P[rows], k=kk, workers=_WORKERS)
                self.n_tree_queries += 1
                self.n_neighbours += rows.size * kk
                if kk == 1:
                    cd = cd[:, None]
                    ci = ci[:, None]
                self._update(rows, self.sample_owner[ci], P, Np, cos_min, Q, tri, dist)
                seen[rows] = cd[:, -1]
                if not full:
                    ok = dist[rows] <= cd[:, -1] - self.r_bound
                    found = np.isfinite(dist[rows])
                    still.append(rows[~ok & ~found])
                    doubt.append(rows[~ok & found])
            if full:
                break
            pending = np.concatenate(still) if still else pending[:0]
            if kk >= cap:
                break                            # given up: no valid point within max_k
            kk = min(cap, kk * 4)
        doubt = np.concatenate(doubt) if doubt else pending[:0]
        # exact completion: every sample within dist + r_bound whose own triangle could
        # still be closer (|p - sample| - rho_sample < dist). Work queue of (points, k): a
        # point whose k nearest samples all lie inside its radius goes back with a larger
        # k, estimated from the sample density seen so far (samples within r grow like r^2
        # on a surface), so k overshoots little; blocks hold at most _BLOCK (point, sample)
        # entries, so memory is bounded whatever the number of points.
        doubt = doubt[np.argsort(dist[doubt], kind="stable")]
        queue = [(doubt, min(4 * k, ns))]
        while queue:
            rows_all, kk = queue.pop()
            step = max(1, self._BLOCK // kk)
            more, k_next = [], kk
            for b0 in range(0, rows_all.size, step):
                rows = rows_all[b0:b0 + step]
                lim = dist[rows] + self.r_bound
                cds, cis = [], []
                for s0 in range(0, rows.size, 512):   # chunks of similar radius: tight bound
                    sl = slice(s0, s0 + 512)
                    a_, b_ = self.tree.query(P[rows[sl]], k=kk, workers=_WORKERS,
                                             distance_upper_bound=float(lim[sl].max()))
                    self.n_tree_queries += 1
                    self.n_neighbours += a_.shape[0] * kk
                    cds.append(a_.reshape(-1, kk))
                    cis.append(b_.reshape(-1, kk))
                cd = np.concatenate(cds) if len(cds) > 1 else cds[0]
                ci = np.concatenate(cis) if len(cis) > 1 else cis[0]
                del cds, cis
                found = cd < lim[:, None]
                cic = np.where(found, ci, 0)
                keep = (found & (cd >= seen[rows][:, None])
                        & (cd - self.sample_rho[cic] < dist[rows][:, None]))
                rr, cc = np.nonzero(keep)
                if rr.size:
                    self._update_pairs(rows, rr, self.sample_owner[cic[rr, cc]], P, Np,
                                       cos_min, Q, tri, dist)
                if kk < ns:
                    out = found[:, -1]               # more samples inside the radius
                    if out.any():
                        r_k = cd[out, -1]
                        lim_o = lim[out]
                        grow = np.max((lim_o / np.maximum(r_k, 1e-300)) ** 2)
                        k_next = max(k_next, int(min(ns, 16 * kk, max(2 * kk, 1.25 * kk * grow))))
                        more.append(rows[out])
                        seen[rows[out]] = r_k
                del cd, ci, found, cic, keep
            if more:
                queue.append((np.concatenate(more), min(ns, k_next)))
        return Q, tri, dist

    def _update_pairs(self, rows, rr, t_, P, Np, cos_min, Q, tri, dist):
        """Evaluate candidate pairs (rows[rr], t_) (possibly repeated, rr sorted); keep
        improvements (smaller distance, or the same distance and a smaller triangle id)."""
        rws = rows[rr]
        # a triangle whose plane is already as far as the best distance cannot be closer
        near = (np.abs(np.einsum("ij,ij->i", self.normals[t_], P[rws] - self.A[t_]))
                <= dist[rws])
        rr, t_, rws = rr[near], t_[near], rws[near]
        if rr.size == 0:
            return
        Qc = closest_points_on_triangles(P[rws], self.A[t_], self.B[t_], self.C[t_])
        d = np.sqrt(((P[rws] - Qc) ** 2).sum(1))
        if Np is not None:
            d[np.einsum("ij,ij->i", self.normals[t_], Np[rws]) <= cos_min] = np.inf
        o = np.lexsort((t_, d, rr))
        first = o[np.r_[True, rr[o][1:] != rr[o][:-1]]]
        df, tf = d[first], t_[first]
        cur = dist[rws[first]]
        better = (df < cur) | ((df == cur) & np.isfinite(df) & (tf < tri[rws[first]]))
        sel = first[better]
        dist[rws[sel]] = d[sel]
        tri[rws[sel]] = t_[sel]
        Q[rws[sel]] = Qc[sel]

    def _update(self, rows, tris, P, Np, cos_min, Q, tri, dist):
        """Evaluate candidate triangles tris (r, c) for points P[rows]; keep improvements."""
        d, q = self._eval(P[rows], tris, None if Np is None else Np[rows], cos_min)
        r = np.arange(rows.size)
        dmin = d.min(axis=1)
        # ties (a point nearest to a shared edge or vertex): the smallest triangle id wins,
        # so the answer does not depend on the order in which candidates were seen
        tie = np.where(d == dmin[:, None], tris, np.iinfo(np.int64).max)
        tmin = tie.min(axis=1)
        j = np.argmax(tie == tmin[:, None], axis=1)
        dj = d[r, j]
        cur = dist[rows]
        better = (dj < cur) | ((dj == cur) & np.isfinite(dj) & (tris[r, j] < tri[rows]))
        b_rows = rows[better]
        dist[b_rows] = dj[better]
        tri[b_rows] = tris[r, j][better]
        Q[b_rows] = q[r, j][better]


def closest_points(points, V, F, normals=None, max_angle_deg=90.0):
    """Closest points on the surface (V, F) to ``points`` (p, 3), optionally normal-tested.

    One-shot convenience wrapper around ``SurfaceIndex(V, F).query(...)``; returns
    (Q (p, 3), tri (p,) int64 with -1 for none, dist (p,) with inf for none).
    """
    V, F = as_mesh(V, F, "surface")
    return SurfaceIndex(V, F).query(points, normals=normals, max_angle_deg=max_angle_deg)
