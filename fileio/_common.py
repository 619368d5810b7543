"""Shared helpers for the file readers/writers: error types and atomic writes.

No bpy.  All errors raised by ``fileio`` are ``FileFormatError`` (a ``ValueError``)
with a one-line, user-facing message that names the file (and the line, where it
applies).
"""
from __future__ import annotations

import contextlib
import os
import tempfile
import warnings

import numpy as np

_UMASK = os.umask(0o022)
os.umask(_UMASK)

__all__ = ["FileFormatError", "MissingFileError", "atomic_write", "fromstring_checked",
           "read_text"]


class FileFormatError(ValueError):
    """A file could not be read or written: one-line message naming the file."""


class MissingFileError(FileFormatError, FileNotFoundError):
    """The named input file does not exist (also a ``FileNotFoundError``)."""

    def __init__(self, message: str):
        # FileNotFoundError's (errno, strerror) signature is not used here.
        ValueError.__init__(self, message)

    def __str__(self) -> str:  # OSError.__str__ would format errno/strerror
        return str(self.args[0]) if self.args else ""


def read_text(path, what: str = "file") -> str:
    """Read a whole text file (UTF-8, BOM stripped, ``\\r\\n``/``\\r`` -> ``\\n``).

    Raises MissingFileError / FileFormatError with a clear message.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MissingFileError(f"{what} '{path}' does not exist")
    if os.path.isdir(path):
        raise FileFormatError(f"{what} '{path}' is a directory, not a file")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise FileFormatError(f"cannot read {what} '{path}': {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def fromstring_checked(text: str, dtype) -> np.ndarray | None:
    """Parse whitespace-separated numbers with numpy's C parser.

    Returns the 1-D array, or None when some token is not a number of ``dtype``
    (the caller then locates the offending line with a slow path).
    """
    if not text.strip():
        return np.zeros(0, dtype=dtype)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            return np.fromstring(text, dtype=dtype, sep=" ")
        except (DeprecationWarning, ValueError):
            return None


@contextlib.contextmanager
def atomic_write(path, mode: str = "w"):
    """Open a temporary file next to ``path``; on success rename it onto ``path``.

    On any exception the temporary file is removed and ``path`` is untouched, so a
    reader never sees a half-written file.  ``mode`` is "w" (text, '\\n' newlines)
    or "wb".
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise FileFormatError(f"cannot write '{path}': directory '{directory}' does not exist")
    # a short temporary name: a final name near the file-system limit (255 bytes) must work
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path)[:32] + ".", suffix=".tmp",
                               dir=directory)
    try:
        if "b" in mode:
            fh = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        with fh:
            yield fh
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
