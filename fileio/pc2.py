"""PC2 point caches (the format Blender's Mesh Cache modifier reads), no bpy.

Layout (all little-endian), 32-byte header then the samples:

    char[12]  signature  b"POINTCACHE2\\0"
    int32     version    1
    int32     num_points vertices per sample
    float32   start      frame of the first sample
    float32   sample_rate frames between samples (1.0 = one sample per frame)
    int32     num_samples
    float32   xyz[num_samples][num_points][3]

In Blender: Mesh Cache modifier, format "PC2"; sample ``i`` is shown at frame
``start + i * sample_rate`` (with the modifier's own frame settings at their defaults).
Coordinates are stored as float32 (about 7 significant digits).
"""
from __future__ import annotations

import os
import stat
import struct
from typing import NamedTuple

import numpy as np

from ._common import FileFormatError, MissingFileError, atomic_write

__all__ = ["Pc2Header", "read_pc2_header", "read_pc2", "write_pc2", "join_pc2", "pc2_header",
           "Pc2Writer", "FileFormatError"]

SIGNATURE = b"POINTCACHE2\0"
_HEADER = struct.Struct("<12siiffi")
HEADER_SIZE = _HEADER.size  # 32


class Pc2Header(NamedTuple):
    num_points: int
    start: float
    sample_rate: float
    num_samples: int


def _open_check(path):
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MissingFileError(f"point cache '{path}' does not exist")
    if os.path.isdir(path):
        raise FileFormatError(f"point cache '{path}' is a directory, not a file")
    return path


def _parse_header(path, raw: bytes, size: int | None) -> Pc2Header:
    """Validate a header; ``size``: the file's size in bytes (None: not a regular file,
    whose length is checked while reading)."""
    if len(raw) < HEADER_SIZE:
        raise FileFormatError(f"point cache '{path}' is too short to be a PC2 file")
    sig, version, n, start, rate, k = _HEADER.unpack(raw[:HEADER_SIZE])
    if sig != SIGNATURE:
        raise FileFormatError(f"point cache '{path}' is not a PC2 file (bad signature)")
    if version != 1:
        raise FileFormatError(f"point cache '{path}': unsupported PC2 version {version}")
    if n < 0 or k < 0:
        raise FileFormatError(f"point cache '{path}': negative point or sample count")
    if not (np.isfinite(start) and np.isfinite(rate)) or rate <= 0:
        raise FileFormatError(f"point cache '{path}': bad start frame / sample rate "
                              f"({start}, {rate})")
    expected = HEADER_SIZE + 12 * n * k
    if size is not None and size != expected:
        raise FileFormatError(f"point cache '{path}' has {size} bytes but its header "
                              f"({k} samples x {n} points) needs {expected}")
    return Pc2Header(int(n), float(start), float(rate), int(k))


def _regular_size(fh):
    st = os.fstat(fh.fileno())
    return st.st_size if stat.S_ISREG(st.st_mode) else None


def read_pc2_header(path) -> Pc2Header:
    """Read and validate only the header (also checks the file size)."""
    path = _open_check(path)
    with open(path, "rb") as fh:
        raw = fh.read(HEADER_SIZE)
        size = _regular_size(fh)
    return _parse_header(path, raw, size)


def read_pc2(path):
    """Read a PC2 file.

    Returns ``(frames, start, sample_rate)``: frames ``(num_samples, num_points, 3)``
    float32 exactly as stored; start and sample_rate as Python floats. Reads exactly what
    the header announces (a regular file's size is checked first; a device or pipe is
    read no further than that), so memory is bounded by the data itself.
    """
    path = _open_check(path)
    with open(path, "rb") as fh:
        size = _regular_size(fh)
        h = _parse_header(path, fh.read(HEADER_SIZE), size)
        count = 3 * h.num_points * h.num_samples
        frames = np.empty(count, dtype="<f4")
        got = fh.readinto(memoryview(frames).cast("B")) if count else 0
        if got != 4 * count or (size is None and fh.read(1)):
            raise FileFormatError(f"point cache '{path}': its length does not match its "
                                  f"header ({h.num_samples} samples x {h.num_points} points)")
    return frames.reshape(h.num_samples, h.num_points, 3).astype(np.float32, copy=False), \
        h.start, h.sample_rate


