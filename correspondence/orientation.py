"""How the source is placed relative to the target, read from the marker pairs; no bpy.

The transfer copies the source's deformation *relative to its reference*. When the target faces
another way or has another size, the source's gradients and its centroid motion must be
expressed in the target's frame: with ``y ≈ s R x + t`` the least-squares similarity taking the
source's marker vertices onto the target's (Umeyama 1991), a source gradient ``S`` becomes
``R S R^T`` and a centroid displacement ``d`` becomes ``s R d``. Both follow from mapping the
source reference and every posed source frame by the linear map ``A = s R``
(``TransferSolver(source_map=A)``).

The map is computed from the meshes *as placed at transfer time* (world space in Blender), so
rotating, moving or scaling either object after the fit is taken into account.

    marker_similarity(Vs, Vt, markers) -> MarkerSimilarity
    check_orientable(Vs, Vt, markers)  -> raises MarkerError (fewer than 3 / collinear markers)
    source_map(Vs, Vt, markers, orient=True) -> (3, 3)
"""

import math
from dataclasses import dataclass

import numpy as np

from .errors import MarkerError
from ..solver.mesh import bounding_box_diagonal


def similarity_from_markers(X, Y):
    """Similarity (s, R, t) with Y ≈ s R X + t, least squares (Umeyama 1991).

    X, Y: (k, 3). With fewer than 3 points or (nearly) collinear points the rotation is
    left as identity and only scale (ratio of spreads) and translation are fitted; with a
    single point the scale is 1. Returns (float, (3,3), (3,)).
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    vx = float((Xc ** 2).sum(1).mean())
    vy = float((Yc ** 2).sum(1).mean())
    R = np.eye(3)
    s = 1.0
    if X.shape[0] >= 2 and vx > 0 and vy > 0:
        s = math.sqrt(vy / vx)
        if X.shape[0] >= 3:
            Sig = Yc.T @ Xc / X.shape[0]
            U, D, Wt = np.linalg.svd(Sig)
            sx = np.linalg.svd(Xc, compute_uv=False)
            sy = np.linalg.svd(Yc, compute_uv=False)
            if sx[1] > 1e-6 * sx[0] and sy[1] > 1e-6 * sy[0]:
                S = np.eye(3)
                if np.linalg.det(U) * np.linalg.det(Wt) < 0:
                    S[2, 2] = -1.0
                R = U @ S @ Wt
                s_u = float(np.trace(np.diag(D) @ S)) / vx
                if s_u > 0:
                    s = s_u
    t = my - s * (R @ mx)
    return s, R, t


__all__ = ["MarkerSimilarity", "marker_similarity", "check_orientable", "source_map",
           "MIN_MARKER_SPREAD", "RESIDUAL_WARNING"]

# Markers whose second principal spread is below this fraction of the first lie "on one line":
# the rotation about that line is not determined by them.
MIN_MARKER_SPREAD = 0.01
# RMS marker residual after the similarity fit, as a fraction of the target's bounding-box
# diagonal, above which Fit warns that the reference poses do not match (different stances or
# misplaced markers). Same-stance procedural quadrupeds of different build measure 0.03-0.10
# (horse -> camel 0.06), a horse in mid-walk against itself 0.085: the figure is always shown,
# the warning only for what no change of build explains.
RESIDUAL_WARNING = 0.12
# Differences of build tilt the marker similarity's rotation by a few degrees even between
# creatures that face the same way (procedural horse -> camel 11°, others 0.5-8°), which would
# tilt the transferred motion. A rotation within this angle of one of the 24 quarter-turn
# rotations (identity, 90°/180° turns about the axes and their compositions: how objects are
# turned and imported in practice) is taken to be exactly that one.
SNAP_DEGREES = 20.0


def _quarter_turns():
    """(24, 3, 3): the proper rotations that permute the axes with signs."""
    import itertools
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            G = np.zeros((3, 3))
            G[np.arange(3), perm] = signs
            if np.linalg.det(G) > 0:
                out.append(G)
    return np.array(out)


_QUARTER_TURNS = _quarter_turns()


def rotation_angle(R):
    """Angle of the rotation R (3, 3) in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def snap_rotation(R, max_degrees=SNAP_DEGREES):
    """The quarter-turn rotation nearest to R when within ``max_degrees`` of it, else R.
    Returns ((3, 3), snapped: bool)."""
    tr = np.einsum("gij,ij->g", _QUARTER_TURNS, R)
    G = _QUARTER_TURNS[int(np.argmax(tr))]
    if rotation_angle(G.T @ R) <= max_degrees:
        return G.copy(), True
    return np.asarray(R, dtype=np.float64), False


