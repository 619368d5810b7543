"""Marker files: the core's reader/writer (fileio/markers.py) with a minimal fallback."""
from __future__ import annotations

import numpy as np

try:
    from ..fileio.markers import read_markers as _read, write_markers as _write
except ImportError:  # pragma: no cover
    _read = _write = None


def read_markers(path, n_source=None, n_target=None) -> np.ndarray:
    """``(K, 2)`` int64 ``(source_vertex, target_vertex)`` from the marker file at ``path``
    (always a path, never marker text)."""
    if _read is not None:
        return np.asarray(_read(path, n_source=n_source, n_target=n_target), dtype=np.int64).reshape(-1, 2)
    rows = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.split("#", 1)[0].replace(",", " ").split()
            if line:
                rows.append([int(x) for x in line])
    if rows and len(rows[0]) == 1:
        rows = rows[1:]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


def write_markers(path, markers, comment=None):
    if _write is not None:
        return _write(path, markers, comment)
    with open(path, "w", encoding="utf-8") as fh:
        if comment:
            fh.write(f"# {comment}\n")
        fh.write(f"{len(markers)}\n")
        for a, b in markers:
            fh.write(f"{int(a)} {int(b)}\n")