_INT32_MAX = 2 ** 31 - 1


def pc2_header(num_points: int, start: float, sample_rate: float, num_samples: int) -> bytes:
    """The 32-byte PC2 header for these values, or FileFormatError when the file would not be
    one ``read_pc2_header`` accepts: start / sample_rate must be finite as float32 (the header
    stores them so; ``1e39`` overflows, ``1e-50`` rounds to 0), sample_rate > 0 after that
    rounding, the frame of the last sample finite, and both counts in int32 range."""
    try:
        n, k = int(num_points), int(num_samples)
        start64, rate64 = float(start), float(sample_rate)
    except (TypeError, ValueError, OverflowError):
        raise FileFormatError(f"bad PC2 header values ({num_points!r}, {start!r}, "
                              f"{sample_rate!r}, {num_samples!r})") from None
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        start32, rate32 = np.float32(start64), np.float32(rate64)
        end32 = np.float32(start32 + np.float32(max(k - 1, 0)) * rate32)
    if not np.isfinite(start64) or not np.isfinite(start32):
        raise FileFormatError(f"PC2 start frame {start!r} is not a finite 32-bit float "
                              f"(the PC2 header stores it in float32: |start| < 3.4e38)")
    if not np.isfinite(rate64) or not np.isfinite(rate32) or not rate32 > 0:
        raise FileFormatError(f"PC2 sample rate {sample_rate!r} must be a positive 32-bit float "
                              "(between 1.2e-38 and 3.4e38 frames per sample)")
    if not np.isfinite(end32):
        raise FileFormatError(f"PC2 frame of the last sample (start {start!r} + {k - 1} x rate "
                              f"{sample_rate!r}) overflows a 32-bit float")
    if not (0 <= n <= _INT32_MAX and 0 <= k <= _INT32_MAX):
        raise FileFormatError(f"PC2 point count {n} / sample count {k} do not fit the header "
                              "(int32)")
    if 12 * n * k > 2 ** 62:
        raise FileFormatError(f"a PC2 file of {k} samples x {n} points is too large")
    return _HEADER.pack(SIGNATURE, 1, n, float(start32), float(rate32), k)


