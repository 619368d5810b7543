"""Exact closest points on a triangle surface, with an optional normal test (no bpy).

``SurfaceIndex(V, F)`` is built once per surface and answers, for every query point, the
closest point on the surface among the triangles whose unit normal n_t satisfies
``dot(n_t, n_p) > cos(angle)`` for the point's normal n_p (or among all triangles without
normals); ties (a point nearest to a shared edge or vertex) go to the smallest triangle id, so
the answer never depends on the search order, hints or block sizes.

Why this layout (issue 12): scanned-like meshes mix slivers, big triangles and regions of very
different density. A search whose radius is one global bound (the largest triangle, or the
largest sample of subdivided triangles) visits many small triangles in the dense regions. Here
every triangle t has a bounding ball (centre c_t, radius R_t: the smallest ball holding its
three corners), so ``dist(p, t) >= |p - c_t| - R_t``; the triangles are grouped into size
classes (R within a factor of 4 of each other, tiny classes merged upwards), one cKDTree of
ball centres per class. With an upper bound d on a point's distance (the previous pass's
triangle when the caller hints it, else the nearest few centres), a triangle can only be closer
when its centre lies within d + R_class of the point, and each class is searched with its own
radius: small triangles with a small one, the few big ones with a big one. The candidates left
after the ball and plane bounds are evaluated exactly (``closest_points_fast``, bit-identical to
``closest_points_on_triangles``) in bounded blocks. Warm start: each point's candidate
set (with a margin) is kept; a later query whose point stays inside that ball reuses it, with no
tree search (the fit's later passes and its final measurement move the points little). With each
cached pair goes a lower bound of its distance (the exact distance where it was evaluated, else
the ball or plane bound), lowered by how far the point has moved since: a pair whose bound is
beyond the best distance so far is skipped unread, so the settled passes evaluate little more
than the previous answer's neighbours.

Shapes: V (n, 3), F (m, 3); queries P (p, 3), normals (p, 3); answers Q (p, 3), tri (p,)
int64 (-1 = none), dist (p,) (inf = none). Zero-area triangles are never answers.
"""

import numpy as np
from scipy.spatial import cKDTree

from .errors import CorrespondenceError
from ..solver.mesh import triangle_normals_raw

__all__ = ["SurfaceIndex"]

# cKDTree query threads (more threads were slower here: small batches, shared cores)
_WORKERS = 1
_INFLATE = 1 + 1e-9          # relative safety margin on every distance bound


def _bounding_balls(A, B, C):
    """Smallest enclosing balls of triangles (A, B, C) (k, 3) each: centres (k, 3), radii (k,).

    Obtuse (or right, or degenerate) triangles: the midpoint of the longest edge; acute ones:
    the circumcentre. The radius is the largest distance from the centre to a corner, so the
    ball holds the triangle whatever the rounding of the centre."""
    ab, ac, bc = B - A, C - A, C - B
    lab, lac, lbc = (ab * ab).sum(1), (ac * ac).sum(1), (bc * bc).sum(1)
    centre = 0.5 * (B + C)                          # midpoint of the longest edge
    longest_ab = (lab >= lac) & (lab >= lbc)
    longest_ac = ~longest_ab & (lac >= lbc)
    centre[longest_ab] = 0.5 * (A[longest_ab] + B[longest_ab])
    centre[longest_ac] = 0.5 * (A[longest_ac] + C[longest_ac])
    lmax = np.maximum(np.maximum(lab, lac), lbc)
    acute = (lab + lac + lbc - lmax) > lmax
    if acute.any():
        a_, b_ = ab[acute], ac[acute]
        n = np.cross(a_, b_)
        nn = (n * n).sum(1)
        ok = nn > 0
        num = (np.cross(n, a_) * lac[acute][:, None] + np.cross(b_, n) * lab[acute][:, None])
        cc = A[acute].copy()
        cc[ok] += num[ok] / (2.0 * nn[ok, None])
        sel = np.flatnonzero(acute)[ok]
        centre[sel] = cc[ok]
    R = np.sqrt(np.maximum(np.maximum(((A - centre) ** 2).sum(1), ((B - centre) ** 2).sum(1)),
                           ((C - centre) ** 2).sum(1)))
    return centre, R


def _region_terms(P, A, B, C):
    """The Voronoi-region quantities of the closest point on triangles (A, B, C) to P, (k, 3)
    each: edges ab, ac (k, 3), the dot products d1..d6 (k,) of the edges with P - A, P - B,
    P - C, and the barycentric numerators va, vb, vc (k,) (Ericson's formulation)."""
    ab = B - A
    ac = C - A
    ap = P - A
    bp = P - B
    cp = P - C
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    return ab, ac, (d1, d2, d3, d4, d5, d6), (va, vb, vc)


