"""Minimal PNG writer and reader (zlib + struct; no image library).

``write_png`` writes 8-bit grey, RGB or RGBA images; ``read_png`` decodes 8-bit
non-interlaced grey/RGB/RGBA PNGs with any of the five row filters (enough for the files this
project writes and for checking them in tests).
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["write_png", "read_png", "encode_png", "decode_png", "PNGError"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOR_TYPES = {1: 0, 3: 2, 4: 6}      # channels -> PNG colour type
_CHANNELS = {0: 1, 2: 3, 6: 4}


class PNGError(ValueError):
    """Bad image array or unreadable PNG file."""


def _chunk(tag: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + tag + data
            + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))


def _as_uint8(image) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in _COLOR_TYPES or a.shape[0] < 1 or a.shape[1] < 1:
        raise PNGError(f"image must be (h, w), (h, w, 3) or (h, w, 4), got shape {a.shape}")
    if a.dtype != np.uint8:
        a = np.asarray(a, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise PNGError("image contains NaN or infinite values")
        a = np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)  # floats in [0, 1]
    return np.ascontiguousarray(a)


def encode_png(image, level: int = 6) -> bytes:
    """PNG bytes of ``image``: uint8 ``(h, w[, c])`` or floats in [0, 1]; c = 1, 3 or 4."""
    a = _as_uint8(image)
    h, w, c = a.shape
    raw = np.zeros((h, 1 + w * c), dtype=np.uint8)   # filter byte 0 (None) on every row
    raw[:, 1:] = a.reshape(h, w * c)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, _COLOR_TYPES[c], 0, 0, 0)
    return (_SIGNATURE + _chunk(b"IHDR", ihdr)
            + _chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + _chunk(b"IEND", b""))


def write_png(path, image, level: int = 6) -> str:
    """Write ``image`` (see :func:`encode_png`) to ``path``; returns the path."""
    data = encode_png(image, level)
    with open(path, "wb") as fh:
        fh.write(data)
    return str(path)


def _paeth(a, b, c):
    p = a.astype(np.int16) + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)).astype(np.uint8)


def decode_png(data: bytes) -> np.ndarray:
    """Decode PNG bytes to a uint8 array ``(h, w, c)``. Raises PNGError."""
    if data[:8] != _SIGNATURE:
        raise PNGError("not a PNG file (bad signature)")
    pos, header, idat = 8, None, []
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        if zlib.crc32(tag + body) & 0xFFFFFFFF != crc:
            raise PNGError(f"PNG chunk {tag!r} has a bad CRC")
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat.append(body)
        elif tag == b"IEND":
            break
        pos += 12 + length
    if header is None or not idat:
        raise PNGError("PNG file has no IHDR or no IDAT chunk")
    w, h, depth, ctype, _, _, interlace = header
    if depth != 8 or ctype not in _CHANNELS or interlace:
        raise PNGError("only 8-bit non-interlaced grey/RGB/RGBA PNGs are supported")
    c = _CHANNELS[ctype]
    stride = w * c
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8)
    if raw.size != h * (stride + 1):
        raise PNGError("PNG image data has the wrong size")
    raw = raw.reshape(h, stride + 1)
    out = np.zeros((h, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.uint8)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].copy()
        if f == 1 or f == 3 or f == 4:      # Sub / Average / Paeth depend on the left pixel
            for x in range(stride):
                left = line[x - c] if x >= c else 0
                up = prev[x]
                if f == 1:
                    pred = left
                elif f == 3:
                    pred = (int(left) + int(up)) // 2
                else:
                    ul = prev[x - c] if x >= c else 0
                    pred = int(_paeth(np.array(left), np.array(up), np.array(ul)))
                line[x] = (int(line[x]) + int(pred)) & 0xFF
        elif f == 2:
            line = (line.astype(np.uint16) + prev).astype(np.uint8)
        elif f != 0:
            raise PNGError(f"bad PNG row filter {f}")
        out[y] = line
        prev = line
    return out.reshape(h, w, c)


def read_png(path) -> np.ndarray:
    """Read a PNG file (see :func:`decode_png`)."""
    with open(path, "rb") as fh:
        return decode_png(fh.read())