@dataclass(frozen=True)
class MarkerSimilarity:
    """``target ≈ scale * rotation @ source + translation`` at the marker vertices.

    scale: float; rotation: (3, 3) proper rotation (identity when not determined);
    translation: (3,); oriented: True when the rotation is determined (>= 3 markers, not on one
    line); rotation is then snapped to a quarter turn within SNAP_DEGREES (``snapped``) and
    ``raw_rotation`` keeps the least-squares one; rms_residual / max_residual: marker misfit after the similarity, as fractions of the
    target's bounding-box diagonal; n_markers: distinct marker pairs used; spread: the smaller
    of the two meshes' marker spreads (second / first singular value of the centred markers).
    """
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    oriented: bool
    rms_residual: float
    max_residual: float
    n_markers: int
    spread: float
    snapped: bool = False
    raw_rotation: np.ndarray = None


def _spread(X):
    """Second / first singular value of the centred points (0 for fewer than 2 points)."""
    if X.shape[0] < 2:
        return 0.0
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    return float(sv[1] / sv[0]) if sv[0] > 0 else 0.0


def _marker_points(Vs, Vt, markers):
    Vs = np.asarray(Vs, dtype=np.float64)
    Vt = np.asarray(Vt, dtype=np.float64)
    M = np.asarray(markers, dtype=np.int64).reshape(-1, 2)
    if M.size:
        M = np.unique(M, axis=0)
    return Vs[M[:, 0]], Vt[M[:, 1]], M


def marker_similarity(Vs, Vt, markers):
    """The least-squares similarity taking the source's marker vertices onto the target's.

    Vs: (ns, 3) source reference, Vt: (nt, 3) target reference (as placed, any units);
    markers: (K, 2) int (source_vertex, target_vertex), indices assumed valid.
    Returns a MarkerSimilarity. With fewer than 3 markers, or markers on one line, the rotation
    is the identity and only scale (ratio of spreads) and translation are fitted.
    """
    X, Y, M = _marker_points(Vs, Vt, markers)
    spread = min(_spread(X), _spread(Y))
    oriented = X.shape[0] >= 3 and spread >= MIN_MARKER_SPREAD
    if X.shape[0] == 0:
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    else:
        s, R, t = similarity_from_markers(X, Y)
        if not oriented:  # scale + translation only
            mx, my = X.mean(0), Y.mean(0)
            vx = float(((X - mx) ** 2).sum(1).mean())
            vy = float(((Y - my) ** 2).sum(1).mean())
            s = math.sqrt(vy / vx) if vx > 0 and vy > 0 else 1.0
            R = np.eye(3)
            t = my - s * mx
    if not (math.isfinite(s) and s > 0):
        s = 1.0
    raw = np.asarray(R, dtype=np.float64)
    snapped = False
    if oriented:
        R, snapped = snap_rotation(raw)
        mx, my = X.mean(0), Y.mean(0)
        if snapped:  # least-squares scale and translation for the snapped rotation
            Xc, Yc = X - mx, Y - my
            vx = float((Xc ** 2).sum())
            s_u = float(np.einsum("ij,ij->", Yc, Xc @ R.T)) / vx if vx > 0 else 0.0
            if math.isfinite(s_u) and s_u > 0:
                s = s_u
        t = my - s * (R @ mx)
    diag = max(bounding_box_diagonal(np.asarray(Vt, dtype=np.float64)), 1e-300)
    if X.shape[0]:
        r = np.linalg.norm(s * X @ R.T + t - Y, axis=1) / diag
        rms, mx_r = float(np.sqrt((r ** 2).mean())), float(r.max())
    else:
        rms = mx_r = 0.0
    return MarkerSimilarity(float(s), np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64),
                            bool(oriented), rms, mx_r, int(M.shape[0]), float(spread),
                            bool(snapped), raw)


def check_orientable(Vs, Vt, markers):
    """Raise MarkerError when the markers cannot fix the rotation between the two meshes
    (fewer than 3 distinct pairs, or all on one line on either mesh). Returns the similarity."""
    sim = marker_similarity(Vs, Vt, markers)
    if sim.n_markers < 3:
        raise MarkerError(
            f"{sim.n_markers} marker pair(s) cannot fix how the target is turned relative to the "
            "source: place at least 3 pairs not on one line, or turn automatic orientation off "
            "if the two already face the same way")
    if not sim.oriented:
        raise MarkerError(
            "the markers lie (almost) on one line, so they cannot fix how the target is turned "
            "relative to the source: add a pair off that line, or turn automatic orientation off "
            "if the two already face the same way")
    return sim


