"""Wavefront OBJ read/write with the vertex order preserved exactly (no bpy).

Only ``v`` lines define vertices, in file order, so vertex ``i`` of the returned
array is the ``i``-th ``v`` line (0-based); Blender's OBJ exporter writes a mesh's
vertices in its vertex-index order, so indices match the Blender mesh.  ``f`` lines
define polygons; ``vt``/``vn``/``l``/``p``/``o``/``g``/``s``/``usemtl``/``mtllib``
and comments are ignored (several objects in one file are merged).  Face corners may
be written ``7``, ``7/1``, ``7//3`` or ``7/1/3``; indices are 1-based, negative
indices count back from the last vertex defined so far.

Triangulation for the computation is a *fan* from each polygon's first corner:
``(c0, c_j, c_j+1)`` for ``j = 1 .. n-2``.  For triangles and quads this is exactly
what Blender's loop triangles give (quads are split along the corner-0/corner-2
diagonal); n-gons with more than four corners may be split differently from
Blender's ear clipping (the output always keeps the original polygons, so this only
affects which triangles carry the deformation).

Parsing is vectorised (``_numbers``: the v lines and f lines found as runs by byte searches,
numbers and corners read in blocks on a few threads, at a few hundred MB/s); a slow per-line
path is only taken to locate an error or for unusual layouts (``v x y z w`` / vertex colours,
mixed corner forms, indented lines).

Units: coordinates are whatever the file holds (Blender writes metres); arrays are
float64 ``(n, 3)`` and int64 indices.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field

import numpy as np

from ._common import (FileFormatError, atomic_write, decode_text, fromstring_checked,
                      read_bytes)
from ._numbers import parse_decimals, parse_face_corners, parse_together

__all__ = ["ObjMesh", "read_obj", "read_obj_pose", "write_obj", "obj_faces_text", "triangulate_fan",
           "normalize_polygons",
           "FileFormatError"]

_V = ("v ", "v\t")
_F = ("f ", "f\t")


@dataclass
class ObjMesh:
    """A polygon mesh read from an OBJ file.

    vertices     (n, 3) float64, in ``v``-line order
    loop_start   (P,) int64  first corner of each polygon in ``corner_verts``
    loop_total   (P,) int64  number of corners of each polygon (>= 3)
    corner_verts (L,) int64  0-based vertex index of each corner
    triangles    (m, 3) int64  fan triangulation of the polygons
    tri_to_poly  (m,) int64  polygon each triangle comes from
    path         the file it was read from (or None)
    face_digest  SHA-256 of the file's 'f' lines as read (None: not known), which lets
                 ``read_obj_pose`` recognise a pose's unchanged faces without parsing them
    """

    vertices: np.ndarray
    loop_start: np.ndarray
    loop_total: np.ndarray
    corner_verts: np.ndarray
    triangles: np.ndarray
    tri_to_poly: np.ndarray
    path: str | None = field(default=None)
    face_digest: bytes | None = field(default=None, repr=False, compare=False)

    @property
    def polygons(self):
        """``(loop_start, loop_total, corner_verts)`` -- what ``write_obj`` accepts."""
        return self.loop_start, self.loop_total, self.corner_verts

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_polygons(self) -> int:
        return int(self.loop_total.shape[0])

    def same_faces(self, other: "ObjMesh") -> bool:
        """True when ``other`` has exactly the same polygons (same corners, same order)."""
        return (np.array_equal(self.loop_total, other.loop_total)
                and np.array_equal(self.corner_verts, other.corner_verts))


# ----------------------------------------------------------------------------- helpers

def _line_number(lines, prefixes, ordinal: int) -> int:
    """1-based line number of the ``ordinal``-th (0-based) line starting with prefixes."""
    count = -1
    for i, line in enumerate(lines):
        if line[:2] in prefixes:
            count += 1
            if count == ordinal:
                return i + 1
    return len(lines)


def _parse_vertices_slow(bodies, lines, where) -> np.ndarray:
    """Per-line vertex parser: accepts extra values (w, colours); locates errors."""
    out = np.empty((len(bodies), 3), dtype=np.float64)
    for k, body in enumerate(bodies):
        toks = body.split()
        try:
            if len(toks) < 3:
                raise ValueError
            out[k] = (float(toks[0]), float(toks[1]), float(toks[2]))
        except ValueError:
            line = _line_number(lines, _V, k)
            raise FileFormatError(
                f"{where}, line {line}: a vertex needs three numbers, got 'v {body.strip()}'"
            ) from None
    return out


def _parse_corners_slow(bodies, lines, where):
    """Per-line face parser (any mix of ``a``, ``a/b``, ``a//c``, ``a/b/c``)."""
    counts = np.empty(len(bodies), dtype=np.int64)
    idx = []
    for k, body in enumerate(bodies):
        toks = body.split()
        counts[k] = len(toks)
        for tok in toks:
            head = tok.split("/", 1)[0]
            try:
                idx.append(int(head))
            except ValueError:
                line = _line_number(lines, _F, k)
                raise FileFormatError(
                    f"{where}, line {line}: bad face corner '{tok}' (expected a vertex index)"
                ) from None
    return counts, np.asarray(idx, dtype=np.int64)


def _parse_corners_fast(bodies):
    """Vectorised face parser; returns (counts, raw 1-based/negative indices) or None."""
    text = "\n".join(bodies)
    if ("\t" in text or "  " in text or " \n" in text or "\n " in text
            or text.startswith(" ") or text.endswith(" ")):
        counts = np.fromiter((len(b.split()) for b in bodies), dtype=np.int64,
                             count=len(bodies))
    else:   # single-space separated (what writers produce): tokens = spaces + 1
        counts = np.fromiter((b.count(" ") for b in bodies), dtype=np.int64,
                             count=len(bodies)) + 1
    n_corners = int(counts.sum())
    stride = 1
    if "/" in text:
        if "//" in text:
            bodies = [b.replace("//", "/") for b in bodies]
        slashes = np.fromiter((b.count("/") for b in bodies), dtype=np.int64,
                              count=len(bodies))
        total = int(slashes.sum())
        if n_corners == 0 or total % n_corners:
            return None
        stride = total // n_corners + 1
        if stride not in (2, 3) or not np.array_equal(slashes, (stride - 1) * counts):
            return None
        text = "\n".join(bodies).replace("/", " ")
    vals = fromstring_checked(text, np.int64)
    if vals is None or vals.size != stride * n_corners:
        return None
    return counts, vals[::stride] if stride > 1 else vals


def triangulate_fan(loop_start, loop_total, corner_verts):
    """Fan-triangulate polygons.

    loop_start, loop_total (P,) int; corner_verts (L,) int.
    Returns ``(F (m,3) int64, tri_to_poly (m,) int64)`` with ``m = sum(loop_total-2)``;
    polygon ``p`` gives triangles ``(c0, c_j, c_j+1)``, ``j = 1..loop_total[p]-2``, in
    polygon order (identical to Blender's loop triangles for triangles and quads).
    """
    ls = np.asarray(loop_start, dtype=np.int64)
    lt = np.asarray(loop_total, dtype=np.int64)
    cv = np.asarray(corner_verts, dtype=np.int64)
    P = lt.shape[0]
    if P and lt.min() == lt.max() and lt[0] in (3, 4) and cv.size == P * lt[0] and (
            np.array_equal(ls, np.arange(0, cv.size, lt[0]))):
        # only triangles, or only quads, stored in order: no fan bookkeeping
        if lt[0] == 3:
            return cv.reshape(P, 3).copy(), np.arange(P, dtype=np.int64)
        q = cv.reshape(P, 4)
        F = np.empty((P, 2, 3), np.int64)
        F[:, :, 0] = q[:, :1]
        F[:, 0, 1:] = q[:, 1:3]
        F[:, 1, 1:] = q[:, 2:4]
        return F.reshape(2 * P, 3), np.repeat(np.arange(P, dtype=np.int64), 2)
    ntri = np.maximum(lt - 2, 0)
    m = int(ntri.sum())
    tri_to_poly = np.repeat(np.arange(lt.shape[0], dtype=np.int64), ntri)
    first = np.cumsum(ntri) - ntri                       # first triangle of each polygon
    j = np.arange(m, dtype=np.int64) - first[tri_to_poly] + 1
    base = ls[tri_to_poly]
    F = np.stack([cv[base], cv[base + j], cv[base + j + 1]], axis=1)
    return F, tri_to_poly


def normalize_polygons(polygons, n_vertices: int | None = None):
    """Bring polygons to contiguous ``(loop_start, loop_total, corner_verts)`` int64 arrays.

    ``polygons`` may be ``(loop_start, loop_total, corner_verts)``, an ``ObjMesh``, an
    ``(m, k)`` integer array (e.g. triangles), or a list of index sequences.  Indices are
    0-based.  Raises FileFormatError for polygons with < 3 corners or (when
    ``n_vertices`` is given) indices out of range.
    """
    if isinstance(polygons, ObjMesh):
        polygons = polygons.polygons
    if isinstance(polygons, tuple) and len(polygons) == 3 and all(
            np.ndim(p) == 1 for p in polygons) and not _looks_like_triangle_list(polygons):
        ls, lt, cv = (np.asarray(p, dtype=np.int64) for p in polygons)
        if ls.shape != lt.shape:
            raise FileFormatError("loop_start and loop_total must have the same length")
        if lt.size and (lt.min() < 3):
            raise FileFormatError("every polygon needs at least 3 corners")
        if lt.size and (ls.min() < 0 or (ls + lt).max() > cv.size):
            raise FileFormatError("loop_start/loop_total point outside corner_verts")
        expected = np.cumsum(lt) - lt
        if not np.array_equal(ls, expected):          # gather into contiguous order
            order = np.repeat(ls - expected, lt) + np.arange(int(lt.sum()), dtype=np.int64)
            cv = cv[order]
            ls = expected
    else:
        arr = None
        if not isinstance(polygons, (list, tuple)) or (
                len(polygons) and np.ndim(polygons[0]) == 1
                and len({len(p) for p in polygons}) == 1):
            arr = np.asarray(polygons, dtype=np.int64)
        if arr is not None and arr.ndim == 2:
            P, k = arr.shape
            if P and k < 3:
                raise FileFormatError("every polygon needs at least 3 corners")
            lt = np.full(P, k, dtype=np.int64)
            cv = arr.reshape(-1)
        elif arr is not None and arr.size == 0:
            lt = np.zeros(0, dtype=np.int64)
            cv = np.zeros(0, dtype=np.int64)
        else:
            lists = [np.asarray(p, dtype=np.int64).reshape(-1) for p in polygons]
            lt = np.array([len(p) for p in lists], dtype=np.int64)
            if lt.size and lt.min() < 3:
                raise FileFormatError("every polygon needs at least 3 corners")
            cv = np.concatenate(lists) if lists else np.zeros(0, dtype=np.int64)
        ls = np.cumsum(lt) - lt
    if n_vertices is not None and cv.size and (cv.min() < 0 or cv.max() >= n_vertices):
        bad = int(cv[(cv < 0) | (cv >= n_vertices)][0])
        raise FileFormatError(
            f"polygon vertex index {bad} is out of range for {n_vertices} vertices")
    return ls, lt, cv


def _looks_like_triangle_list(t) -> bool:
    """A 3-tuple of equal-length 1-D sequences of length 3 is ambiguous; treat a tuple
    whose first two members have the same length as (loop_start, loop_total, ...) only
    when the third is at least as long as their sum would require."""
    try:
        a, b, c = (np.asarray(p) for p in t)
    except Exception:  # pragma: no cover - defensive
        return False
    if a.shape != b.shape:
        return True
    return c.size < int(np.asarray(b, dtype=np.int64).sum()) if b.size else False


# ----------------------------------------------------------------------------- reading

def _lines_bytes(data, buf, starts, ends, lines):
    """The given whole lines, each followed by one newline, in file order, as a (k,) uint8
    array (a view of ``buf`` when they are one run of lines, else a copy; never written to),
    and each line's first offset in it.
    data: the file's bytes; buf: the same as (n,) uint8; starts/ends: (L,) line start and
    end offsets (end exclusive, at the newline); lines: (k,) increasing line ids."""
    n = buf.size
    lens = ends[lines] - starts[lines] + 1                   # with the newline
    brk = np.flatnonzero(np.diff(lines) != 1) + 1
    r0 = np.concatenate([[0], brk])
    r1 = np.concatenate([brk, [lines.size]]) - 1
    if r0.size == 1 and ends[lines[-1]] < n:                 # one run: no copy
        a = int(starts[lines[0]])
        return buf[a:int(ends[lines[-1]]) + 1], starts[lines] - a
    if r0.size <= 256:                                       # a few runs of lines: slices
        mv = memoryview(data)
        out = bytearray().join(mv[int(starts[lines[i]]):int(min(ends[lines[j]] + 1, n))]
                               for i, j in zip(r0.tolist(), r1.tolist()))
        if ends[lines[-1]] >= n:
            out += b"\n"
        arr = np.frombuffer(out, np.uint8)
    else:                                                    # interleaved: one mask
        mark = np.zeros(n + 1, np.int8)
        mark[starts[lines]] += 1
        mark[np.minimum(ends[lines] + 1, n)] -= 1
        arr = buf[np.cumsum(mark[:n], dtype=np.int8).view(bool)]
        if ends[lines[-1]] >= n:
            arr = np.concatenate([arr, [10]]).astype(np.uint8)
    first = np.cumsum(lens) - lens
    return arr, first


_LEAD_V, _LEAD_F = 118, 102      # 'v', 'f'


def _line_table(buf):
    """``(starts, ends, isv, isf)`` of the lines of ``buf`` ((n,) uint8): (L,) each line's first
    offset and its end (exclusive, at its newline), and (L,) bool whether it is a 'v' or an 'f'
    line ('v ' / 'v\\t' ...); None when a line is indented (the per-line reader's layout)."""
    n = buf.size
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], nl + 1])
    ends = np.concatenate([nl, [n]])
    del nl
    long_ = (ends - starts) >= 2
    s2 = np.where(long_, starts, 0)
    c0 = buf[s2]
    if (long_ & ((c0 == 32) | (c0 == 9))).any():
        return None
    c1 = buf[s2 + 1]
    sep = long_ & ((c1 == 32) | (c1 == 9))
    return starts, ends, sep & (c0 == _LEAD_V), sep & (c0 == _LEAD_F)