def _as_frames(frames) -> np.ndarray:
    F = np.asarray(frames)
    if F.ndim == 2:
        F = F[None]
    if F.ndim != 3 or F.shape[2] != 3:
        raise FileFormatError(f"point cache frames must have shape (k, n, 3), got {F.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        F32 = F.astype("<f4")
    if not np.isfinite(F32).all():
        raise FileFormatError("refusing to write a point cache with non-finite coordinates "
                              "(or values too large for float32)")
    return F32


def write_pc2(path, frames, start: float = 0.0, sample_rate: float = 1.0) -> None:
    """Write ``frames`` ((k, n, 3) or (n, 3), any float type; stored as float32) to a PC2
    file atomically.  ``start``: frame of the first sample; ``sample_rate``: frames
    between samples (> 0)."""
    F = _as_frames(frames)
    k, n, _ = F.shape
    header = pc2_header(n, start, sample_rate, k)
    with atomic_write(path, "wb") as fh:
        fh.write(header)
        fh.write(np.ascontiguousarray(F).tobytes())


def join_pc2(out, inputs, tolerance: float = 1e-4) -> Pc2Header:
    """Join PC2 chunks (e.g. farm chunks) into one file, in frame order.

    ``inputs``: paths in any order; they are sorted by start frame.  All chunks must
    have the same point count and sample rate, and each must start exactly where the
    previous one ends (``start_i + num_samples_i * rate``, within ``tolerance`` frames):
    gaps and overlaps are errors.  Everything is checked before ``out`` is written
    (atomically).  Returns the header of the joined file.
    """
    paths = [os.fspath(p) for p in inputs]
    if not paths:
        raise FileFormatError("join-pc2 needs at least one input point cache")
    out_abs = os.path.abspath(os.fspath(out))
    if any(os.path.abspath(p) == out_abs for p in paths):
        raise FileFormatError(f"output '{os.fspath(out)}' is also one of the inputs")
    headers = [read_pc2_header(p) for p in paths]
    order = sorted(range(len(paths)), key=lambda i: headers[i].start)
    first = headers[order[0]]
    for i in order:
        h = headers[i]
        if h.num_points != first.num_points:
            raise FileFormatError(f"point cache '{paths[i]}' has {h.num_points} points, "
                                  f"'{paths[order[0]]}' has {first.num_points}")
        if abs(h.sample_rate - first.sample_rate) > 1e-6 * max(1.0, abs(first.sample_rate)):
            raise FileFormatError(f"point cache '{paths[i]}' has sample rate "
                                  f"{h.sample_rate}, '{paths[order[0]]}' has "
                                  f"{first.sample_rate}")
    for a, b in zip(order, order[1:]):
        ha, hb = headers[a], headers[b]
        end = ha.start + ha.num_samples * ha.sample_rate
        if abs(hb.start - end) > tolerance:
            kind = "a gap" if hb.start > end else "an overlap"
            raise FileFormatError(
                f"point caches '{paths[a]}' (frames {ha.start:g}..{end - ha.sample_rate:g}) "
                f"and '{paths[b]}' (from frame {hb.start:g}) leave {kind}")
    total = sum(h.num_samples for h in headers)
    header = pc2_header(first.num_points, first.start, first.sample_rate, total)
    with atomic_write(out, "wb") as fh:
        fh.write(header)
        for i in order:
            with open(paths[i], "rb") as src:
                src.seek(HEADER_SIZE)
                while True:
                    block = src.read(1 << 24)
                    if not block:
                        break
                    fh.write(block)
    return Pc2Header(first.num_points, first.start, first.sample_rate, total)


class Pc2Writer:
    """Write a PC2 file sample batch by sample batch (bounded memory for long shots).

    ``Pc2Writer(path, num_points, num_samples, start, sample_rate)`` validates the header (see
    ``pc2_header``) before opening ``path``; ``write(frames)`` appends ``(kb, n, 3)`` (or
    ``(n, 3)``) samples as float32; ``close()`` checks that exactly ``num_samples`` were written.
    It writes ``path`` itself (no temporary: callers stage it, e.g. ``cli.StagedOutputs``); use
    it as a context manager, which closes the file on error without further writes.
    """

    def __init__(self, path, num_points: int, num_samples: int, start: float = 0.0,
                 sample_rate: float = 1.0):
        self.header = pc2_header(num_points, start, sample_rate, num_samples)
        self.path = os.fspath(path)
        self.num_points, self.num_samples = int(num_points), int(num_samples)
        self.written = 0
        self._fh = open(self.path, "wb")
        try:
            self._fh.write(self.header)
        except BaseException:
            self._abort()
            raise

    def write(self, frames) -> None:
        F = _as_frames(frames)
        if F.shape[1] != self.num_points:
            raise FileFormatError(f"point cache '{self.path}': a sample has {F.shape[1]} points, "
                                  f"the header says {self.num_points}")
        if self.written + F.shape[0] > self.num_samples:
            raise FileFormatError(f"point cache '{self.path}': more samples than the "
                                  f"{self.num_samples} declared")
        try:
            self._fh.write(np.ascontiguousarray(F).tobytes())
        except BaseException:
            self._abort()
            raise
        self.written += F.shape[0]

    def close(self) -> None:
        if self._fh is None:
            return
        if self.written != self.num_samples:
            self._abort()
            raise FileFormatError(f"point cache '{self.path}': {self.written} samples written, "
                                  f"the header says {self.num_samples}")
        fh, self._fh = self._fh, None
        fh.close()

    def _abort(self) -> None:
        """Close without flushing what is buffered (the file is incomplete and will be removed)."""
        fh, self._fh = self._fh, None
        if fh is not None:
            try:
                fh.close()        # closes the descriptor even when the final flush fails
            except (OSError, ValueError):
                pass              # the buffered rest could not be written either (disk full)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self._abort()
        return False
