"""Marker-driven correspondence between two reference meshes (thesis chapter 3).

No bpy. Public API::

    from deformation_transfer.correspondence import (
        FitSettings, fit_correspondence, Correspondence, pair_triangles, closest_points)

See docs/ARCHITECTURE.md ("correspondence/ API") for shapes and behaviour.
"""

from .errors import (CorrespondenceError, MarkerError, CorrespondenceFileError,
                     StaleCorrespondenceError)
from ..solver.mesh import triangle_normals, vertex_normals
from .geometry import closest_points, SurfaceIndex
from .pairing import pair_triangles
from .store import Correspondence, mesh_fingerprint
from .correspond import fit_correspondence
from .fitting import FitSettings, parse_markers, similarity_from_markers
from .orientation import marker_similarity, check_orientable, source_map
from .options import parse_fit_settings, parse_weights

__all__ = [
    "FitSettings", "parse_fit_settings", "parse_weights", "fit_correspondence", "Correspondence", "pair_triangles", "closest_points",
    "SurfaceIndex", "mesh_fingerprint", "parse_markers", "similarity_from_markers",
    "vertex_normals", "triangle_normals", "marker_similarity", "check_orientable", "source_map",
    "CorrespondenceError", "MarkerError", "CorrespondenceFileError", "StaleCorrespondenceError",
]
