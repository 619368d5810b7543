"""The correspondence package's errors, re-exported for its modules: the classes are defined once,
in ``solver/errors.py`` (the home of the project's error family; all derive from its root
``DeformationTransferError``, a ``ValueError``)."""
from ..solver.errors import (CorrespondenceError, CorrespondenceFileError, MarkerError,  # noqa: F401
                             StaleCorrespondenceError)