def _runs_of_lines(data, buf):
    """``((v0, v1), (f0, f1) or None)``: the byte ranges of a file's v lines and of its f lines
    (None: no faces) when each may be one run of lines, the v lines first (found with a few
    byte searches: the v run ends at the first line holding a byte no v line has, 'n' 't' '#',
    or at the first face line; the f run at the end of the last 'f ' line); the lines outside
    both are checked to be neither v nor f lines nor indented.  None for other layouts (the
    lines are then classified one by one).  Whether the runs hold nothing but v lines and f
    lines is for the parsers to check."""
    n = len(data)
    v0 = 0 if data.startswith(b"v ") else data.find(b"\nv ") + 1
    if v0 == 0 and not data.startswith(b"v "):
        return None
    f0 = _first_face_line(data, v0)
    if f0 is None:
        return None
    stop = n if f0 < 0 else f0
    v1 = stop
    before = data.rfind(b"\n", 0, stop - 1) + 1       # the line before the faces (or the end)
    if data[before:before + 2] != b"v ":          # not a v line: the v lines end earlier
        for c in (b"n", b"t", b"#"):             # vn, vt lines, comments
            p = data.find(c, v0, v1)
            if p >= 0:
                v1 = data.rfind(b"\n", v0, p) + 1
    if v1 <= v0:
        return None
    f = None
    outside = [(0, v0), (v1, stop)]
    if f0 >= 0:
        last = max(f0, data.rfind(b"\nf ") + 1)
        f1 = data.find(b"\n", last) + 1 or n
        f = (f0, f1)
        outside.append((f1, n))
    for a, b in outside:
        if b > a:
            table = _line_table(buf[a:b])
            if table is None or table[2].any() or table[3].any():
                return None
    return (v0, v1), f