def closest_points_on_triangles(P, A, B, C):
    """Closest point to each P[i] on triangle (A[i], B[i], C[i]).

    P, A, B, C: (k, 3). Returns Q (k, 3). Exact (Voronoi-region method); degenerate
    triangles give a point on the triangle's edges/vertices, never NaN. The general path of
    :func:`closest_points_fast` (its degenerate rows); one function because the regions are
    tested in one order that the fast path must reproduce bit for bit.
    """
    ab, ac, (d1, d2, d3, d4, d5, d6), (va, vb, vc) = _region_terms(P, A, B, C)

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


def _safe_ratio(num, den):
    """clip(num / den, 0, 1) with 0 where den == 0 (as closest_points_on_triangles)."""
    ok = den != 0
    return np.clip(np.divide(num, np.where(ok, den, 1.0)) * ok, 0.0, 1.0)


def closest_points_fast(P, A, B, C):
    """Closest point to each P[i] on triangle (A[i], B[i], C[i]), (k, 3) each -> Q (k, 3).

    The same Voronoi-region formulas, region order and rounding as
    ``closest_points_on_triangles`` (so the same points, bit for bit), evaluated for
    every row and selected with ``np.where`` instead of masked gathers: about twice as fast on
    the many candidate pairs of a query. Triangles with no interior solution (zero
    denominator outside every boundary region) go to the reference function."""
    ab, ac, (d1, d2, d3, d4, d5, d6), (va, vb, vc) = _region_terms(P, A, B, C)
    den = va + vb + vc
    Q = A + ab * _safe_ratio(vb, den)[:, None] + ac * _safe_ratio(vc, den)[:, None]
    rA = (d1 <= 0) & (d2 <= 0)
    rB = ~rA & (d3 >= 0) & (d4 <= d3)
    rC = ~rA & ~rB & (d6 >= 0) & (d5 <= d6)
    done = rA | rB | rC
    rAB = ~done & (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    done |= rAB
    rAC = ~done & (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    done |= rAC
    e43, e56 = d4 - d3, d5 - d6
    rBC = ~done & (va <= 0) & (e43 >= 0) & (e56 >= 0)
    done |= rBC
    if rBC.any():
        Q = np.where(rBC[:, None], B + (C - B) * _safe_ratio(e43, e43 + e56)[:, None], Q)
    if rAC.any():
        Q = np.where(rAC[:, None], A + ac * _safe_ratio(d2, d2 - d6)[:, None], Q)
    if rAB.any():
        Q = np.where(rAB[:, None], A + ab * _safe_ratio(d1, d1 - d3)[:, None], Q)
    Q = np.where(rC[:, None], C, Q)
    Q = np.where(rB[:, None], B, Q)
    Q = np.where(rA[:, None], A, Q)
    bad = ~done & ~(den > 0)
    if bad.any():
        Q[bad] = closest_points_on_triangles(P[bad], A[bad], B[bad], C[bad])
    return Q



def _query_start(P, normals, max_angle_deg):
    """The common start of a closest-point query: P (p, 3) and normals (p, 3) or None as float64,
    the cosine bound of the normal test, and the answers before any candidate (Q = P, no
    triangle, infinite distance)."""
    P = np.asarray(P, dtype=np.float64)
    Np = None if normals is None else np.asarray(normals, dtype=np.float64)
    cos_min = 0.0 if max_angle_deg == 90.0 else float(np.cos(np.radians(max_angle_deg)))
    p = P.shape[0]
    return P, Np, cos_min, P.copy(), np.full(p, -1, dtype=np.int64), np.full(p, np.inf)

class SurfaceIndex:
    """Exact closest-point queries on a fixed triangle surface (see the module docstring).

    V: (n, 3), F: (m, 3). Zero-area triangles are ignored.

    Bounded work: with a normal test, a point whose normal is zero or non-finite (a loose
    vertex, or one with no area around) has no valid closest point and costs no tree query;
    a point with no normal-compatible triangle among its ``max_k`` nearest triangle centres
    (default ``MAX_K``) is given up (no closest point) rather than growing k up to every
    triangle. Bounded memory: candidate (point, triangle) pairs are handled in blocks of about
    ``_BLOCK`` entries, whatever the number of points.

    Counters (for tests and benchmarks), cumulative: ``n_tree_queries`` (cKDTree calls) and
    ``n_neighbours`` (sum over queried points of the k asked for by nearest-neighbour queries,
    plus the candidates the radius queries returned). ``n_samples``: indexed triangles.
    """

    MAX_K = 2048
    _BLOCK = 1 << 20          # (point, candidate) entries per block of the exact completion
    _MIN_CLASS = 64           # size classes with fewer triangles join the next larger class
    _CLASS_RATIO = 4.0        # largest / smallest bounding radius within a size class
    _SPREAD = 1.3             # largest / smallest distance (+ the smallest class radius) in a block
    _MARGIN = 0.25            # cached candidate sets reach (1 + _MARGIN) d + the smallest radius
    _CACHE_PAIRS = 1 << 23    # at most this many cached (point, triangle) pairs

    def __init__(self, V, F):
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        self.V = V
        self.F = F
        A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        c = np.cross(B - A, C - A)
        cn = np.linalg.norm(c, axis=1)
        valid = cn > 0
        self.normals = np.zeros_like(c)
        self.normals[valid] = c[valid] / cn[valid, None]
        ids = np.flatnonzero(valid)
        if ids.size == 0:
            raise CorrespondenceError("surface has no triangle with non-zero area")
        self.A = np.ascontiguousarray(A)
        self.B = np.ascontiguousarray(B)
        self.C = np.ascontiguousarray(C)
        centre, R = _bounding_balls(A[ids], B[ids], C[ids])
        R = R * _INFLATE + 1e-300
        # absolute slack of every bound: rounding of points on the surface (distance 0)
        self.slack = 1e-12 * float(np.abs(V[F[ids]]).max()) + 1e-300
        self.ids = ids                                  # (mv,) triangle id of each ball
        self.centre = centre
        self.radius = R
        self.tree = cKDTree(centre)                     # all balls: first candidates
        # size classes: R within a factor of 2; a class smaller than _MIN_CLASS joins the
        # next larger one (its search radius is then that class's, a few extra candidates)
        level = np.floor(np.log(R / R.min()) / np.log(self._CLASS_RATIO)).astype(np.int64)
        order = np.argsort(level, kind="stable")
        lv = level[order]
        cuts = np.flatnonzero(np.r_[True, lv[1:] != lv[:-1]])
        groups = np.split(order, cuts[1:])
        classes, acc = [], []
        for g in groups:
            acc.append(g)
            if sum(a.size for a in acc) >= self._MIN_CLASS:
                classes.append(np.concatenate(acc))
                acc = []
        if acc:
            if classes:
                classes[-1] = np.concatenate([classes[-1]] + acc)
            else:
                classes.append(np.concatenate(acc))
        self.classes = [(cKDTree(centre[k]), k, float(R[k].max())) for k in classes]
        self.n_tree_queries = 0
        self.n_neighbours = 0
        self.n_samples = ids.size
        self._cache = None       # (P, anchors (p, 3), rho (p,), ptr (p + 1,), balls, lb): see query

    # ---------------------------------------------------------------- evaluation
    def _eval(self, P, tris, Np, cos_min):
        """Distances (k, c) and points (k, c, 3) of P (k, 3) to candidate triangles (k, c)."""
        k, cc = tris.shape
        t = tris.ravel()
        Pr = np.repeat(P, cc, axis=0)
        Q = closest_points_fast(Pr, self.A[t], self.B[t], self.C[t])
        d = np.sqrt(((Pr - Q) ** 2).sum(1)).reshape(k, cc)
        if Np is not None:
            dots = np.einsum("ij,ij->i", self.normals[t], np.repeat(Np, cc, axis=0))
            d[(dots <= cos_min).reshape(k, cc)] = np.inf
        return d, Q.reshape(k, cc, 3)

    def _update(self, rows, tris, P, Np, cos_min, Q, tri, dist):
        """Evaluate candidate triangles tris (r, c) for points P[rows]; keep improvements."""
        d, q = self._eval(P[rows], tris, None if Np is None else Np[rows], cos_min)
        r = np.arange(rows.size)
        dmin = d.min(axis=1)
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

    def _update_pairs(self, rws, t_, P, Np, cos_min, Q, tri, dist):
        """Evaluate candidate pairs (point rws, triangle t_) (each pair at most once); keep
        improvements (smaller distance, or the same distance and a smaller triangle id).
        Returns a lower bound (r,) of each pair's distance whatever the normals: the exact
        distance where it was evaluated, else the distance to the triangle's plane."""
        bound = dist[rws] * _INFLATE + self.slack
        nrm = self.normals[t_]
        # a triangle whose plane is already farther than the best distance cannot be closer
        lower = np.abs(np.einsum("ij,ij->i", nrm, P[rws] - self.A[t_]))
        near = lower <= bound
        if Np is not None:
            near &= np.einsum("ij,ij->i", nrm, Np[rws]) > cos_min
        sel = np.flatnonzero(near)
        rws, t_ = rws[sel], t_[sel]
        if rws.size == 0:
            return lower
        Pr = P[rws]
        Qc = closest_points_fast(Pr, self.A[t_], self.B[t_], self.C[t_])
        d = np.sqrt(((Pr - Qc) ** 2).sum(1))
        lower[sel] = np.maximum(lower[sel], d)
        # per point: the smallest distance, then among those the smallest triangle id; it
        # replaces the current answer when closer, or as close with a smaller id
        best = dist.copy()
        np.minimum.at(best, rws, d)
        at_best = d == best[rws]
        bt = np.full(dist.size, np.iinfo(np.int64).max)
        np.minimum.at(bt, rws[at_best], t_[at_best])
        win = (at_best & (t_ == bt[rws])
               & ((best[rws] < dist[rws]) | (t_ < tri[rws])))
        w = rws[win]
        dist[w] = d[win]
        tri[w] = t_[win]
        Q[w] = Qc[win]
        return lower

    # ---------------------------------------------------------------- queries
    def query(self, P, normals=None, max_angle_deg=90.0, k=8, hint=None, max_k=None):
        """Closest valid surface points.

        P: (p, 3) query points; normals: (p, 3) normals for the normal test or None for no
        test; max_angle_deg: the largest accepted angle between a point's normal and a
        triangle's normal (strict; 90 means dot > 0). Returns (Q (p, 3), tri (p,) int64,
        dist (p,)); rows with no valid triangle have tri = -1, dist = inf and Q = P.
        hint: optional (p,) triangle ids (-1 = none), e.g. the previous pass's answer; a valid
        hint only speeds the search up (the result is the same).
        max_k: with normals, the largest number of nearest triangle centres tried for a first
        valid candidate (default ``MAX_K``); points with none within it, and points whose
        normal is zero or non-finite, get no closest point (tri = -1). Without normals every
        point gets one.

        Search: a first valid candidate at distance d (the hint, else the k nearest centres,
        k growing x4 for points with none, up to max_k); then, per size class, every ball whose
        centre is within d + R_class (R_class: the class's largest radius), which contains every
        triangle that could be closer (exact).
        """
        P, Np, cos_min, Q, tri, dist = _query_start(P, normals, max_angle_deg)
        p = P.shape[0]
        self._first_candidates(P, Np, cos_min, Q, tri, dist, k, hint, max_k)
        # exact completion: from the previous query's candidate sets where they still cover
        # the search ball (warm start), else in blocks of points of similar distance
        found = np.flatnonzero(np.isfinite(dist))
        cache = self._cached_rows(P)
        new_anchor = np.full((p, 3), np.nan)
        new_rho = np.full(p, -np.inf)
        hits = np.zeros(0, np.int64)
        if cache is not None:
            P_last, anchor, rho, ptr, balls, lb = cache
            moved = np.sqrt(((P[found] - anchor[found]) ** 2).sum(1))
            hit = dist[found] * _INFLATE + self.slack + moved <= rho[found]
            hits = found[hit]
            found = found[~hit]
            if hits.size:
                step = np.sqrt(((P[hits] - P_last[hits]) ** 2).sum(1))
                self._from_cache(hits, step, ptr, balls, lb, P, Np, cos_min, Q, tri, dist)
                new_anchor[hits] = anchor[hits]
                new_rho[hits] = rho[hits]
        found = found[np.argsort(dist[found], kind="stable")]
        fresh = self._complete(found, P, Np, cos_min, Q, tri, dist)
        self._store_cache(P, cache, hits, fresh, new_anchor, new_rho)
        return Q, tri, dist

    def _first_candidates(self, P, Np, cos_min, Q, tri, dist, k, hint, max_k):
        """A first valid candidate per point (the hint, else the k nearest centres, k growing x4
        for points with none, up to max_k), written into Q, tri, dist (see :meth:`query`)."""
        p = P.shape[0]
        nt = self.n_samples
        pending = np.arange(p)
        cap = nt
        if Np is not None:
            # a zero or non-finite normal has no valid triangle: no query at all
            good = np.all(np.isfinite(Np), axis=1) & np.any(Np != 0, axis=1)
            pending = np.flatnonzero(good)
            cap = min(nt, int(self.MAX_K if max_k is None else max_k))
            cap = max(cap, min(k, nt))
        if hint is not None and pending.size:
            hint = np.asarray(hint, dtype=np.int64).reshape(p)
            has = pending[(hint[pending] >= 0) & (hint[pending] < self.F.shape[0])]
            if has.size:
                self._update(has, hint[has][:, None], P, Np, cos_min, Q, tri, dist)
                pending = pending[~np.isfinite(dist[pending])]
        kk = min(k, cap)
        while pending.size:
            still = []
            step = max(1, 300000 // kk)
            for s0 in range(0, pending.size, step):
                rows = pending[s0:s0 + step]
                _, ci = self.tree.query(P[rows], k=kk, workers=_WORKERS)
                self.n_tree_queries += 1
                self.n_neighbours += rows.size * kk
                ci = ci.reshape(rows.size, kk)
                self._update(rows, self.ids[ci], P, Np, cos_min, Q, tri, dist)
                still.append(rows[~np.isfinite(dist[rows])])
            pending = np.concatenate(still)
            if kk >= cap:
                break                                # given up: no valid point within max_k
            kk = min(cap, kk * 4)

    def _store_cache(self, P, cache, hits, fresh, new_anchor, new_rho):
        """The cache for the next query: the kept candidate sets of the warm-start hits, the
        fresh sets of the others (none when they would exceed _CACHE_PAIRS pairs)."""
        p = P.shape[0]
        rows_f, anchor_f, rho_f, cnt_f, balls_f, lb_f = fresh
        new_anchor[rows_f] = anchor_f
        new_rho[rows_f] = rho_f
        cnt = np.zeros(p, np.int64)
        src = np.zeros(p, np.int64)
        cnt[rows_f] = cnt_f
        fresh_start = np.zeros(p, np.int64)
        fresh_start[rows_f] = np.cumsum(cnt_f) - cnt_f
        if cache is not None and hits.size:
            ptr = cache[3]
            cnt[hits] = ptr[hits + 1] - ptr[hits]
            src[hits] = ptr[hits]
        src[rows_f] = fresh_start[rows_f] + (0 if cache is None else cache[4].size)
        pool = balls_f if cache is None else np.concatenate([cache[4], balls_f])
        lb_pool = lb_f if cache is None else np.concatenate([cache[5], lb_f])
        total = int(cnt.sum())
        if total <= self._CACHE_PAIRS:
            nptr = np.r_[0, np.cumsum(cnt)]
            pos = np.arange(total) - np.repeat(nptr[:-1], cnt) + np.repeat(src, cnt)
            self._cache = (P.copy(), new_anchor, new_rho, nptr, pool[pos], lb_pool[pos])
        else:
            self._cache = None

    def _cached_rows(self, P):
        """The cache (previous points, anchors, rho, ptr, balls, lb) as rows of P (p, 3), or
        None: row i of P is row i of the previous query when both have as many points, else the
        previous query's row at exactly the same position (a subset, e.g. the final
        measurement); rows without one get rho = -inf (never a hit). ``lb`` (aligned with
        ``balls``): a lower bound of the distance from the row's previous point to the ball's
        triangle."""
        if self._cache is None:
            return None
        P_last, anchor, rho, ptr, balls, lb = self._cache
        p = P.shape[0]
        if P_last.shape[0] == p:
            return P_last, anchor, rho, ptr, balls, lb
        if p == 0 or P_last.shape[0] == 0:
            return None
        key = np.dtype((np.void, 24))
        last = np.ascontiguousarray(P_last).view(key).ravel()
        new = np.ascontiguousarray(P).view(key).ravel()
        o = np.argsort(last)
        j = np.minimum(np.searchsorted(last[o], new), last.size - 1)
        src = o[j]
        ok = last[src] == new
        cnt = np.where(ok, ptr[src + 1] - ptr[src], 0)
        nptr = np.r_[0, np.cumsum(cnt)]
        total = int(nptr[-1])
        pos = np.arange(total) - np.repeat(nptr[:-1], cnt) + np.repeat(ptr[src], cnt)
        return (np.where(ok[:, None], P_last[src], np.nan), np.where(ok[:, None], anchor[src], np.nan),
                np.where(ok, rho[src], -np.inf), nptr, balls[pos], lb[pos])

    def _from_cache(self, hits, step, ptr, balls, lb, P, Np, cos_min, Q, tri, dist):
        """Complete points ``hits`` from their cached candidate balls (the previous search's,
        which cover every ball that can still be closer), in blocks of about _BLOCK pairs.

        step (h,): how far each point moved since the previous query. The cached lower bounds
        ``lb`` of those points' pairs are updated in place to hold at the new positions: less the
        step (a distance to a set moves no faster than the point), raised by the ball bound and
        the plane distance or exact distance where those were computed. A pair whose bound
        exceeds the best distance so far is skipped without touching its triangle."""
        cnt = ptr[hits + 1] - ptr[hits]
        csum = np.cumsum(cnt)
        s0 = 0
        while s0 < hits.size:
            base = csum[s0] - cnt[s0]
            e = max(s0 + 1, int(np.searchsorted(csum, base + self._BLOCK, side="right")))
            h, c, st = hits[s0:e], cnt[s0:e], step[s0:e]
            s0 = e
            n = int(c.sum())
            if n == 0:
                continue
            off = np.r_[0, np.cumsum(c)[:-1]]
            pos = np.arange(n) - np.repeat(off, c) + np.repeat(ptr[h], c)
            rws = np.repeat(h, c)
            low = lb[pos] - np.repeat(st, c)
            bound = dist[rws] * _INFLATE + self.slack
            keep = np.flatnonzero(low <= bound)
            pk, rk = pos[keep], rws[keep]
            b = balls[pk]
            diff = P[rk] - self.centre[b]
            ball = np.sqrt(np.einsum("ij,ij->i", diff, diff)) - self.radius[b]
            low[keep] = np.maximum(low[keep], ball)
            now = keep[ball <= bound[keep]]
            if now.size:
                got = self._update_pairs(rws[now], self.ids[balls[pos[now]]], P, Np, cos_min,
                                         Q, tri, dist)
                low[now] = np.maximum(low[now], got)
            lb[pos] = low

    def _block_candidates(self, rows, rho, P, Np, cos_min, Q, tri, dist):
        """One block of :meth:`_complete`: the size classes' balls near points ``rows`` (one
        tree-against-tree search per class), those passing the ball bound evaluated exactly;
        returns (ki, kb, klb, total): the (block row, ball) pairs within the margin rho (for the
        next query's cache; None when there were none) with a lower bound of their distance, and
        the number of neighbour pairs seen."""
        rmax = float(rho[-1])
        pt = cKDTree(P[rows])
        total = 0
        cand_r, cand_t, keep_i, keep_b, keep_lb, now_at = [], [], [], [], [], []
        n_kept = 0
        for tree, members, Rc in self.classes:
            out = pt.sparse_distance_matrix(tree, (rmax + Rc) * _INFLATE + self.slack,
                                            output_type="ndarray")
            self.n_tree_queries += 1
            total += out.size
            if out.size == 0:
                continue
            i = out["i"]
            b = members[out["j"]]
            lower = out["v"] - self.radius[b]
            del out
            # evaluated now: the ball bound |p - c_t| - R_t <= the best distance
            rws = rows[i]
            now = lower <= dist[rws] * _INFLATE + self.slack
            # cached for the next query: within the margin (and those evaluated now)
            near = (lower <= rho[i]) | now
            kept = np.flatnonzero(near)
            keep_i.append(i[kept])
            keep_b.append(b[kept])
            keep_lb.append(lower[kept])
            now_at.append(n_kept + np.flatnonzero(now[kept]))
            n_kept += kept.size
            cand_r.append(rws[now])
            cand_t.append(self.ids[b[now]])
        if not cand_r:
            return None, None, None, total
        klb = np.concatenate(keep_lb)
        at = np.concatenate(now_at)
        got = self._update_pairs(np.concatenate(cand_r), np.concatenate(cand_t), P, Np, cos_min,
                                 Q, tri, dist)
        klb[at] = np.maximum(klb[at], got)
        return np.concatenate(keep_i), np.concatenate(keep_b), klb, total

    def _complete(self, rows_all, P, Np, cos_min, Q, tri, dist):
        """Every triangle that could be closer than the current answers of points rows_all
        (sorted by distance). A block of points of similar distance gets its own small tree;
        each size class's centres within (the block's largest distance + margin + R_class) of
        them come back from one tree-against-tree search (with their distances); those passing
        the ball bound are evaluated exactly, and those within the margin are returned as the
        points' candidate sets for the next query: (rows, anchors (r, 3), radii rho (r,),
        counts (r,), balls (sum of counts,), lower bounds of the pairs' distances (sum of
        counts,)), grouped by row in the order of rows."""
        d_all = dist[rows_all]
        r_min = self.classes[0][2]
        step = max(1, min(4096, self._BLOCK // 256))   # first block: ~256 candidates a point
        s0 = 0
        out_rows, out_cnt, out_balls, out_lb = [], [], [], []
        rho_all = d_all * (1.0 + self._MARGIN) + r_min
        while s0 < rows_all.size:
            # the block: at most `step` points whose distances are within 30 % (+ r_min)
            hi = min(rows_all.size, s0 + step)
            lim = d_all[s0] * self._SPREAD + r_min
            e = s0 + int(np.searchsorted(d_all[s0:hi], lim, side="right"))
            e = max(e, s0 + 1)
            rows = rows_all[s0:e]
            rho = rho_all[s0:e]
            s0 = e
            ki, kb, klb, total = self._block_candidates(rows, rho, P, Np, cos_min, Q, tri, dist)
            self.n_neighbours += total
            if ki is not None:
                o = np.argsort(ki, kind="stable")
                out_balls.append(kb[o])
                out_lb.append(klb[o])
                out_cnt.append(np.bincount(ki, minlength=rows.size))
            else:
                out_cnt.append(np.zeros(rows.size, np.int64))
            out_rows.append(rows)
            # next block: about _BLOCK candidates for all classes together
            step = int(min(65536, max(1, rows.size * self._BLOCK / max(total, 1))))
        if not out_rows:
            z = np.zeros(0, np.int64)
            return z, np.zeros((0, 3)), np.zeros(0), z, z, np.zeros(0)
        rows = np.concatenate(out_rows)
        return (rows, P[rows].copy(), rho_all, np.concatenate(out_cnt).astype(np.int64),
                np.concatenate(out_balls) if out_balls else np.zeros(0, np.int64),
                np.concatenate(out_lb) if out_lb else np.zeros(0))


# ---------------------------------------------------------------------------------------------
# Near-surface closest points (issue 14): a local, approximate query for the coarse-to-fine
# fit's full-resolution passes, where every query point is already close to a dense surface.
# Kept apart from SurfaceIndex (exact, any distance) on purpose.

class NearbySurface:
    """Closest points among the triangles with the ``k`` nearest centroids (issue 14).

    V: (n, 3), F: (m, 3); ``triangles``: optional (t,) ids of the triangles to index (default
    every triangle); zero-area ones are always left out. ``workers``: threads (the blocks of a
    query run on up to that many, at most ``MAX_THREADS``; -1 = every core).

    For a point near a surface whose triangles are not much larger than their neighbours (the
    coarse-to-fine fit's refinement: points within a small fraction of a triangle of a dense
    surface) the closest triangle's centroid is almost always among the few nearest, and a
    missed one is a neighbour at about the same distance; the answer is never closer than the
    exact one (``SurfaceIndex``) and equals it when the closest triangle is among the
    candidates. Work: one k-nearest-neighbour query and k exact point-triangle evaluations per
    point (n log n), in blocks of at most ``BLOCK`` (point, candidate) pairs (bounded memory).
    A point with no normal-compatible candidate tries k x 4, up to ``max_k`` (then none).

    Warm start (``warm=True``): the candidate sets of the previous query (same number of
    points) are kept with the gap between their nearest and farthest centroid; a point that
    moved by less than half that gap keeps its set without a tree search (its new nearest
    centroid is still in it), the others search again.

    Shapes as ``SurfaceIndex.query``: answers Q (p, 3), tri (p,) int64 ids into F (-1 = none),
    dist (p,) (inf = none). Reusable by callers (the pairing): ``ids`` (t',) the indexed
    triangles (``triangles`` less the zero-area ones), ``Fi`` (t', 3) their corners,
    ``centroids`` (t', 3) (``V[Fi].mean(axis=1)``, as ``pairing.pair_triangles``), ``tree``
    (their cKDTree), ``unit_normals`` (t', 3).
    """

    BLOCK = 1 << 17
    MAX_K = 256

    def __init__(self, V, F, triangles=None, workers=-1):
        V = np.asarray(V, dtype=np.float64)
        F = np.asarray(F, dtype=np.int64)
        ids = np.arange(F.shape[0]) if triangles is None else np.asarray(triangles, dtype=np.int64)
        Fi = F[ids]
        c = triangle_normals_raw(V, Fi)
        cn = np.sqrt(np.einsum("ij,ij->i", c, c))
        ok = cn > 0
        if not ok.any():
            raise CorrespondenceError("surface has no triangle with non-zero area")
        if not ok.all():
            ids, Fi, c, cn = ids[ok], Fi[ok], c[ok], cn[ok]
        self.V = V
        self.V32 = V.astype(np.float32)
        self.ids = ids
        self.Fi = Fi
        c /= cn[:, None]
        self.unit_normals = c
        self.centroids = V[Fi].mean(axis=1)            # as pairing.pair_triangles
        self.workers = int(workers)
        # sliding-midpoint tree: faster to build and here to query than the median split
        self.tree = cKDTree(self.centroids, balanced_tree=False)
        self._cache = None          # (P (p, 3), candidates (p, k) int32, slack (p,))

    MAX_THREADS = 8           # blocks in flight at once (each holds ~BLOCK pairs of temporaries)

    def _threads(self):
        import os
        n = (os.cpu_count() or 1) if self.workers < 0 else self.workers
        return max(1, min(self.MAX_THREADS, n))

    def query(self, P, normals=None, max_angle_deg=90.0, k=8, max_k=None, warm=False):
        """Closest points of P (p, 3) among each point's candidates (class docstring), with the
        normal test of ``SurfaceIndex.query`` when ``normals`` (p, 3) are given (a zero or
        non-finite normal: no closest point). warm: reuse the previous query's candidate sets
        where they still hold (class docstring). Returns (Q (p, 3), tri (p,), dist (p,))."""
        P, Np, cos_min, Q, tri, dist = _query_start(P, normals, max_angle_deg)
        p = P.shape[0]
        nt = self.ids.size
        cap = min(nt, int(self.MAX_K if max_k is None else max_k))
        kk = max(1, min(k, nt))
        pending = np.arange(p)
        if Np is not None:
            pending = np.flatnonzero(np.all(np.isfinite(Np), axis=1) & np.any(Np != 0, axis=1))
        cand = np.zeros((p, kk), np.int32)
        slack = np.full(p, -np.inf)
        cache = self._cache if warm else None
        reuse = np.zeros(p, bool)
        if cache is not None and cache[0].shape[0] == p and cache[1].shape[1] == kk:
            moved = np.sqrt(((P - cache[0]) ** 2).sum(1))
            reuse = 2.0 * moved < cache[2]
            cand[reuse] = cache[1][reuse]
            slack[reuse] = cache[2][reuse] - 2.0 * moved[reuse]
        first = True
        while pending.size:
            step = max(1, self.BLOCK // kk)
            blocks = [pending[s0:s0 + step] for s0 in range(0, pending.size, step)]
            store = first
            work = (lambda rows: self._block(rows, kk, P, Np, cos_min, Q, tri, dist,
                                             cand if store else None, slack if store else None,
                                             reuse if store else None))
            threads = min(self._threads(), len(blocks))
            if threads > 1:
                from concurrent.futures import ThreadPoolExecutor
                with ThreadPoolExecutor(max_workers=threads) as ex:
                    list(ex.map(work, blocks))
            else:
                for rows in blocks:
                    work(rows)
            first = False
            if Np is None or kk >= cap:
                break
            pending = pending[tri[pending] < 0]
            kk = min(cap, kk * 4)
        self._cache = (P.copy(), cand, slack)
        return Q, tri, dist

    def _block(self, rows, kk, P, Np, cos_min, Q, tri, dist, cand=None, slack=None, reuse=None):
        """One block: the kk nearest centroids of points ``rows`` (or their kept candidate sets,
        where ``reuse``) evaluated exactly; new sets are written into cand / slack."""
        Pr = P[rows]
        old = np.zeros(rows.size, bool) if reuse is None else reuse[rows]
        if old.all():
            ci = cand[rows].astype(np.int64)
        else:
            new = ~old
            dd, cn = self.tree.query(Pr[new], k=kk, workers=1)
            cn = cn.reshape(-1, kk)
            ci = np.empty((rows.size, kk), np.int64)
            ci[new] = cn
            if old.any():
                ci[old] = cand[rows[old]]
            if cand is not None:
                dd = dd.reshape(-1, kk)
                cand[rows[new]] = cn
                slack[rows[new]] = dd[:, -1] - dd[:, 0]
        # candidates ranked in single precision (half the memory traffic), the chosen one
        # evaluated again in double precision (the answer's point and distance)
        t = ci.ravel()
        Fi = self.Fi[t]
        V = self.V32
        Pe = np.repeat(Pr.astype(np.float32), kk, axis=0)
        q = closest_points_fast(Pe, V[Fi[:, 0]], V[Fi[:, 1]], V[Fi[:, 2]])
        del Fi
        diff = Pe - q
        del Pe, q
        d = np.einsum("ij,ij->i", diff, diff).reshape(rows.size, kk)
        del diff
        if Np is not None:
            dots = np.einsum("ikc,ic->ik", self.unit_normals[ci], Np[rows])
            d[dots <= cos_min] = np.inf
        # the nearest candidate; equal distances go to the smallest triangle id
        dmin = d.min(axis=1)
        tie = np.where(d == dmin[:, None], ci, np.iinfo(np.int64).max)
        j = np.argmax(tie == tie.min(axis=1)[:, None], axis=1)
        ok = np.isfinite(dmin)
        sel = rows[ok]
        best = ci[np.arange(rows.size), j][ok]
        Fb = self.Fi[best]
        Vd = self.V
        qb = closest_points_fast(Pr[ok], Vd[Fb[:, 0]], Vd[Fb[:, 1]], Vd[Fb[:, 2]])
        diff = Pr[ok] - qb
        dist[sel] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        tri[sel] = self.ids[best]
        Q[sel] = qb
