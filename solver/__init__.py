"""Numerical core of deformation transfer (no bpy). See docs/ARCHITECTURE.md."""
from .sparse import BACKENDS, cholespy_available, factorize, resolve_backend
from .errors import Cancelled, CorrespondenceError, DeformationTransferError, MeshError
from .gradients import deformation_gradients, fourth_vertex, fourth_vertex_offsets, invert_frames, triangle_frames
from .mesh import (bounding_box_diagonal, triangle_areas, triangle_centroids, triangle_quality,
                   triangulate_polygons, vertex_components)
from .transfer import FullTransferSolver, TransferSolver

__all__ = [
    "BACKENDS", "Cancelled", "CorrespondenceError", "DeformationTransferError", "FullTransferSolver",
    "MeshError", "TransferSolver", "bounding_box_diagonal", "cholespy_available", "deformation_gradients", "factorize",
    "fourth_vertex", "fourth_vertex_offsets", "invert_frames", "resolve_backend", "triangle_areas",
    "triangle_centroids", "triangle_frames", "triangle_quality", "triangulate_polygons", "vertex_components",
]
