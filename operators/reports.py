"""How operators report a failure: which errors are the user's, and the one-line report.

The project's input errors are one family, rooted at ``solver.errors.DeformationTransferError``, whose
message is one user-facing line; file operators add OSError (a missing or unreadable file); a
MemoryError is one line too. Anything else (a plain ValueError included) is a bug and propagates.
"""
from __future__ import annotations

from ..solver.errors import DeformationTransferError

#: errors an operator reports as one line (then cancels, having changed nothing); running out
#: of memory is not a bug either: one line too
USER_ERRORS = (DeformationTransferError, MemoryError)
#: the same for operators that read or write a file
FILE_ERRORS = USER_ERRORS + (OSError,)

OUT_OF_MEMORY = ("Out of memory: nothing was changed (try a coarser fit proxy, fewer frames, or "
                 "close other programs)")


def message(exc) -> str:
    """The one report line of ``exc`` (a USER_ERRORS/FILE_ERRORS instance)."""
    if isinstance(exc, MemoryError):
        return OUT_OF_MEMORY
    return str(exc)


def cancelled(op, exc):
    """Report ``exc`` (a USER_ERRORS/FILE_ERRORS instance) as the operator's error; ``{'CANCELLED'}``."""
    op.report({'ERROR'}, message(exc))
    return {'CANCELLED'}
