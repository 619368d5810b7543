"""Cheap pre-checks of input files before a long job reads them for real (no bpy).

``count_obj_vertices(path)`` counts an OBJ file's vertices (``v`` lines) from its newlines (one
numpy pass; a regular expression for indented or continued lines), without parsing a number:
what a streaming job needs to refuse a pose with the wrong vertex count before it solves anything.  It follows ``read_obj``'s line rules (BOM, ``\\r\\n``/``\\r`` line ends,
``\\`` line continuations, indented lines), so its count is the count ``read_obj`` finds (exotic
Unicode indentation aside: callers confirm a mismatch with ``read_obj`` before reporting it).
The full read later still validates everything (numbers, faces).
"""
from __future__ import annotations

import os
import re

import numpy as np

from ._common import FileFormatError, MissingFileError

__all__ = ["count_obj_vertices"]

_INDENTED_V = re.compile(rb"(?m)^[ \t\f\v]*v[ \t]")
_BLOCK = 1 << 24


def count_obj_vertices(path, what: str = "OBJ file") -> int:
    """Number of ``v`` lines of the OBJ at ``path`` (what ``read_obj(path).n_vertices`` gives).

    Raises MissingFileError / FileFormatError (directory, unreadable) with ``what`` in the
    message, like ``read_obj``.  Memory: one copy of the file's bytes.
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
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    count = _count_plain(data)
    if count is not None:
        return count
    if b"\\\n" in data:
        data = data.replace(b"\\\n", b" ")
    return len(_INDENTED_V.findall(data))


def _count_plain(data: bytes):
    """The 'v ' / 'v\\t' lines of ``data`` (newlines normalised) from one pass over its newlines
    (numpy, in blocks: bounded memory), or None when a line is indented or continued (the
    caller's regular expression counts those)."""
    buf = np.frombuffer(data, np.uint8)
    n = buf.size
    if n == 0:
        return 0
    nl = np.concatenate([np.flatnonzero(buf[a:a + _BLOCK] == 10) + a
                         for a in range(0, n, _BLOCK)] or [np.zeros(0, np.int64)])
    if nl.size and (buf[nl[nl > 0] - 1] == 92).any():             # '\\' + newline
        return None
    starts = np.concatenate([[0], nl[nl < n - 1] + 1])             # lines with a first byte
    c0 = buf[starts]
    if ((c0 == 32) | (c0 == 9)).any():                             # an indented line
        return None
    head = starts[(c0 == 118) & (starts < n - 1)]
    c1 = buf[head + 1]
    return int(np.count_nonzero((c1 == 32) | (c1 == 9)))
