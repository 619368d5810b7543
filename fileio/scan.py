"""Cheap pre-checks of input files before a long job reads them for real (no bpy).

``count_obj_vertices(path)`` counts an OBJ file's vertices (``v`` lines) with byte searches, without
parsing a number: what a streaming job needs to refuse a pose with the wrong vertex count before
it solves anything.  It follows ``read_obj``'s line rules (BOM, ``\\r\\n``/``\\r`` line ends,
``\\`` line continuations, indented lines), so its count is the count ``read_obj`` finds (exotic
Unicode indentation aside: callers confirm a mismatch with ``read_obj`` before reporting it).
The full read later still validates everything (numbers, faces).
"""
from __future__ import annotations

import os
import re

from ._common import FileFormatError, MissingFileError

__all__ = ["count_obj_vertices"]

_INDENTED_V = re.compile(rb"(?m)^[ \t\f\v]*v[ \t]")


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
    if b"\\\n" in data:
        data = data.replace(b"\\\n", b" ")
    if b"\n " in data or b"\n\t" in data or data[:1] in (b" ", b"\t"):
        return len(_INDENTED_V.findall(data))
    return (data.count(b"\nv ") + data.count(b"\nv\t")
            + (1 if data[:2] in (b"v ", b"v\t") else 0))
