"""Reading a correspondence ``.npz`` in bounded memory, without trusting it (no bpy).

A ``.npz`` is a zip of ``.npy`` members.  ``numpy.load`` decompresses a member as soon as it is
indexed and allocates whatever shape its ``.npy`` header claims, so a small crafted file (a "zip
bomb", or a header claiming 10^12 elements) costs gigabytes before any validation can run.
:func:`read_npz` checks everything that can be checked from the zip directory and the member
headers first:

* at most ``MAX_MEMBERS`` members, each named ``<field>.npy``, stored or deflated;
* the declared uncompressed sizes add up to at most
  ``max(MIN_LIMIT_BYTES, MAX_RATIO * compressed file size)`` (a real correspondence compresses
  by a few times; a bomb by hundreds or thousands);
* each member's ``.npy`` header is a plain (non-object, non-structured) numeric / bool / text
  dtype whose ``shape x itemsize`` is exactly what the zip directory says the member holds.

Only then are the members decompressed (each read into its final array, so the peak memory is
about the declared total).  A member whose data turns out longer or shorter than declared (a
lying directory) is refused by the CRC/length check of :mod:`zipfile`.
"""
from __future__ import annotations

import os
import zipfile

import numpy as np
from numpy.lib import format as npy_format

from .errors import CorrespondenceFileError

__all__ = ["read_npz", "MAX_MEMBERS", "MAX_RATIO", "MIN_LIMIT_BYTES"]

MAX_MEMBERS = 64
MAX_RATIO = 100
MIN_LIMIT_BYTES = 128 << 20     # 128 MiB: any uncompressed total up to this is accepted
_MAX_HEADER = 10_000            # bytes of a .npy header (numpy's own default limit)
_KINDS = "biufcUS"              # bool, numbers, text (from_dict checks each field); never objects/structs


def _fail(path, why):
    raise CorrespondenceFileError(f"cannot read correspondence file {path}: {why}")


def _read_header(fh):
    """(shape, fortran_order, dtype, header bytes) of a .npy stream positioned at its start."""
    version = npy_format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = npy_format.read_array_header_1_0(fh, max_header_size=_MAX_HEADER)
    elif version in ((2, 0), (3, 0)):
        shape, fortran, dtype = npy_format.read_array_header_2_0(fh, max_header_size=_MAX_HEADER)
    else:  # pragma: no cover - read_magic only returns those
        raise CorrespondenceFileError(f"unsupported .npy version {version}")
    return shape, fortran, dtype


def read_npz(path) -> dict:
    """``{field: ndarray}`` of the ``.npz`` at ``path`` (all members), read in bounded memory.

    Raises ``CorrespondenceFileError`` (one line) for a missing/unreadable file, a file that is
    not a zip of plain ``.npy`` arrays, too many members, sizes over the limit (see the module
    docstring) or headers that disagree with the zip directory.  Never unpickles.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise CorrespondenceFileError(f"correspondence file not found: {path}")
    if os.path.isdir(path):
        _fail(path, "it is a directory")
    try:
        size = os.path.getsize(path)
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        _fail(path, "not a .npz (zip) file")
    except OSError as exc:
        _fail(path, exc.strerror or type(exc).__name__)
    with zf:
        infos = zf.infolist()
        _check_directory(path, infos, size)
        out = {}
        try:
            for info in infos:
                out[info.filename[:-4]] = _read_member(path, zf, info)
        except CorrespondenceFileError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
            text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            _fail(path, text[:200])
        except Exception as exc:  # zlib.error and friends
            _fail(path, type(exc).__name__)
    return out


def _check_directory(path, infos, size):
    """The zip directory before any read: plain top-level ``.npy`` members, stored or deflated,
    not encrypted, at most MAX_MEMBERS, their decompressed total within the limit."""
    if not infos:
        _fail(path, "the file holds no arrays")
    if len(infos) > MAX_MEMBERS:
        _fail(path, f"it holds {len(infos)} members (at most {MAX_MEMBERS} expected)")
    limit = max(MIN_LIMIT_BYTES, MAX_RATIO * size)
    total = 0
    for info in infos:
        if not info.filename.endswith(".npy") or "/" in info.filename:
            _fail(path, f"unexpected member '{info.filename[:80]}'")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            _fail(path, f"member '{info.filename[:80]}' uses an unsupported compression")
        if info.flag_bits & 0x1:
            _fail(path, "encrypted members are not supported")
        total += info.file_size
    if total > limit:
        _fail(path, f"its arrays would take {total / 2**20:.0f} MiB once decompressed "
                    f"(the file has {size / 2**20:.1f} MiB; more than {limit / 2**20:.0f} MiB "
                    "is refused: not a correspondence, or a zip bomb)")


def _read_member(path, zf, info):
    """One member's array, its header checked against the directory's size, read in place."""
    key = info.filename[:-4]
    with zf.open(info) as fh:
        shape, fortran, dtype = _read_header(fh)
        if dtype.kind not in _KINDS or dtype.fields is not None or dtype.subdtype:
            _fail(path, f"field '{key}' has an unsupported type {dtype.str}")
        count = 1
        for s in shape:
            count *= int(s)
        need = count * dtype.itemsize
        data_bytes = info.file_size - fh.tell()
        if need != data_bytes:
            _fail(path, f"field '{key}' declares {shape} x {dtype.itemsize} bytes but "
                        f"holds {data_bytes} bytes")
        arr = np.empty(count, dtype=dtype)
        view = memoryview(arr.view(np.uint8)) if need else None
        got = 0
        while got < need:
            n = fh.readinto(view[got:])
            if not n:
                break
            got += n
        if got != need or fh.read(1):
            _fail(path, f"field '{key}' is truncated")
    return arr.reshape(shape, order="F" if fortran else "C")
