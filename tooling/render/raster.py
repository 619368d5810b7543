"""Orthographic z-buffer rasteriser with flat (Lambert) shading, numpy only, no bpy/GPU.

Coordinates: world ``(n, 3)`` vertices are turned by :func:`view_rotation` into view space
(x right, y up, z toward the viewer), scaled into pixels by a :class:`Framing` (shared by all
frames of a row so that motion shows), and every triangle is scan-converted at once: each
triangle's pixel bounding box is expanded into candidate pixels (``np.repeat``), barycentric
coordinates decide coverage, and the nearest candidate per pixel wins (one ``lexsort``).
Images are float ``(h, w, 3)`` in [0, 1]; ``supersample`` renders larger and averages blocks.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["view_rotation", "Framing", "frame_points", "render_mesh", "RenderError"]


class RenderError(ValueError):
    """Bad mesh, view or image size given to the renderer."""


def view_rotation(azimuth: float = -90.0, elevation: float = 12.0) -> np.ndarray:
    """``(3, 3)`` rotation whose rows are screen right, screen up and toward-viewer.

    The camera sits in direction ``(cos e cos a, cos e sin a, sin e)`` (degrees) from the
    object, looking at it, +Z up. Default: from -Y (the creature's right side, +X forward
    shown to the right), slightly above.
    """
    a, e = math.radians(azimuth), math.radians(elevation)
    d = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    right = np.cross(-d, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise RenderError("the view direction must not be vertical")
    right /= np.linalg.norm(right)
    up = np.cross(right, -d)
    return np.stack([right, up, d])


@dataclasses.dataclass
class Framing:
    """Maps view-space x/y to pixels: ``px = (x - center[0]) * scale + width/2`` (y flipped)."""
    center: np.ndarray  # (2,)
    scale: float        # pixels per unit
    width: int
    height: int

    def to_pixels(self, P: np.ndarray) -> np.ndarray:
        """``(n, 3)`` view-space points -> ``(n, 3)`` (px, py, depth) in pixel units."""
        out = np.empty_like(P)
        out[:, 0] = (P[:, 0] - self.center[0]) * self.scale + 0.5 * self.width
        out[:, 1] = 0.5 * self.height - (P[:, 1] - self.center[1]) * self.scale
        out[:, 2] = P[:, 2]
        return out


def frame_points(points, width: int, height: int, rotation=None, margin: float = 0.06) -> Framing:
    """A framing that fits all ``points`` (``(..., 3)`` world, e.g. a whole ``(k, n, 3)``
    sequence) into a ``width`` x ``height`` image with a relative ``margin`` on each side."""
    R = view_rotation() if rotation is None else np.asarray(rotation, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ R.T
    if P.size == 0 or not np.all(np.isfinite(P)):
        raise RenderError("cannot frame an empty or non-finite point set")
    lo, hi = P[:, :2].min(0), P[:, :2].max(0)
    ext = np.maximum(hi - lo, 1e-12)
    usable = np.array([width, height], dtype=np.float64) * (1.0 - 2.0 * margin)
    scale = float(np.min(usable / ext))
    return Framing(center=0.5 * (lo + hi), scale=scale, width=int(width), height=int(height))


def _check_size(width, height):
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
            and 1 <= width <= 8192 and 1 <= height <= 8192):
        raise RenderError(f"image size must be integers in 1..8192, got {width} x {height}")


def render_mesh(vertices, triangles, width: int = 200, height: int = 160, rotation=None,
                framing: Framing | None = None, color=(0.75, 0.72, 0.68), face_colors=None,
                background=(1.0, 1.0, 1.0), light=(0.35, -0.6, 0.75), ambient: float = 0.28,
                supersample: int = 2) -> np.ndarray:
    """Render a triangle mesh; returns a float image ``(height, width, 3)`` in [0, 1].

    vertices ``(n, 3)`` world units; triangles ``(m, 3)`` int; rotation ``(3, 3)`` from
    :func:`view_rotation` (default side view); framing: pixel mapping (default: fit this
    mesh); color ``(3,)`` or face_colors ``(m, 3)`` in [0, 1]; light: world direction toward
    the light; shading ``ambient + (1 - ambient) * |n . l|`` per face (two-sided, so face
    orientation does not matter); supersample: render ``s`` times larger and box-filter.
    """
    _check_size(width, height)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise RenderError(f"vertices must be (n, 3) and triangles (m, 3), got {V.shape} and {F.shape}")
    if not np.all(np.isfinite(V)):
        raise RenderError("vertices contain NaN or infinite values")
    F = F.astype(np.int64)
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise RenderError("triangle indices out of range")
    s = max(1, int(supersample))
    R = view_rotation() if rotation is None else np.asarray(rotation, dtype=np.float64)
    if framing is None:
        framing = frame_points(V, width, height, R)
    W, H = width * s, height * s
    big = Framing(framing.center, framing.scale * s, W, H)
    P = big.to_pixels(V @ R.T)

    # per-face shade
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    ln = np.linalg.norm(n, axis=1)
    L = np.asarray(light, dtype=np.float64)
    L = L / np.linalg.norm(L)
    lam = np.abs(n @ L) / np.where(ln > 0, ln, 1.0)
    shade = ambient + (1.0 - ambient) * lam
    base = (np.broadcast_to(np.asarray(color, dtype=np.float64), (len(F), 3)) if face_colors is None
            else np.asarray(face_colors, dtype=np.float64).reshape(len(F), 3))
    rgb = np.clip(base * shade[:, None], 0.0, 1.0)

    img = np.empty((H * W, 3))
    img[:] = np.asarray(background, dtype=np.float64)
    pix, tri = _rasterise(P, F, W, H)
    if pix.size:
        img[pix] = rgb[tri]
    img = img.reshape(H, W, 3)
    if s > 1:
        img = img.reshape(height, s, width, s, 3).mean(axis=(1, 3))
    return img


def _rasterise(P: np.ndarray, F: np.ndarray, W: int, H: int, chunk: int = 4_000_000):
    """Visible (pixel index ``(p,)``, triangle ``(p,)``) of the pixel-space mesh ``P``;
    pixel centres at integer + 0.5."""
    if len(F) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    A, B, C = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    x0 = np.clip(np.floor(np.minimum(np.minimum(A[:, 0], B[:, 0]), C[:, 0]) - 0.5), 0, W).astype(np.int64)
    x1 = np.clip(np.ceil(np.maximum(np.maximum(A[:, 0], B[:, 0]), C[:, 0]) - 0.5), -1, W - 1).astype(np.int64)
    y0 = np.clip(np.floor(np.minimum(np.minimum(A[:, 1], B[:, 1]), C[:, 1]) - 0.5), 0, H).astype(np.int64)
    y1 = np.clip(np.ceil(np.maximum(np.maximum(A[:, 1], B[:, 1]), C[:, 1]) - 0.5), -1, H - 1).astype(np.int64)
    area = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (C[:, 0] - A[:, 0])
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    ok = (bw > 0) & (bh > 0) & (np.abs(area) > 1e-12)
    idx = np.nonzero(ok)[0]
    counts = (bw * bh)[idx]
    best_pix, best_tri, best_z = [], [], []
    # process triangles in groups whose candidate total stays below ``chunk``
    csum = np.cumsum(counts)
    start = 0
    while start < len(idx):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + chunk, side="right"))
        stop = max(stop, start + 1)
        t_ids = idx[start:stop]
        cnt = counts[start:stop]
        t = np.repeat(t_ids, cnt)
        offs = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w = bw[t]
        px = x0[t] + offs % w
        py = y0[t] + offs // w
        cx, cy = px + 0.5, py + 0.5
        a, b, c = A[t], B[t], C[t]
        inv = 1.0 / area[t]
        l1 = ((cx - a[:, 0]) * (c[:, 1] - a[:, 1]) - (cy - a[:, 1]) * (c[:, 0] - a[:, 0])) * inv
        l2 = ((b[:, 0] - a[:, 0]) * (cy - a[:, 1]) - (b[:, 1] - a[:, 1]) * (cx - a[:, 0])) * inv
        l0 = 1.0 - l1 - l2
        eps = -1e-9
        inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
        z = l0 * a[:, 2] + l1 * b[:, 2] + l2 * c[:, 2]
        best_pix.append((py * W + px)[inside])
        best_tri.append(t[inside])
        best_z.append(z[inside])
        start = stop
    pix = np.concatenate(best_pix)
    tri = np.concatenate(best_tri)
    z = np.concatenate(best_z)
    if pix.size == 0:
        return pix, tri
    order = np.lexsort((-z, pix))          # per pixel, the largest z (nearest the viewer) first
    pix, tri = pix[order], tri[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    return pix[first], tri[first]
