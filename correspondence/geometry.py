"""Geometry helpers for the correspondence fitting: mesh checks, normals, closest points.

Conventions: vertices ``V`` are ``(n, 3)`` float64, triangles ``F`` are ``(m, 3)`` int64.
Lengths are in the mesh's own units. Everything is vectorised over points/triangles.
The closest-point primitives (``SurfaceIndex``, ``closest_points_on_triangles``) live in
closest.py (re-exported here).
"""

import numpy as np

from .closest import SurfaceIndex, closest_points_on_triangles  # their home (issue 12), re-exported
from .errors import CorrespondenceError

__all__ = [
    "as_mesh",
    "closest_points_on_triangles",
    "SurfaceIndex",
    "closest_points",
]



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


def closest_points(points, V, F, normals=None, max_angle_deg=90.0):
    """Closest points on the surface (V, F) to ``points`` (p, 3), optionally normal-tested.

    One-shot convenience wrapper around ``SurfaceIndex(V, F).query(...)``; returns
    (Q (p, 3), tri (p,) int64 with -1 for none, dist (p,) with inf for none).
    """
    V, F = as_mesh(V, F, "surface")
    return SurfaceIndex(V, F).query(points, normals=normals, max_angle_deg=max_angle_deg)

