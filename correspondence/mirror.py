"""Mirror marker pairs across each mesh's local symmetry plane; no bpy.

Most characters are left-right symmetric: for every pair (a, b) the pair (a', b') of the mirror
vertices is just as good a marker. The mirror vertex of ``a`` is the vertex nearest to ``a``'s
position with the chosen coordinate negated (plane ``x = 0`` by default, in the mesh's own
coordinates), accepted only within a tolerance.

    mirror_markers(Vs, Vt, markers, axis=0, tolerance=0.01) -> MirrorResult
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import MarkerError
from ..solver.mesh import bounding_box_diagonal

__all__ = ["MirrorResult", "mirror_markers", "DEFAULT_TOLERANCE"]

DEFAULT_TOLERANCE = 0.01   # fraction of each mesh's bounding-box diagonal
_AXES = {"X": 0, "Y": 1, "Z": 2}


@dataclass
class MirrorResult:
    """markers: (K + a, 2) int64, the given pairs (unchanged, same order) then the added ones;
    added: (a, 2) the new pairs; on_plane: pairs whose source or target vertex is its own
    mirror; missing: pairs whose mirror vertex was not found within the tolerance on either
    mesh; duplicate: mirrored pairs already present (or added twice); conflicting: mirrored
    pairs whose source or target vertex already has another partner."""
    markers: np.ndarray
    added: np.ndarray
    on_plane: int
    missing: int
    duplicate: int
    conflicting: int

    def summary(self):
        """One line for the report."""
        skipped = []
        for n, what in ((self.on_plane, "on the symmetry plane"),
                        (self.missing, "without a mirror vertex"),
                        (self.duplicate, "already mirrored"),
                        (self.conflicting, "whose mirror vertex already has another partner")):
            if n:
                skipped.append(f"{n} {what}")
        text = f"Added {len(self.added)} mirrored marker pair(s)"
        if skipped:
            text += "; skipped " + ", ".join(skipped)
        return text


def _mirror_vertices(V, idx, axis, tolerance):
    """(q,) mirror vertex of each V[idx] (-1 when none within tolerance * diagonal)."""
    P = V[idx].copy()
    P[:, axis] = -P[:, axis]
    d, j = cKDTree(V).query(P)
    tol = tolerance * max(bounding_box_diagonal(V), 1e-300)
    return np.where(d <= tol, j, -1).astype(np.int64)


def mirror_markers(Vs, Vt, markers, axis=0, tolerance=DEFAULT_TOLERANCE):
    """Add for every marker pair its mirror pair across each mesh's plane ``axis = 0``.

    Vs (ns, 3), Vt (nt, 3): each mesh in its own (object) coordinates; markers (K, 2)
    (source_vertex, target_vertex); axis: 0/1/2 or "X"/"Y"/"Z"; tolerance: largest distance of
    the mirror vertex from the mirrored position, as a fraction of that mesh's bounding-box
    diagonal. Returns a MirrorResult; the input is not modified. Raises MarkerError on bad
    arguments (no markers, out-of-range indices, bad axis or tolerance).
    """
    if isinstance(axis, str):
        if axis.upper() not in _AXES:
            raise MarkerError(f"mirror axis must be X, Y or Z, got {axis!r}")
        axis = _AXES[axis.upper()]
    if axis not in (0, 1, 2):
        raise MarkerError(f"mirror axis must be 0, 1 or 2, got {axis!r}")
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise MarkerError(f"mirror tolerance must be a number > 0, got {tolerance!r}")
    Vs = np.asarray(Vs, dtype=np.float64)
    Vt = np.asarray(Vt, dtype=np.float64)
    M = np.asarray(markers, dtype=np.int64).reshape(-1, 2)
    if len(M) == 0:
        raise MarkerError("no marker pairs to mirror")
    if M.min() < 0 or M[:, 0].max() >= len(Vs) or M[:, 1].max() >= len(Vt):
        raise MarkerError("a marker names a vertex that does not exist")
    ms = _mirror_vertices(Vs, M[:, 0], axis, tolerance)
    mt = _mirror_vertices(Vt, M[:, 1], axis, tolerance)
    missing = (ms < 0) | (mt < 0)
    on_plane = ~missing & ((ms == M[:, 0]) | (mt == M[:, 1]))
    cand = ~missing & ~on_plane
    width = max(len(Vt), 1)
    existing = np.unique(M[:, 0] * width + M[:, 1])
    key = ms * width + mt
    dup = cand & np.isin(key, existing)
    # the same mirrored pair produced twice (two given pairs mirror onto it): keep the first
    first = np.zeros(len(M), dtype=bool)
    c_idx = np.flatnonzero(cand & ~dup)
    _, first_pos = np.unique(key[c_idx], return_index=True)
    first[c_idx[first_pos]] = True
    dup |= cand & ~dup & ~first
    # a vertex may have only one partner at a time (the fit follows one per vertex)
    ok = cand & ~dup
    used_s, used_t = set(M[:, 0].tolist()), set(M[:, 1].tolist())
    conflict = ok & (np.isin(ms, list(used_s)) | np.isin(mt, list(used_t)))
    ok &= ~conflict
    # two new pairs that share a vertex with different partners conflict with each other too
    for col in (ms, mt):
        sel = np.flatnonzero(ok)
        _, fpos, counts = np.unique(col[sel], return_index=True, return_counts=True)
        keep = np.zeros(len(sel), dtype=bool)
        keep[fpos] = True
        conflict[sel[~keep]] = True
        ok[sel[~keep]] = False
    added = np.stack([ms[ok], mt[ok]], axis=1)
    return MirrorResult(np.vstack([M, added]), added, int(on_plane.sum()), int(missing.sum()),
                        int(dup.sum()), int(conflict.sum()))
