"""Marker-pair files: ``source_vertex target_vertex`` per line (no bpy).

Format (text, UTF-8):

    # comments start with '#', whole-line or trailing
    3                 <- optional first data line holding only the pair count (checked)
    12 40             <- 0-based source vertex index, 0-based target vertex index
    15, 41            <- comma and/or whitespace separated
    99 7   # nose tip

Blank lines are ignored.  Indices are non-negative integers.  Result: ``(K, 2)``
int64 array of ``(source_vertex, target_vertex)`` rows in file order.
"""
from __future__ import annotations

import os
import re

import numpy as np

from ._common import (MAX_MARKER_BYTES, FileFormatError, MissingFileError, atomic_write,
                      read_text)

__all__ = ["read_markers", "parse_markers", "write_markers", "check_markers",
           "FileFormatError"]

_INT = re.compile(r"[+]?\d+\Z")


def parse_markers(text: str, where: str = "markers", n_source: int | None = None,
                  n_target: int | None = None, allow_empty: bool = False) -> np.ndarray:
    """Parse marker text (see module docstring) into a ``(K, 2)`` int64 array.

    ``n_source``/``n_target``: when given, indices must be below them.  Raises
    FileFormatError with the line number for malformed lines, a wrong pair count,
    an out-of-range index, or (unless ``allow_empty``) no pairs at all.
    """
    if text.startswith("\ufeff"):
        text = text[1:]
    pairs: list[tuple[int, int]] = []
    lines_of: list[int] = []
    declared = None
    declared_line = 0
    for number, raw in enumerate(text.replace("\r\n", "\n").replace("\r", "\n").split("\n"),
                                 start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        toks = [t for t in re.split(r"[\s,]+", line) if t]
        if not all(_INT.match(t) for t in toks):
            raise FileFormatError(f"{where}, line {number}: expected two non-negative "
                                  f"integers 'source_vertex target_vertex', got '{line}'")
        if len(toks) == 1 and declared is None and not pairs:
            declared = int(toks[0])
            declared_line = number
            continue
        if len(toks) != 2:
            raise FileFormatError(f"{where}, line {number}: expected two vertex indices "
                                  f"'source_vertex target_vertex', got {len(toks)} "
                                  f"value(s) '{line}'")
        s, t = int(toks[0]), int(toks[1])
        if n_source is not None and s >= n_source:
            raise FileFormatError(f"{where}, line {number}: source vertex {s} is out of "
                                  f"range (the source mesh has {n_source} vertices)")
        if n_target is not None and t >= n_target:
            raise FileFormatError(f"{where}, line {number}: target vertex {t} is out of "
                                  f"range (the target mesh has {n_target} vertices)")
        pairs.append((s, t))
        lines_of.append(number)
    if declared is not None and declared != len(pairs):
        raise FileFormatError(f"{where}, line {declared_line}: the file declares {declared} "
                              f"pair(s) but holds {len(pairs)}")
    if not pairs and not allow_empty:
        raise FileFormatError(f"{where} holds no marker pairs")
    out = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return out


def read_markers(path, n_source: int | None = None, n_target: int | None = None,
                 allow_empty: bool = False) -> np.ndarray:
    """Read the marker file at ``path`` (a ``str`` or ``os.PathLike``) into a ``(K, 2)``
    int64 array.

    ``path`` is always a path, never marker text (a missing file named ``"12 40"`` is a
    ``MissingFileError``, not one marker pair); to parse text use ``parse_markers``.
    """
    if not isinstance(path, (str, bytes, os.PathLike)):
        raise TypeError(f"read_markers expects a file path, got {type(path).__name__}")
    path = os.fsdecode(os.fspath(path))
    text = read_text(path, "markers file", limit=MAX_MARKER_BYTES)
    return parse_markers(text, f"markers file '{path}'", n_source, n_target, allow_empty)


def check_markers(markers, n_source: int, n_target: int, where: str = "markers") -> np.ndarray:
    """Validate a ``(K, 2)`` marker array against the mesh sizes; returns it as int64."""
    m = np.asarray(markers)
    if m.ndim != 2 or m.shape[1] != 2:
        raise FileFormatError(f"{where}: expected a (K, 2) array of vertex pairs, "
                              f"got shape {m.shape}")
    if m.size and not np.issubdtype(m.dtype, np.integer):
        if not np.array_equal(m, np.round(m)):
            raise FileFormatError(f"{where}: vertex indices must be integers")
    m = m.astype(np.int64)
    for col, n, name in ((0, n_source, "source"), (1, n_target, "target")):
        bad = (m[:, col] < 0) | (m[:, col] >= n)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise FileFormatError(f"{where}, pair {k}: {name} vertex {int(m[k, col])} is out "
                                  f"of range (the {name} mesh has {n} vertices)")
    return m


def write_markers(path, markers, comment: str | None = None) -> None:
    """Write ``(K, 2)`` marker pairs atomically, one ``source target`` pair per line,
    preceded by a comment header (``comment`` lines are added to it)."""
    m = np.asarray(markers)
    if m.ndim != 2 or m.shape[1] != 2:
        raise FileFormatError(f"markers must have shape (K, 2), got {m.shape}")
    m = check_markers(m, np.iinfo(np.int64).max, np.iinfo(np.int64).max)
    head = "# deformation_transfer marker pairs: source_vertex target_vertex (0-based)\n"
    if comment:
        head += "".join(f"# {ln}\n" for ln in str(comment).splitlines())
    body = ("%d %d\n" * m.shape[0]) % tuple(m.ravel().tolist())
    with atomic_write(path, "w") as fh:
        fh.write(head + body)


# Re-exported for callers that catch the missing-file case specifically.
MissingFileError = MissingFileError