def _first_face_line(data, start):
    """Offset of the first line of ``data`` from ``start`` (a line start) that starts with
    'f ', -1 when there is none, None when the letter is too common to look for it this way."""
    p = start - 1
    for _ in range(256):
        p = data.find(b"f", p + 1)
        if p < 0:
            return -1
        if (p == start or data[p - 1] == 10) and data[p + 1:p + 2] == b" ":
            return p
    return None


def _whole_lines(buf, a, b):
    """``buf[a:b]`` ending in a newline (a view; a copy with one added at the end of the file)."""
    if b > a and buf[b - 1] == 10:
        return buf[a:b]
    return np.concatenate([buf[a:b], np.array([10], np.uint8)])


def _read_runs(buf, v, f, faces_of):
    """_read_obj_fast of a file whose v lines and f lines are the runs ``v`` and ``f`` (byte
    ranges, see _runs_of_lines); only the vertices V (n, 3) when the f run holds other lines
    too (material groups: 'usemtl' lines between the faces), None when the v run does.  The
    numbers, the faces' hash and (unless ``faces_of``'s hash may spare them) the corners are
    read by the same threads."""
    va = _whole_lines(buf, *v)
    fa = None if f is None else _whole_lines(buf, *f)
    spare = faces_of is not None and faces_of.face_digest is not None and fa is not None
    vals, corners, digest = parse_together(
        decimals=(va, 3, _LEAD_V), corners=None if fa is None or spare else (fa, _LEAD_F),
        also=None if fa is None else (lambda: hashlib.sha256(fa).digest()))
    if vals is None:
        return None
    V = vals.reshape(-1, 3)
    nv = V.shape[0]
    if nv == 0 or not np.isfinite(V).all():
        return None
    if fa is None:
        z = np.zeros(0, np.int64)
        return V, z, z, z, None
    if spare and faces_of.face_digest == digest and faces_of.n_vertices == nv:
        return V, None, None, None, digest
    if spare:
        corners = parse_face_corners(fa, _LEAD_F)
    if corners is None:
        return V
    counts, raw = corners
    return V, counts, raw, (lambda: np.full(counts.size, nv, np.int64)), digest


