"""Primitive test meshes ``(V (n,3) float64, F (m,3) int64)`` and bending / twisting animations.

All closed primitives are manifold, genus 0, with outward (counter-clockwise) triangles.
"""

from __future__ import annotations

import numpy as np

from .errors import ProceduralError
from .subdivision import catmull_clark, limit_positions, triangulate_quads

__all__ = ["icosphere", "uv_sphere", "grid", "cylinder", "cube", "subdivided_cube", "bend_frames",
           "twist_frames", "remesh_sphere"]


def _check_int(name, v, lo):
    try:
        v = int(v)
    except (TypeError, ValueError):
        raise ProceduralError(f"{name} must be an integer") from None
    if v < lo:
        raise ProceduralError(f"{name} must be >= {lo}")
    return v


def icosphere(subdivisions: int = 2, radius: float = 1.0):
    """Icosphere: 10*4^s + 2 vertices, 20*4^s triangles, on the sphere of ``radius``."""
    s = _check_int("subdivisions", subdivisions, 0)
    t = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(s):
        n = len(V)
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        key = np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1])
        ukey, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(3, -1)
        mid = V[ukey // n] + V[ukey % n]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        V = np.concatenate([V, mid])
        a, b, c = F.T
        ab, bc, ca = n + inv[0], n + inv[1], n + inv[2]
        F = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1), np.stack([c, ca, bc], 1),
                            np.stack([ab, bc, ca], 1)])
    return V * float(radius), F


def uv_sphere(n_segments: int = 32, n_rings: int = 16, radius: float = 1.0):
    """UV sphere (poles on +-Z): ``n_segments*(n_rings-1)+2`` vertices, ``2*n_segments*(n_rings-1)`` triangles."""
    ns = _check_int("n_segments", n_segments, 3)
    nr = _check_int("n_rings", n_rings, 2)
    th = np.pi * np.arange(1, nr) / nr
    ph = 2 * np.pi * np.arange(ns) / ns
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    V = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]]) * float(radius)
    idx = 1 + np.arange((nr - 1) * ns).reshape(nr - 1, ns)
    nxt = np.roll(idx, -1, axis=1)
    top = np.stack([np.zeros(ns, np.int64), idx[0], nxt[0]], 1)
    bot = np.stack([np.full(ns, len(V) - 1), nxt[-1], idx[-1]], 1)
    q = np.stack([idx[:-1], idx[1:], nxt[1:], nxt[:-1]], -1).reshape(-1, 4)
    mid, _ = triangulate_quads(q, "fixed")
    return V, np.concatenate([top, mid, bot]).astype(np.int64)


def grid(nx: int = 10, ny: int = 10, size_x: float = 1.0, size_y: float = 1.0):
    """Open planar grid in z=0 centred at the origin: (nx+1)(ny+1) vertices, 2*nx*ny triangles, normal +Z."""
    nx = _check_int("nx", nx, 1)
    ny = _check_int("ny", ny, 1)
    x = (np.arange(nx + 1) / nx - 0.5) * size_x
    y = (np.arange(ny + 1) / ny - 0.5) * size_y
    X, Y = np.meshgrid(x, y, indexing="ij")
    V = np.stack([X, Y, np.zeros_like(X)], -1).reshape(-1, 3)
    idx = np.arange(len(V)).reshape(nx + 1, ny + 1)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    F, _ = triangulate_quads(q, "fixed")
    return V, F


def cylinder(n_around: int = 16, n_along: int = 20, radius: float = 0.1, length: float = 1.0, caps: bool = True):
    """Cylinder along +Z from z=0 to z=length. With caps (a centre vertex each end) it is closed:
    ``n_around*(n_along+1)+2`` vertices; open: ``n_around*(n_along+1)`` vertices."""
    na = _check_int("n_around", n_around, 3)
    nl = _check_int("n_along", n_along, 1)
    ph = 2 * np.pi * np.arange(na) / na
    z = length * np.arange(nl + 1) / nl
    Z, P = np.meshgrid(z, ph, indexing="ij")
    V = np.stack([radius * np.cos(P), radius * np.sin(P), Z], -1).reshape(-1, 3)
    idx = np.arange(len(V)).reshape(nl + 1, na)
    nxt = np.roll(idx, -1, axis=1)
    q = np.stack([idx[:-1], nxt[:-1], nxt[1:], idx[1:]], -1).reshape(-1, 4)
    F, _ = triangulate_quads(q, "alternate", parity=(np.arange(nl)[:, None] + np.arange(na)[None, :]).ravel() % 2)
    if caps:
        b, t = len(V), len(V) + 1
        V = np.concatenate([V, [[0, 0, 0.0], [0, 0, float(length)]]])
        fb = np.stack([np.full(na, b), nxt[0], idx[0]], 1)
        ft = np.stack([np.full(na, t), idx[-1], nxt[-1]], 1)
        F = np.concatenate([F, fb, ft])
    return V, F.astype(np.int64)