def orientation_correction(sim):
    """(3, 3) ``D = raw_rotation^T rotation`` of a fit-time MarkerSimilarity: what the snap
    changed. Stored with the correspondence (with the source's marker positions at fit time), it
    lets the transfer rebuild the same rotation from the markers on the objects as they stand
    later: with ``Q`` the source's turn since the fit, ``R = raw_rotation_now @ Q D Q^T``, so
    that turning either object after the fit by *any* angle turns the result by exactly that
    angle (the least-squares rotation follows the objects exactly; a snap made now would not)."""
    if sim.raw_rotation is None or not sim.oriented:
        return np.eye(3)
    return sim.raw_rotation.T @ sim.rotation


def orientation_record(sim, Vs, markers, orient):
    """What a fit stores about the orientation: ``(stats, orientation)``.

    sim: the fit-time MarkerSimilarity (``check_orientable`` / ``marker_similarity`` of the
    source and target references and the deduplicated markers (q, 2), rows as
    ``np.unique(markers, axis=0)``); Vs (ns, 3) the source reference. stats: ``oriented``,
    ``marker_residual_relative``, ``marker_residual_max_relative`` (plain numbers);
    orientation: ``Correspondence.orientation`` ({} unless ``orient`` and a rotation was fixed).
    Any fitting path (direct, coarse-to-fine) records it the same way."""
    stats = {"oriented": bool(sim.oriented), "marker_residual_relative": float(sim.rms_residual),
             "marker_residual_max_relative": float(sim.max_residual)}
    orientation = {}
    if orient and sim.oriented:
        M = np.unique(np.asarray(markers, dtype=np.int64).reshape(-1, 2), axis=0)
        orientation = {"correction": [float(v) for v in orientation_correction(sim).ravel()],
                       "source_markers": [float(v) for v in np.asarray(Vs, float)[M[:, 0]].ravel()]}
    return stats, orientation


def _scale_for(X, Y, R, fallback):
    """Least-squares scale of ``Y ≈ s R X + t`` for a given rotation."""
    Xc, Yc = X - X.mean(0), Y - Y.mean(0)
    vx = float((Xc ** 2).sum())
    s = float(np.einsum("ij,ij->", Yc, Xc @ R.T)) / vx if vx > 0 else 0.0
    return s if math.isfinite(s) and s > 0 else fallback


def source_map(Vs, Vt, markers, orient=True, correction=None, source_markers_at_fit=None):
    """(3, 3) linear map ``s R`` taking source-frame vectors into the target's frame.

    Vs, Vt: the reference meshes as placed now (n, 3); markers (K, 2). ``orient=False``: the
    rotation is taken as the identity (the objects are known to face the same way) and only the
    size ratio is applied. Markers that cannot fix a rotation give the scale alone as well.
    correction: the fit's ``orientation_correction`` (3, 3) and source_markers_at_fit (q, 3) the
    source's marker positions then (rows as in ``np.unique(markers, axis=0)``): the rotation is
    rebuilt as at fit time (see ``orientation_correction``); None: the rotation snapped now.
    """
    sim = marker_similarity(Vs, Vt, markers)
    if not orient or not sim.oriented:  # the size ratio alone
        return sim.scale * np.eye(3)
    if correction is None:
        return sim.scale * sim.rotation
    D = np.asarray(correction, dtype=np.float64).reshape(3, 3)
    X, Y, _ = _marker_points(Vs, Vt, markers)
    if source_markers_at_fit is not None:
        X0 = np.asarray(source_markers_at_fit, dtype=np.float64).reshape(-1, 3)
        if X0.shape == X.shape:
            Q = similarity_from_markers(X0, X)[1]         # the source's turn since the fit
            D = Q @ D @ Q.T
    U, _, Wt = np.linalg.svd(sim.raw_rotation @ D)        # re-orthonormalise (stored floats)
    R = U @ Wt
    if np.linalg.det(R) < 0:
        U[:, -1] = -U[:, -1]
        R = U @ Wt
    return _scale_for(X, Y, R, sim.scale) * R