def _read_obj_fast(data: bytes, faces_of: "ObjMesh | None" = None):
    """Vectorised reader for the common layout (no line continuations, no leading blanks,
    face corners separated by single spaces and all of one form). Returns (V (n,3), counts
    (P,), raw corner indices (L,) as written, v lines before each f line (P,), digest of the
    'f' lines (bytes, None without faces)) or None: the caller then uses the per-line reader,
    which also locates and words every error.  ``faces_of``: an ObjMesh whose ``face_digest``
    the 'f' lines match (and whose vertex count the file has) leaves the faces unparsed:
    counts, raw and v-lines-before are None then (they are that mesh's faces)."""
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if data[:1] in (b" ", b"\t"):
        return None
    buf = np.frombuffer(data, np.uint8)
    n = buf.size
    if n < 2:
        return None
    if b"\\\n" in data if b"\\" in data else False:    # a line continuation
        return None
    runs = _runs_of_lines(data, buf)
    V = None
    if runs is not None:
        got = _read_runs(buf, *runs, faces_of)
        if isinstance(got, tuple):
            return got
        V = got                                  # the vertices, read (or None)
    table = _line_table(buf)
    if table is None:                            # an indented line
        return None
    starts, ends, isv, isf = table
    vl = np.flatnonzero(isv)
    fl = np.flatnonzero(isf)
    nv = vl.size
    if nv == 0:
        return None
    if V is None or V.shape[0] != nv:
        va, vfirst = _lines_bytes(data, buf, starts, ends, vl)
        vals = parse_decimals(va, 3, lead=_LEAD_V)
        del va
        if vals is None:
            return None
        V = vals.reshape(nv, 3)
        if not np.isfinite(V).all():
            return None
    if fl.size == 0:
        z = np.zeros(0, np.int64)
        return V, z, z, z, None
    fa, ffirst = _lines_bytes(data, buf, starts, ends, fl)
    digest = hashlib.sha256(fa).digest()
    if (faces_of is not None and faces_of.face_digest == digest
            and faces_of.n_vertices == nv):
        return V, None, None, None, digest
    def nv_before():                             # v lines before each f line
        return np.cumsum(isv)[fl]
    del buf, starts, ends, isf
    corners = _fast_face_corners(fa, ffirst)
    if corners is None:
        return None
    return (V,) + corners + (nv_before, digest)


