"""Vectorised quad-mesh subdivision: Catmull-Clark, limit positions, chord refinement, triangulation.

All functions work on closed, manifold quad meshes given as

* ``X``: ``(n, d)`` float64 per-vertex attributes (columns 0..2 are usually positions; extra
  columns such as skin weights are subdivided with exactly the same stencils, so convex
  combinations stay convex and rows that sum to 1 keep summing to 1);
* ``quads``: ``(q, 4)`` int64 vertex indices, counter-clockwise seen from outside.

Every operation keeps the input vertices as the first output vertices (same indices), so a
vertex index of the control cage names the same surface point at every resolution.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .errors import ProceduralError

__all__ = [
    "quad_edges",
    "catmull_clark_step",
    "catmull_clark",
    "limit_positions",
    "chord_refine",
    "triangulate_quads",
]


def quad_edges(quads: np.ndarray, n_vertices: int):
    """Unique edges of a quad mesh.

    Returns ``(edges, face_edges, edge_faces)``:
    ``edges`` ``(E, 2)`` int64 with ``edges[:, 0] < edges[:, 1]``, sorted lexicographically;
    ``face_edges`` ``(q, 4)``: edge id of corner ``k``'s edge ``(quad[k], quad[k+1])``;
    ``edge_faces`` ``(E, 2)``: the two quads sharing each edge.
    Raises ProceduralError when the mesh is not closed and manifold.
    """
    quads = np.asarray(quads, dtype=np.int64)
    a = quads.ravel()
    b = np.roll(quads, -1, axis=1).ravel()
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    key = lo * np.int64(n_vertices) + hi
    ukey, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    edges = np.stack([ukey // n_vertices, ukey % n_vertices], axis=1)
    counts = np.bincount(inv, minlength=len(ukey))
    if np.any(counts != 2):
        raise ProceduralError("quad mesh is not closed and manifold (an edge is not shared by exactly two faces)")
    order = np.argsort(inv, kind="stable")
    edge_faces = (order // 4).reshape(-1, 2)
    return edges, inv.reshape(-1, 4), edge_faces


def _incidence(rows: np.ndarray, cols: np.ndarray, shape, vals=None) -> sp.csr_matrix:
    if vals is None:
        vals = np.ones(len(rows))
    return sp.csr_matrix((vals, (rows, cols)), shape=shape)


def catmull_clark_step(X: np.ndarray, quads: np.ndarray):
    """One Catmull-Clark step on a closed quad mesh.

    Returns ``(X2, quads2)``: vertices ordered [moved input vertices (n), edge points (E),
    face points (q)]; ``quads2`` ``(4q, 4)``, children of input quad ``f`` at rows ``4f..4f+3``
    (child ``k`` touches corner ``k``).
    """
    X = np.asarray(X, dtype=np.float64)
    quads = np.asarray(quads, dtype=np.int64)
    n, q = len(X), len(quads)
    edges, fe, ef = quad_edges(quads, n)
    E = len(edges)
    fp = X[quads].mean(axis=1)
    ep = 0.25 * (X[edges[:, 0]] + X[edges[:, 1]] + fp[ef[:, 0]] + fp[ef[:, 1]])
    val = np.bincount(quads.ravel(), minlength=n).astype(np.float64)
    if np.any(val < 3):
        raise ProceduralError("quad mesh has a vertex of valence < 3")
    vf = _incidence(quads.ravel(), np.repeat(np.arange(q), 4), (n, q))
    ve = _incidence(edges.ravel(), np.repeat(np.arange(E), 2), (n, E))
    Q = (vf @ fp) / val[:, None]
    R = (ve @ (0.5 * (X[edges[:, 0]] + X[edges[:, 1]]))) / val[:, None]
    vp = (Q + 2.0 * R + (val - 3.0)[:, None] * X) / val[:, None]
    X2 = np.concatenate([vp, ep, fp], axis=0)
    c = (n + E + np.arange(q))[:, None]
    e = n + fe
    kids = np.stack(
        [np.stack([quads[:, k], e[:, k], c[:, 0], e[:, (k - 1) % 4]], axis=1) for k in range(4)], axis=1
    )
    return X2, kids.reshape(-1, 4)


def catmull_clark(X: np.ndarray, quads: np.ndarray, levels: int):
    """``levels`` Catmull-Clark steps. Returns ``(X, quads)`` (control mesh, not limit positions)."""
    if levels < 0:
        raise ProceduralError("subdivision levels must be >= 0")
    for _ in range(int(levels)):
        X, quads = catmull_clark_step(X, quads)
    return np.asarray(X, dtype=np.float64), np.asarray(quads, dtype=np.int64)


def limit_positions(X: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """Push Catmull-Clark control vertices to their limit-surface positions, ``(n, d)``.

    Mask for valence ``v``: ``(v^2 P + 4 sum(edge neighbours) + sum(diagonal neighbours)) / (v (v + 5))``.
    """
    X = np.asarray(X, dtype=np.float64)
    quads = np.asarray(quads, dtype=np.int64)
    n = len(X)
    edges, _, _ = quad_edges(quads, n)
    val = np.bincount(quads.ravel(), minlength=n).astype(np.float64)
    A = _incidence(np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]]), (n, n))
    D = _incidence(quads.ravel(), np.roll(quads, -2, axis=1).ravel(), (n, n))
    num = (val * val)[:, None] * X + 4.0 * (A @ X) + D @ X
    return num / (val * (val + 5.0))[:, None]


def chord_refine(X: np.ndarray, quads: np.ndarray, target_quads: int, rng: np.random.Generator):
    """Refine a closed quad mesh to about ``target_quads`` quads by splitting whole chords.

    A chord is a maximal strip of quads joined through opposite edges; every edge of a chord
    is cut into the same number ``k`` of pieces (``k`` = s or s+1, s = floor(sqrt(target/q))),
    so the result is conforming. New points are bilinear in the input quads (the surface is
    the input's flat-quad surface). Chords cut s+1 times are picked in a seeded random order
    while that brings the count closer to the target.

    Returns ``(X2, quads2, parity)``: input vertices first, then edge points, then interior
    points; ``parity`` ``(q2,)`` int8 = (i + j) mod 2 of the sub-quad in its parent's grid
    (used for alternating triangulation).
    """
    X = np.asarray(X, dtype=np.float64)
    quads = np.asarray(quads, dtype=np.int64)
    n, q = len(X), len(quads)
    edges, fe, _ = quad_edges(quads, n)
    E = len(edges)
    g = sp.coo_matrix(
        (np.ones(2 * q), (np.concatenate([fe[:, 0], fe[:, 1]]), np.concatenate([fe[:, 2], fe[:, 3]]))), shape=(E, E)
    )
    nc, label = connected_components(g, directed=False)
    ca = label[fe[:, 0]]  # chord cutting edges 0 and 2 (direction v0 -> v1)
    cb = label[fe[:, 1]]  # chord cutting edges 1 and 3 (direction v1 -> v2)
    s = max(1, int(np.floor(np.sqrt(max(target_quads, 1) / q))))
    k = np.full(nc, s, dtype=np.int64)
    total = s * s * q
    fa_order = np.argsort(ca, kind="stable")
    fa_start = np.searchsorted(ca[fa_order], np.arange(nc + 1))
    fb_order = np.argsort(cb, kind="stable")
    fb_start = np.searchsorted(cb[fb_order], np.arange(nc + 1))
    for c in rng.permutation(nc):
        if total >= target_quads:
            break
        fa = fa_order[fa_start[c] : fa_start[c + 1]]
        fb = fb_order[fb_start[c] : fb_start[c + 1]]
        delta = int(k[cb[fa]].sum() + k[ca[fb]].sum() + np.count_nonzero(cb[fa] == c))
        if abs(total + delta - target_quads) < abs(total - target_quads):
            k[c] += 1
            total += delta
    ke = k[label]  # pieces per edge
    n_int = ke - 1
    e_off = np.concatenate([[0], np.cumsum(n_int)])
    n_e = int(e_off[-1])
    eid = np.repeat(np.arange(E), n_int)
    t = (np.arange(n_e) - e_off[eid] + 1) / ke[eid]
    Xe = X[edges[eid, 0]] * (1.0 - t)[:, None] + X[edges[eid, 1]] * t[:, None]

    def edge_point(e, start, p, kk):
        # index of the point p pieces from vertex `start` along edge e (0 < p < kk)
        forward = edges[e, 0] == start
        return n + e_off[e] + np.where(forward, p, kk - p) - 1

    a_f = k[ca]
    b_f = k[cb]
    out_X = [X, Xe]
    out_q = []
    out_par = []
    base = n + n_e
    pair = a_f * 1000003 + b_f
    for key in np.unique(pair):
        G = np.nonzero(pair == key)[0]
        a = int(a_f[G[0]])
        b = int(b_f[G[0]])
        m = len(G)
        v = quads[G]
        idx = np.empty((m, a + 1, b + 1), dtype=np.int64)
        idx[:, 0, 0] = v[:, 0]
        idx[:, a, 0] = v[:, 1]
        idx[:, a, b] = v[:, 2]
        idx[:, 0, b] = v[:, 3]
        if a > 1:
            i = np.arange(1, a)[None, :]
            idx[:, 1:a, 0] = edge_point(fe[G, 0][:, None], v[:, 0][:, None], i, a)
            idx[:, 1:a, b] = edge_point(fe[G, 2][:, None], v[:, 2][:, None], a - i, a)
        if b > 1:
            j = np.arange(1, b)[None, :]
            idx[:, a, 1:b] = edge_point(fe[G, 1][:, None], v[:, 1][:, None], j, b)
            idx[:, 0, 1:b] = edge_point(fe[G, 3][:, None], v[:, 3][:, None], b - j, b)
        if a > 1 and b > 1:
            cnt = m * (a - 1) * (b - 1)
            idx[:, 1:a, 1:b] = (base + np.arange(cnt)).reshape(m, a - 1, b - 1)
            base += cnt
            u = (np.arange(1, a) / a)[None, :, None, None]
            w = (np.arange(1, b) / b)[None, None, :, None]
            P = X[v]  # (m,4,d)
            Xi = (
                (1 - u) * (1 - w) * P[:, None, None, 0]
                + u * (1 - w) * P[:, None, None, 1]
                + u * w * P[:, None, None, 2]
                + (1 - u) * w * P[:, None, None, 3]
            )
            out_X.append(Xi.reshape(cnt, -1))
        sub = np.stack([idx[:, :-1, :-1], idx[:, 1:, :-1], idx[:, 1:, 1:], idx[:, :-1, 1:]], axis=-1)
        out_q.append(sub.reshape(-1, 4))
        par = (np.arange(a)[:, None] + np.arange(b)[None, :]) % 2
        out_par.append(np.broadcast_to(par, (m, a, b)).reshape(-1))
    return (
        np.concatenate(out_X, axis=0),
        np.concatenate(out_q, axis=0),
        np.concatenate(out_par).astype(np.int8),
    )


def triangulate_quads(quads: np.ndarray, mode: str = "alternate", X: np.ndarray | None = None,
                      parity: np.ndarray | None = None, rng: np.random.Generator | None = None):
    """Split each quad into two triangles.

    ``mode``: ``"fixed"`` (diagonal 0-2 everywhere), ``"alternate"`` (diagonal flips with
    ``parity`` xor quad index parity), ``"random"`` (seeded by ``rng``), ``"shortest"`` (the
    shorter diagonal, needs ``X``). Returns ``(triangles (2q, 3) int64, tri_to_quad (2q,) int64)``;
    triangles of quad ``f`` are rows ``2f`` and ``2f+1``.
    """
    quads = np.asarray(quads, dtype=np.int64)
    q = len(quads)
    if mode == "fixed":
        diag = np.zeros(q, dtype=bool)
    elif mode == "alternate":
        p = np.zeros(q, dtype=np.int64) if parity is None else np.asarray(parity, dtype=np.int64)
        diag = ((p + np.arange(q) // 4) % 2).astype(bool)
    elif mode == "random":
        if rng is None:
            rng = np.random.default_rng(0)
        diag = rng.integers(0, 2, size=q).astype(bool)
    elif mode == "shortest":
        if X is None:
            raise ProceduralError("triangulation 'shortest' needs vertex positions")
        P = np.asarray(X)[:, :3][quads]
        d02 = np.einsum("ij,ij->i", P[:, 2] - P[:, 0], P[:, 2] - P[:, 0])
        d13 = np.einsum("ij,ij->i", P[:, 3] - P[:, 1], P[:, 3] - P[:, 1])
        diag = d13 < d02
    else:
        raise ProceduralError(f"unknown triangulation {mode!r} (use fixed, alternate, random or shortest)")
    t0 = np.where(diag[:, None], quads[:, [0, 1, 3]], quads[:, [0, 1, 2]])
    t1 = np.where(diag[:, None], quads[:, [1, 2, 3]], quads[:, [0, 2, 3]])
    tris = np.stack([t0, t1], axis=1).reshape(-1, 3)
    return tris, np.repeat(np.arange(q, dtype=np.int64), 2)
