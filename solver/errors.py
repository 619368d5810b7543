"""The project's errors: ONE family for bad input, rooted at :class:`DeformationTransferError`.

Every error raised on bad input -- here and in every other package (fileio's
``FileFormatError``, the procedural ``ProceduralError``, the renderer's errors, the Blender
layer's ``BlenderInputError``, ``ShapeKeyError``, ``EditError``, the command line's
``UsageError``) -- derives from the root, carries a one-line message written for the artist, and is
what the command line, the headless commands and the operators catch and report (exit status 2,
one ``error:`` line, or the operator's report).  The root is a ``ValueError`` (bad values).
:class:`Cancelled` is not an input error: a job stopped on request, nothing written.
No imports (cheap to import from anywhere).
"""


class DeformationTransferError(ValueError):
    """The root: bad input that the user can fix (one-line message)."""


class MeshError(DeformationTransferError):
    """A mesh cannot be used (empty, non-finite, indices out of range, no usable triangle)."""


class CorrespondenceError(DeformationTransferError):
    """Bad input to the correspondence fitting or pairing: triangle pairs or markers that do not
    fit the meshes."""


class MarkerError(CorrespondenceError):
    """Marker pairs are malformed, out of range or conflicting."""


class CorrespondenceFileError(CorrespondenceError):
    """A correspondence file (or dict) is unreadable, not ours or of an unknown version."""


class StaleCorrespondenceError(CorrespondenceError):
    """A stored correspondence was made for other meshes (counts or fingerprint differ)."""


class Cancelled(Exception):
    """Raised from a progress callback to stop a long job; nothing is written."""
