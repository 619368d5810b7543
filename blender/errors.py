"""Errors and cancellation for the Blender layer (no bpy import)."""
from ..solver.errors import Cancelled  # noqa: F401  (one cancellation exception for both layers)


class BlenderInputError(ValueError):
    """A bad input detected on the Blender side; the message is one user-facing line."""
