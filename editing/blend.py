"""Per-triangle 3x3 edit algebra (no bpy): regularised inverse, polar decomposition, time blending.

All functions are vectorised over a leading triangle axis: matrices ``(m, 3, 3)`` float64.
"""
import numpy as np

from ..solver.rotations import matrix_to_quaternion, quaternion_to_matrix

# Singular values below this fraction of the largest are clamped by :func:`regularised_inverse`.
REGULARISE = 1e-8


def regularised_inverse(S, rel=REGULARISE):
    """Inverse of every ``S`` (m, 3, 3); nearly singular ones get the pseudo-inverse with singular
    values clamped to ``rel * sigma_max`` (the zero matrix gets 0; never NaN or inf).
    Well-conditioned matrices get the adjugate over the determinant (exact to rounding)."""
    S = np.asarray(S, dtype=np.float64)
    out = np.empty_like(S)
    if len(S) == 0:
        return out
    # Fast path: adjugate / det where |det| / ||S||_F^3 > rel, which guarantees
    # sigma_min / sigma_max > rel (sigma_min >= |det| / sigma_max^2, sigma_max <= ||S||_F).
    c0, c1, c2 = S[:, :, 0], S[:, :, 1], S[:, :, 2]
    r0, r1, r2 = np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)
    det = (c0 * r0).sum(1)
    fro = np.sqrt((S * S).sum(axis=(1, 2)))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        good = np.isfinite(det) & np.isfinite(fro) & (fro > 0) & (np.abs(det) > rel * fro ** 3)
        inv_det = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
    out[:] = np.stack([r0, r1, r2], axis=1) * inv_det[:, None, None]
    bad = ~good
    if bad.any():
        Sb = np.where(np.isfinite(S[bad]), S[bad], 0.0)
        U, s, Wt = np.linalg.svd(Sb)
        zero = ~(s[:, 0] > 0)
        s = np.maximum(s, rel * np.where(zero, 1.0, s[:, 0])[:, None])
        inv = np.einsum("mji,mj,mkj->mik", Wt, 1.0 / s, U)
        inv[zero] = 0.0  # the zero matrix: its pseudo-inverse
        out[bad] = inv
    return out


def polar(E):
    """Polar decomposition ``E = Q H``: Q (m, 3, 3) proper rotations, H (m, 3, 3) symmetric.

    For ``det E < 0`` the reflection is kept in H (one negative eigenvalue) so Q stays a rotation.
    """
    E = np.asarray(E, dtype=np.float64)
    U, s, Wt = np.linalg.svd(E)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Wt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[:, :, 2] *= d[:, None]
    s = s.copy()
    s[:, 2] *= d
    Q = U @ Wt
    H = np.einsum("mji,mj,mjk->mik", Wt, s, Wt)
    return Q, 0.5 * (H + np.transpose(H, (0, 2, 1)))


def polar_parts(E):
    """``(H (m,3,3) stretch, q (m,4) wxyz rotation)`` of ``E = Q H`` (see :func:`polar`)."""
    Q, H = polar(E)
    return H, matrix_to_quaternion(Q)


class PolarPair:
    """Two per-triangle edits ``E_a, E_b`` (m, 3, 3) prepared for blending at time ``t`` in [0, 1].

    ``blend(t)`` = ``slerp(Q_a, Q_b, t) @ ((1 - t) H_a + t H_b)``: rotations are interpolated
    along the shortest arc (they never shrink), stretches linearly. ``blend(0)`` is ``E_a`` and
    ``blend(1)`` is ``E_b`` exactly (the stored matrices are returned).
    """

    def __init__(self, Ea, Eb, parts_a=None, parts_b=None):
        """``parts_a``/``parts_b``: optional precomputed ``(H, q)`` of :func:`polar_parts` (to share
        the decomposition of a keyframe between its two neighbouring intervals)."""
        self.Ea = np.asarray(Ea, dtype=np.float64)
        self.Eb = np.asarray(Eb, dtype=np.float64)
        self.Ha, qa = parts_a if parts_a is not None else polar_parts(self.Ea)
        self.Hb, qb = parts_b if parts_b is not None else polar_parts(self.Eb)
        dot = (qa * qb).sum(1)
        qb = np.where(dot[:, None] < 0, -qb, qb)
        self.qa, self.qb = qa, qb
        self.omega = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))

    def blend(self, t):
        t = float(t)
        if t <= 0.0:
            return self.Ea.copy()
        if t >= 1.0:
            return self.Eb.copy()
        om = self.omega
        small = om < 1e-6
        so = np.where(small, 1.0, np.sin(om))
        wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * om) / so)
        wb = np.where(small, t, np.sin(t * om) / so)
        q = wa[:, None] * self.qa + wb[:, None] * self.qb
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        Q = quaternion_to_matrix(q)
        H = (1.0 - t) * self.Ha + t * self.Hb
        return Q @ H


def keyframe_weights(keys, y):
    """For sorted keyframes ``keys`` and a frame ``y``: ``(i, j, t)`` -- blend keyframe i to j at
    t in [0, 1]; outside the keys' span the nearest key is held (``i == j``, t = 0)."""
    keys = list(keys)
    if y <= keys[0]:
        return 0, 0, 0.0
    if y >= keys[-1]:
        return len(keys) - 1, len(keys) - 1, 0.0
    j = int(np.searchsorted(keys, y, side="right"))
    i = j - 1
    if y == keys[i]:
        return i, i, 0.0
    return i, j, (y - keys[i]) / (keys[j] - keys[i])
