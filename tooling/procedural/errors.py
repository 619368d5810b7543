"""Error type of the procedural package."""
from ...solver.errors import DeformationTransferError


class ProceduralError(DeformationTransferError):
    """Bad input to a procedural generator (one-line, user-facing message)."""