def _fast_face_corners(fa, ffirst):
    """(counts (P,), raw corner indices (L,)) of the 'f' lines' bytes ``fa`` (uint8, each line
    starting at ``ffirst`` with its 'f', ending in a newline), or None for a layout the fast
    reader leaves to the per-line one."""
    fast = parse_face_corners(fa, _LEAD_F)
    if fast is not None:
        return fast
    fa = fa.copy()
    # "f" + single-space separated corners: spaces per line = corners; anything else
    # (tabs, double or trailing spaces, an empty face) goes to the per-line reader
    sp_ = fa == 32
    nl_ = fa == 10
    if 9 in fa or (sp_[1:] & (sp_[:-1] | nl_[:-1])).any() or (sp_[:-1] & nl_[1:]).any():
        return None
    counts = np.add.reduceat(sp_, ffirst, dtype=np.int64)
    del sp_, nl_
    fa[ffirst] = 32
    n_corners = int(counts.sum())
    stride = 1
    slash = fa == 47
    if slash.any():
        fb = fa.tobytes()
        if b"//" in fb:
            fb = fb.replace(b"//", b"/")
            fa = np.frombuffer(fb, np.uint8)
            ffirst = np.concatenate([[0], np.flatnonzero(fa == 10)[:-1] + 1])
            slash = fa == 47
        n_slash = int(np.count_nonzero(slash))
        if n_corners == 0 or n_slash % n_corners:
            return None
        stride = n_slash // n_corners + 1
        per_line = np.add.reduceat(slash, ffirst, dtype=np.int64)
        if stride not in (2, 3) or not np.array_equal(per_line, (stride - 1) * counts):
            return None
        fa = fa.copy()
        fa[slash] = 32
    raw = fromstring_checked(fa.tobytes(), np.int64)
    if raw is None or raw.size != stride * n_corners:
        return None
    return counts, (raw[::stride] if stride > 1 else raw)


