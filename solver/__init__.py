"""Numerical core of deformation transfer (no bpy). See docs/ARCHITECTURE.md.

The error family (``solver/errors.py``, no imports) loads with the package; the numerical
modules (numpy, scipy) load on first use of one of their names (PEP 562 ``__getattr__``), so a
front end that needs only the errors -- the command line before a subcommand is chosen -- stays
cheap to start.  ``from deformation_transfer.solver import TransferSolver`` works as usual.
"""
import importlib

from .errors import Cancelled, CorrespondenceError, DeformationTransferError, MeshError

#: public name -> the submodule that defines it (imported on first use)
_LAZY = {
    "BACKENDS": "sparse", "cholespy_available": "sparse", "factorize": "sparse",
    "resolve_backend": "sparse",
    "deformation_gradients": "gradients", "fourth_vertex": "gradients",
    "fourth_vertex_offsets": "gradients", "invert_frames": "gradients",
    "triangle_frames": "gradients",
    "bounding_box_diagonal": "mesh", "triangle_areas": "mesh", "triangle_centroids": "mesh",
    "triangle_quality": "mesh", "triangulate_polygons": "mesh", "vertex_components": "mesh",
    "FullTransferSolver": "transfer", "TransferSolver": "transfer",
}

__all__ = sorted(["Cancelled", "CorrespondenceError", "DeformationTransferError", "MeshError",
                  *_LAZY])


def __getattr__(name):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