def cube(size: float = 1.0):
    """Axis-aligned cube as a quad mesh ``(V (8,3), quads (6,4))`` centred at the origin."""
    V = (np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64) - 0.5) * size
    Q = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]], dtype=np.int64)
    return V, Q


def subdivided_cube(levels: int = 3, size: float = 1.0, triangulation: str = "alternate", seed: int = 0,
                    limit: bool = True):
    """A Catmull-Clark-smoothed cube (a rounded blob), triangulated: ``6*4^L + 2`` vertices.

    The 8 cube corners keep indices 0..7 at every level (and with ``limit`` sit on the limit
    surface), so two levels give the same surface at two resolutions with known corresponding
    vertices."""
    L = _check_int("levels", levels, 0)
    V, Q = cube(size)
    V, Q = catmull_clark(V, Q, L)
    if limit:
        V = limit_positions(V, Q)
    F, _ = triangulate_quads(Q, triangulation, X=V, rng=np.random.default_rng(seed))
    return V, F


def remesh_sphere(kind: str = "ico", resolution: int = 3, radius: float = 1.0):
    """A sphere at a chosen resolution: ``kind`` "ico" (icosphere subdivisions) or "uv"
    (``n_segments = 4*resolution``, ``n_rings = 2*resolution``)."""
    if kind == "ico":
        return icosphere(resolution, radius)
    if kind == "uv":
        return uv_sphere(4 * resolution, 2 * resolution, radius)
    raise ProceduralError("remesh_sphere kind must be 'ico' or 'uv'")


def _axis_index(axis):
    if isinstance(axis, str):
        if axis not in ("x", "y", "z"):
            raise ProceduralError("axis must be 'x', 'y', 'z' or 0, 1, 2")
        return "xyz".index(axis)
    axis = int(axis)
    if axis not in (0, 1, 2):
        raise ProceduralError("axis must be 'x', 'y', 'z' or 0, 1, 2")
    return axis


def bend_frames(V: np.ndarray, n_frames: int = 24, axis="z", bend_axis="x", max_angle: float = np.pi / 2,
                start=None, length=None) -> np.ndarray:
    """Bend a bar lying along ``axis`` into a circular arc in the (``axis``, ``bend_axis``) plane.

    Frame ``f`` bends by ``max_angle * f / (n_frames - 1)`` radians over the bar's extent
    (``start`` .. ``start + length`` along ``axis``, default the vertices' extent); frame 0 is
    the rest shape. The part beyond the bar's end continues rigidly. Returns ``(k, n, 3)``.
    """
    V = np.asarray(V, dtype=np.float64)
    k = _check_int("n_frames", n_frames, 1)
    a = _axis_index(axis)
    b = _axis_index(bend_axis)
    if a == b:
        raise ProceduralError("bend_axis must differ from axis")
    s0 = V[:, a].min() if start is None else float(start)
    Lb = (V[:, a].max() - s0) if length is None else float(length)
    if not Lb > 0:
        raise ProceduralError("bar length must be positive")
    out = np.repeat(V[None], k, axis=0)
    s = np.clip(V[:, a] - s0, 0, Lb)
    extra = V[:, a] - s0 - s
    for f in range(k):
        ang = max_angle * (f / (k - 1) if k > 1 else 1.0)
        if abs(ang) < 1e-12:
            continue
        R = Lb / ang
        th = s / Lb * ang
        r = R - V[:, b]
        out[f, :, a] = s0 + r * np.sin(th) + extra * np.cos(th)
        out[f, :, b] = R - r * np.cos(th) + extra * np.sin(th)
    return out


def twist_frames(V: np.ndarray, n_frames: int = 24, axis="z", max_angle: float = np.pi / 2) -> np.ndarray:
    """Twist about ``axis`` (through the origin): a vertex at fraction ``t`` of the extent turns by
    ``t * max_angle * f/(n_frames-1)``. Returns ``(k, n, 3)``."""
    V = np.asarray(V, dtype=np.float64)
    k = _check_int("n_frames", n_frames, 1)
    a = _axis_index(axis)
    u, w = [i for i in range(3) if i != a]
    lo, hi = V[:, a].min(), V[:, a].max()
    t = (V[:, a] - lo) / max(hi - lo, 1e-300)
    out = np.repeat(V[None], k, axis=0)
    for f in range(k):
        ang = t * max_angle * (f / (k - 1) if k > 1 else 1.0)
        c, s = np.cos(ang), np.sin(ang)
        out[f, :, u] = c * V[:, u] - s * V[:, w]
        out[f, :, w] = s * V[:, u] + c * V[:, w]
    return out