def read_obj(path, what: str = "OBJ file") -> ObjMesh:
    """Read an OBJ file; vertex order is preserved exactly (see module docstring).

    Returns an ``ObjMesh``.  Raises ``MissingFileError`` (missing file) or
    ``FileFormatError`` (no vertices, malformed line, face index out of range or 0,
    face with fewer than 3 corners, non-finite coordinate) with a one-line message
    naming the file and line.
    """
    path = os.fspath(path)
    data = read_bytes(path, what)
    fast = _read_obj_fast(data)
    if fast is not None:
        mesh = _mesh_if_valid(*fast, path)
        if mesh is not None:
            return mesh
        # an error: the per-line reader below finds its line and words it
    return _read_obj_lines(data, path, f"{what} '{path}'")


def read_obj_pose(path, reference: ObjMesh, what: str = "OBJ file"):
    """The vertices of an OBJ pose of ``reference`` (an ObjMesh), and whether its faces are the
    reference's: ``(V (n, 3) float64, same)``, ``same`` None when the file has no faces, else
    ``reference.same_faces(read_obj(path))``.  Raises what ``read_obj`` raises, with the same
    messages.  Faster than ``read_obj``: 'f' lines byte for byte those the reference was read
    from (its ``face_digest``) are not parsed again (the usual pose: the same exporter, the same
    mesh), nor is the pose triangulated.
    """
    path = os.fspath(path)
    data = read_bytes(path, what)
    fast = _read_obj_fast(data, faces_of=reference)
    if fast is not None:
        V, counts, raw, nv_before, _digest = fast
        if counts is None:
            return V, True
        if counts.size == 0:
            return V, None
        idx = _valid_corners(V.shape[0], counts, raw, nv_before)
        if idx is not None:
            return V, bool(np.array_equal(counts, reference.loop_total)
                           and np.array_equal(idx, reference.corner_verts))
    mesh = _read_obj_lines(data, path, f"{what} '{path}'")
    return mesh.vertices, (reference.same_faces(mesh) if mesh.n_polygons else None)

