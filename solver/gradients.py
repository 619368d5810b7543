"""Per-triangle deformation gradients (Sumner & Popovic 2004; thesis Eq. 2.4-2.6).

Each triangle (v1, v2, v3) gets a fourth vertex ``v4 = v1 + c / sqrt(|c|)``,
``c = (v2 - v1) x (v3 - v1)``, so that the frame ``V = [v2-v1, v3-v1, v4-v1]`` is invertible and
scales like the triangle. The gradient from a reference to a posed triangle is ``T = V_posed V_ref^-1``.
"""
import numpy as np



def cross(a, b):
    """Cross product over the last axis; faster than np.cross for large batches."""
    c = np.empty(np.broadcast_shapes(a.shape, b.shape))
    c[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    c[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    c[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return c


def scaled_normals(c):
    """``c / sqrt(|c|)`` for raw normals ``c`` (..., 3); zero where ``c`` is zero (never NaN)."""
    root = np.sqrt(np.sqrt(np.einsum("...i,...i->...", c, c)))
    root[root == 0] = np.inf
    return c / root[..., None]


def _vertex_major(V):
    """``(n, ..., 3)`` view of vertices given as ``(n, 3)`` or ``(k, n, 3)``: gathers by triangle
    corner are then contiguous row copies (much faster than indexing the middle axis)."""
    V = np.asarray(V, dtype=np.float64)
    return V if V.ndim == 2 else np.ascontiguousarray(np.moveaxis(V, -2, 0))


def _batch_last(A, batched):
    """Move the triangle axis of a vertex-major result ``(m, k, ...)`` back behind the frames."""
    return np.ascontiguousarray(np.moveaxis(A, 0, 1)) if batched else A


def _edges(V, F):
    Vm = _vertex_major(V)
    v1 = Vm[F[:, 0]]
    return v1, Vm[F[:, 1]] - v1, Vm[F[:, 2]] - v1


def fourth_vertex_offsets(V, F):
    """``v4 - v1`` for every triangle: ``(..., m, 3)`` for vertices ``(n, 3)`` or ``(k, n, 3)``."""
    _, e1, e2 = _edges(V, F)
    return _batch_last(scaled_normals(cross(e1, e2)), np.ndim(V) == 3)


def fourth_vertex(V, F):
    """The thesis's fourth vertex ``v4 = v1 + c/sqrt(|c|)`` per triangle, ``(..., m, 3)``."""
    v1, e1, e2 = _edges(V, F)
    return _batch_last(v1 + scaled_normals(cross(e1, e2)), np.ndim(V) == 3)


def triangle_frames(V, F):
    """Frames ``[v2-v1, v3-v1, v4-v1]`` as columns: ``(..., m, 3, 3)`` for vertices ``(n, 3)`` or ``(k, n, 3)``."""
    _, e1, e2 = _edges(V, F)
    return _batch_last(np.stack([e1, e2, scaled_normals(cross(e1, e2))], axis=-1), np.ndim(V) == 3)


def invert_frames(frames, min_abs_det=0.0):
    """Invert ``(m, 3, 3)`` frames; frames with ``|det| <= min_abs_det`` (degenerate) get the identity.

    Closed form: the rows of ``A^-1`` are ``(a1 x a2, a2 x a0, a0 x a1) / det`` for the columns
    ``a0, a1, a2`` of ``A`` (many times faster than a batched LAPACK call on tiny matrices).
    Returns ``(inverse (m, 3, 3), ok (m,) bool)``.
    """
    A = np.asarray(frames, dtype=np.float64)
    a0, a1, a2 = A[..., 0], A[..., 1], A[..., 2]
    r0 = cross(a1, a2)
    det = np.einsum("...i,...i->...", a0, r0)
    ok = np.isfinite(det) & (np.abs(det) > min_abs_det)
    inv = np.stack([r0, cross(a2, a0), cross(a0, a1)], axis=-2)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv /= np.where(ok, det, 1.0)[..., None, None]
    inv[~ok] = np.eye(3)
    return inv, ok


def deformation_gradients(V_ref, F, V_posed):
    """Deformation gradients of every triangle from ``V_ref`` to ``V_posed``.

    V_ref: (n, 3) reference vertices. F: (m, 3) triangles.
    V_posed: (n, 3) or (k, n, 3) posed vertices (same order as ``V_ref``).
    Returns (m, 3, 3) or (k, m, 3, 3) matrices ``T`` with ``T @ (x - v1_ref) ≈ x_posed - v1_posed``
    for points of each reference triangle's affine frame. Triangles with zero reference area get
    the identity.
    """
    F = np.asarray(F, dtype=np.int64)
    ref_inv, _ = invert_frames(triangle_frames(V_ref, F))
    return np.matmul(triangle_frames(V_posed, F), ref_inv)
