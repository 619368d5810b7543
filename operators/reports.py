"""How operators report a failure: which errors are the user's, and the one-line report.

The project's input errors are one family, rooted at ``solver.errors.DeformationTransferError``, whose
message is one user-facing line; file operators add OSError (a missing or unreadable file). Anything
else (a plain ValueError included) is a bug and propagates.
"""
from __future__ import annotations

from ..solver.errors import DeformationTransferError

#: errors an operator reports as one line (then cancels, having changed nothing)
USER_ERRORS = (DeformationTransferError,)
#: the same for operators that read or write a file
FILE_ERRORS = USER_ERRORS + (OSError,)


def cancelled(op, exc):
    """Report ``exc`` (a USER_ERRORS/FILE_ERRORS instance) as the operator's error; ``{'CANCELLED'}``."""
    op.report({'ERROR'}, str(exc))
    return {'CANCELLED'}
