"""Shared helpers for the file readers/writers: error types and atomic writes.

No bpy.  All errors raised by ``fileio`` are ``FileFormatError`` (a
``solver.errors.DeformationTransferError``, the project's error root)
with a one-line, user-facing message that names the file (and the line, where it
applies).
"""
from __future__ import annotations

import contextlib
import os
import stat as _stat
import tempfile
import warnings

import numpy as np

from ..solver.errors import DeformationTransferError

_UMASK = os.umask(0o022)
os.umask(_UMASK)

__all__ = ["FileFormatError", "MissingFileError", "atomic_write", "fromstring_checked",
           "read_text", "read_bytes", "MAX_TEXT_BYTES", "MAX_MARKER_BYTES"]

# The largest text input (OBJ, marker file) read into memory: 2 GiB is ~30 million vertices
# written with full precision, far above any character; anything larger (or an endless
# device such as /dev/zero) is refused with one line instead of exhausting memory.
MAX_TEXT_BYTES = 2 << 30
MAX_MARKER_BYTES = 256 << 20        # ~15 million marker pairs
_CHUNK = 1 << 24


def _size_text(n: int) -> str:
    return f"{n / (1 << 30):.1f} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.0f} MiB"


class FileFormatError(DeformationTransferError):
    """A file could not be read or written: one-line message naming the file."""


class MissingFileError(FileFormatError, FileNotFoundError):
    """The named input file does not exist (also a ``FileNotFoundError``)."""

    def __init__(self, message: str):
        # FileNotFoundError's (errno, strerror) signature is not used here.
        ValueError.__init__(self, message)

    def __str__(self) -> str:  # OSError.__str__ would format errno/strerror
        return str(self.args[0]) if self.args else ""


def read_bytes(path, what: str = "file", limit: int | None = None, text: bool = True) -> bytes:
    """Read a whole file, at most ``limit`` bytes (default ``MAX_TEXT_BYTES``).

    A regular file larger than the limit is refused before reading; a device or pipe
    (e.g. /dev/zero) is read in chunks and refused as soon as it passes the limit, so
    memory stays bounded. ``text``: a first chunk holding NUL bytes is refused at once
    (a text format never contains them). Raises MissingFileError / FileFormatError.
    """
    path = os.fspath(path)
    limit = MAX_TEXT_BYTES if limit is None else int(limit)
    if not os.path.exists(path):
        raise MissingFileError(f"{what} '{path}' does not exist")
    if os.path.isdir(path):
        raise FileFormatError(f"{what} '{path}' is a directory, not a file")
    too_big = (f"{what} '{path}' is larger than {_size_text(limit)}, the most read from one "
               "file (is it the right file?)")
    try:
        with open(path, "rb") as fh:
            st = os.fstat(fh.fileno())
            if _stat.S_ISREG(st.st_mode):
                if st.st_size > limit:
                    raise FileFormatError(too_big)
                # read what fstat says (+1): fh.read(limit + 1) would reserve limit bytes first
                want = st.st_size + 1
                data = fh.read(want)
                if len(data) == want:            # it grew since: the rest, still bounded
                    data += fh.read(limit + 1 - want)
                if len(data) > limit:
                    raise FileFormatError(too_big)
            else:
                chunks, total = [], 0
                while True:
                    block = fh.read(min(_CHUNK, limit + 1 - total))
                    if not block:
                        break
                    if text and not chunks and b"\0" in block:
                        raise FileFormatError(f"{what} '{path}' is not a text file "
                                              "(it contains NUL bytes)")
                    chunks.append(block)
                    total += len(block)
                    if total > limit:
                        raise FileFormatError(too_big)
                data = b"".join(chunks)
                del chunks
    except OSError as exc:
        raise FileFormatError(f"cannot read {what} '{path}': {exc.strerror or exc}") from None
    if text and data.find(b"\0", 0, _CHUNK) >= 0:
        raise FileFormatError(f"{what} '{path}' is not a text file (it contains NUL bytes)")
    return data


def read_text(path, what: str = "file", limit: int | None = None) -> str:
    """Read a whole text file (UTF-8, BOM stripped, ``\\r\\n``/``\\r`` -> ``\\n``), at most
    ``limit`` bytes (see ``read_bytes``).

    Raises MissingFileError / FileFormatError with a clear message.
    """
    return decode_text(read_bytes(path, what, limit))


def decode_text(data: bytes) -> str:
    """Bytes of a text file -> str (UTF-8 or Latin-1, BOM stripped, newlines normalised)."""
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
    if not (text[:1].strip() or text[-1:].strip() or text.strip()):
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