def _mesh(V, counts, idx, path):
    """The ObjMesh of vertices V (n, 3), polygon sizes counts (P,) and 0-based corners idx (L,)."""
    loop_start = np.cumsum(counts) - counts
    F, tri_to_poly = triangulate_fan(loop_start, counts, idx)
    return ObjMesh(vertices=np.ascontiguousarray(V, dtype=np.float64), loop_start=loop_start,
                   loop_total=counts, corner_verts=idx, triangles=F, tri_to_poly=tri_to_poly, path=path)


def _mesh_if_valid(V, counts, raw, nv_before, digest, path):
    """The fast reader's result as an ObjMesh, or None when a face is invalid (fewer than 3
    corners, an index 0 or out of range): the per-line reader then words the error."""
    positive = bool(raw.size) and raw.min() > 0   # no index relative to the v lines before
    idx = _valid_corners(V.shape[0], counts, raw, nv_before, in_place=True)
    if idx is None:
        return None
    mesh = _mesh(V, counts, idx, path)
    if positive:
        mesh.face_digest = digest
    return mesh


def _valid_corners(nv, counts, raw, nv_before, in_place=False):
    """0-based corners (L,) of raw OBJ indices, or None when a face has fewer than 3 corners or
    an index is 0 or out of range (for ``nv`` vertices); ``nv_before()``: (P,) the v lines
    before each face line (negative indices count back from there).  ``in_place``: ``raw`` (the
    caller's own) may become the answer."""
    if counts.size and counts.min() < 3:
        return None
    if raw.size == 0:
        return raw
    if raw.min() > 0:
        if raw.max() > nv:
            return None
        if in_place and raw.flags.c_contiguous and raw.flags.writeable:
            return np.subtract(raw, 1, out=raw)
        return raw - 1
    idx = raw - 1
    neg = raw < 0
    face_of_corner = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    idx = np.where(neg, nv_before()[face_of_corner] + raw, idx)
    if ((raw == 0) | (idx < 0) | (idx >= nv)).any():
        return None
    return idx


def _read_obj_lines(data, path, where):
    """The per-line reader (any layout); every error names its line."""
    text = decode_text(data)
    del data
    if "\\\n" in text:                      # line continuations
        text = text.replace("\\\n", " ")
    lines = text.split("\n")
    if "\n " in text or "\n\t" in text or text[:1] in (" ", "\t"):
        lines = [ln.lstrip() for ln in lines]
    V = _vertices_of_lines(lines, where)
    fb = [ln[2:] for ln in lines if ln[:2] in _F]
    if fb:
        parsed = _parse_corners_fast(fb)
        if parsed is None:
            parsed = _parse_corners_slow(fb, lines, where)
        counts, raw = parsed
    else:
        counts = np.zeros(0, dtype=np.int64)
        raw = np.zeros(0, dtype=np.int64)
    if counts.size and counts.min() < 3:
        k = int(np.flatnonzero(counts < 3)[0])
        raise FileFormatError(f"{where}, line {_line_number(lines, _F, k)}: "
                              f"a face needs at least 3 corners, got {int(counts[k])}")
    return _mesh(V, counts, _checked_corners(lines, counts, raw, len(V), where), path)


def _vertices_of_lines(lines, where):
    """(n, 3) float64 vertices of the 'v' lines; no vertices or a non-finite one is an error."""
    vb = [ln[2:] for ln in lines if ln[:2] in _V]
    nv = len(vb)
    if nv == 0:
        raise FileFormatError(f"{where} has no vertices ('v' lines)")
    buf = np.frombuffer(("".join(f" {b}\n" for b in vb)).encode("utf-8"), np.uint8)
    vals = parse_decimals(buf, 3)
    if vals is not None:            # three plain numbers a line
        V = vals.reshape(nv, 3)
    else:                           # 'v x y z w', colours, an error: line by line
        V = _parse_vertices_slow(vb, lines, where)
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise FileFormatError(
            f"{where}, line {_line_number(lines, _V, k)}: non-finite vertex coordinate")
    return V


