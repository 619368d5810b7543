"""Geometry helpers for the correspondence fitting: mesh checks, normals, closest points.

Conventions: vertices ``V`` are ``(n, 3)`` float64, triangles ``F`` are ``(m, 3)`` int64.
Lengths are in the mesh's own units. Everything is vectorised over points/triangles.
The closest-point index ``SurfaceIndex`` lives in closest.py (re-exported here).
"""

import numpy as np

from .errors import CorrespondenceError

__all__ = [
    "as_mesh",
    "bbox_diagonal",
    "triangle_normals",
    "vertex_normals",
    "closest_points_on_triangles",
    "SurfaceIndex",
    "closest_points",
]

# A triangle whose doubled area |(v2-v1)x(v3-v1)| is below this fraction of its longest
# squared edge (or of the squared bounding-box diagonal) counts as degenerate.
_DEGENERATE_SHAPE = 1e-10
_DEGENERATE_SIZE = 1e-18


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


def bbox_diagonal(V):
    """Length of the axis-aligned bounding-box diagonal of points V (k, 3); 0 for one point."""
    V = np.asarray(V, dtype=np.float64)
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def _cross_areas(V, F):
    """Unnormalised triangle normals c = (v2-v1)x(v3-v1), (m, 3), and the edge vectors."""
    a = V[F[:, 0]]
    e1 = V[F[:, 1]] - a
    e2 = V[F[:, 2]] - a
    return np.cross(e1, e2), e1, e2


def degenerate_triangles(V, F, scale=None):
    """Boolean (m,) mask of zero-area or sliver triangles (see module constants).

    scale: reference length (default the bounding-box diagonal of V).
    """
    c, e1, e2 = _cross_areas(V, F)
    cn = np.linalg.norm(c, axis=1)
    e3 = e2 - e1
    longest = np.maximum(np.maximum((e1 * e1).sum(1), (e2 * e2).sum(1)), (e3 * e3).sum(1))
    if scale is None:
        scale = bbox_diagonal(V)
    return (cn <= _DEGENERATE_SHAPE * longest) | (cn <= _DEGENERATE_SIZE * scale * scale)


def triangle_normals(V, F):
    """Unit triangle normals (m, 3); zero rows for zero-area triangles."""
    c, _, _ = _cross_areas(V, F)
    n = np.linalg.norm(c, axis=1, keepdims=True)
    out = np.zeros_like(c)
    ok = n[:, 0] > 0
    out[ok] = c[ok] / n[ok]
    return out


def vertex_normals(V, F):
    """Area-weighted unit vertex normals (n, 3); zero rows for vertices with no area around."""
    c, _, _ = _cross_areas(V, F)
    n = V.shape[0]
    acc = np.zeros((n, 3))
    idx = F.ravel()
    for d in range(3):
        w = np.repeat(c[:, d], 3)
        acc[:, d] = np.bincount(idx, weights=w, minlength=n)
    ln = np.linalg.norm(acc, axis=1, keepdims=True)
    ok = ln[:, 0] > 0
    acc[ok] /= ln[ok]
    acc[~ok] = 0.0
    return acc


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


def closest_points(points, V, F, normals=None, max_angle_deg=90.0):
    """Closest points on the surface (V, F) to ``points`` (p, 3), optionally normal-tested.

    One-shot convenience wrapper around ``SurfaceIndex(V, F).query(...)``; returns
    (Q (p, 3), tri (p,) int64 with -1 for none, dist (p,) with inf for none).
    """
    V, F = as_mesh(V, F, "surface")
    return SurfaceIndex(V, F).query(points, normals=normals, max_angle_deg=max_angle_deg)


from .closest import SurfaceIndex  # noqa: E402  (its own module, issue 12; re-exported here)