def _checked_corners(lines, counts, raw, nv, where):
    """0-based corner indices (L,) of the raw OBJ indices (negative: relative to the vertices
    before their face line); an index 0 or out of range is an error naming its line."""
    n_faces = counts.size
    face_of_corner = None
    idx = raw - 1
    neg = raw < 0
    if neg.any():
        # vertices defined before each face line (negative indices are relative to it)
        nv_before = np.empty(n_faces, dtype=np.int64)
        nvs = k = 0
        for ln in lines:
            head = ln[:2]
            if head in _V:
                nvs += 1
            elif head in _F:
                nv_before[k] = nvs
                k += 1
        face_of_corner = np.repeat(np.arange(n_faces, dtype=np.int64), counts)
        idx = np.where(neg, nv_before[face_of_corner] + raw, idx)
    bad = (raw == 0) | (idx < 0) | (idx >= nv)
    if bad.any():
        c = int(np.flatnonzero(bad)[0])
        if face_of_corner is None:
            face_of_corner = np.repeat(np.arange(n_faces, dtype=np.int64), counts)
        line = _line_number(lines, _F, int(face_of_corner[c]))
        raise FileFormatError(
            f"{where}, line {line}: face vertex index {int(raw[c])} is out of range "
            f"(the file has {nv} vertices; OBJ indices start at 1)")
    return idx


# ----------------------------------------------------------------------------- writing

def _faces_text(ls, lt, cv) -> str:
    P = lt.shape[0]
    if P == 0:
        return ""
    one = (cv + 1).tolist()
    sizes = np.unique(lt)
    if sizes.size == 1:
        k = int(sizes[0])
        return ("f" + " %d" * k + "\n") * P % tuple(one)
    lines = np.empty(P, dtype=object)
    cv1 = cv + 1
    for k in sizes.tolist():
        polys = np.flatnonzero(lt == k)
        rows = cv1[ls[polys][:, None] + np.arange(k)]
        chunk = ("f" + " %d" * k + "\n") * polys.size % tuple(rows.ravel().tolist())
        lines[polys] = chunk.split("\n")[:-1]
    return "\n".join(lines.tolist()) + "\n"


def obj_faces_text(polygons, n_vertices: int | None = None) -> str:
    """The ``f`` lines ``write_obj`` would write for ``polygons`` (to reuse when writing many
    poses of one mesh: pass it as ``write_obj(..., faces_text=...)``)."""
    return _faces_text(*normalize_polygons(polygons, n_vertices))


def write_obj(path, vertices, polygons=None, header: str | None = None, *,
              faces_text: str | None = None) -> None:
    """Write an OBJ file atomically (temp file + rename).

    vertices (n, 3) finite floats, written with ``%.17g`` so reading back is bit-exact;
    polygons: see ``normalize_polygons`` (0-based indices; None = vertices only).
    ``header``: optional comment text (each line prefixed with ``# ``).
    ``faces_text``: precomputed ``obj_faces_text(polygons)`` used instead of ``polygons``.
    Raises FileFormatError for non-finite coordinates or out-of-range indices.
    """
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise FileFormatError(f"vertices must have shape (n, 3), got {V.shape}")
    if not np.isfinite(V).all():
        raise FileFormatError(f"refusing to write '{os.fspath(path)}': "
                              "non-finite vertex coordinates")
    parts = []
    if header:
        parts.append("".join(f"# {ln}\n" for ln in str(header).splitlines()))
    n = V.shape[0]
    if n:
        parts.append(("v %.17g %.17g %.17g\n" * n) % tuple(V.ravel().tolist()))
    if faces_text is not None:
        parts.append(faces_text)
    elif polygons is not None:
        ls, lt, cv = normalize_polygons(polygons, n)
        parts.append(_faces_text(ls, lt, cv))
    with atomic_write(path, "w") as fh:
        fh.write("".join(parts))
