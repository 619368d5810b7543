"""Never lose the artist's work (issue 10, Blender side): what the add-on owns, and the checks made
before any work.

* **Shape keys.** ``ShapeKey`` is not an ID (no custom properties, 4.2 to 5.x), so the add-on's
  keys are listed on their ``Key`` datablock: ``key["deformation_transfer_keys"] = {name: mark}``
  of the coordinates it wrote (:func:`coordinate_digest`; marks saved by earlier releases,
  ``[sum, weighted mean]``, still verify by their own rule). A key is the add-on's only when its
  name is listed *and* its coordinates still give that mark: a user key of the same name, a key
  the user renamed into the list or sculpted since, is the user's and is never touched.
* **Modifier.** The Mesh Cache modifier is recognised by its ``persistent_uid`` (4.2+), stored on
  the object as ``obj["deformation_transfer_modifier"]``: a user modifier named "DT Point Cache"
  (any type) is never the add-on's, and renaming the add-on's modifier keeps it the add-on's.
* **Linked data.** Outputs go only onto data that is saved with this .blend.
* **Sizes, transforms, paths** are checked before reading or solving.
"""
from __future__ import annotations

import errno
import os
import re

import numpy as np

from .errors import BlenderInputError

KEYS_PROP = "deformation_transfer_keys"
MODIFIER_PROP = "deformation_transfer_modifier"

#: shape-key output is refused above this many frames or this estimated memory (use the point cache)
MAX_SHAPE_KEY_FRAMES = 2000
MAX_SHAPE_KEY_BYTES = 2 * 1024 ** 3
#: bytes per vertex and frame of a shape-key transfer: the key in Blender (float32 xyz) and the
#: float64 source/result arrays the job holds
SHAPE_KEY_BYTES_PER_VERTEX_FRAME = 3 * 4 + 2 * 3 * 8


# ------------------------------------------------------------------------------------ shape keys
#: words (8 bytes: two float32 coordinates) per block of :func:`coordinate_digest` (a 256 KB
#: scratch block stays in the CPU cache whatever the mesh size)
DIGEST_WORDS = 32768
_MASK64 = (1 << 64) - 1
_WEIGHTS = {}  # block size -> the read-only weights 1..size (uint64)


def _mix64(z: int) -> int:
    """A bijective 64-bit mixer (the splitmix64 finaliser): nearby sums give unrelated digests."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def coordinate_digest(co) -> float:
    """The mark of a shape key's float32 coordinates ``co`` (any shape, ``3 n`` values): an integer
    in ``[0, 2**53)`` (exact as a float64, so it survives the .blend's ID properties).

    The coordinates' bytes are read as little-endian 64-bit words ``v_j`` (two coordinates each;
    an odd last one padded with zeros), and ``s1 = sum(v_j)``, ``s2 = sum((j + 1) v_j)`` (both mod
    2**64) are mixed with the count into 53 bits. Integer sums do not depend on the order of the
    additions, so the digest is the same bit for bit on every machine, numpy version and block
    size (float sums are not), and any change of the bytes, down to one bit of one coordinate, makes
    another digest but for a chance of about 2**-53. Block by block of :data:`DIGEST_WORDS` words
    (no temporary of the key's size): ~2 ns a vertex, the same at 20,000 as at 700,000 vertices."""
    u = np.ascontiguousarray(co, dtype="<f4").reshape(-1).view("<u4")  # (no copy on little-endian machines)
    n = len(u)
    tail = int(u[-1]) if n % 2 else None
    words = u[:n - n % 2].view("<u8")
    size = DIGEST_WORDS
    w = _WEIGHTS.get(size)
    if w is None:
        w = _WEIGHTS[size] = np.arange(1, size + 1, dtype=np.uint64)
        w.flags.writeable = False
    prod = np.empty(min(size, len(words)), dtype=np.uint64)
    s1 = s2 = 0
    for a in range(0, len(words), size):
        v = words[a:a + size]
        m = len(v)
        c1 = int(v.sum())  # (uint64 arithmetic wraps mod 2**64: exact for these sums)
        np.multiply(v, w[:m], out=prod[:m])
        # sum((a + l) v_l) over the block's local l = 1..m
        s2 = (s2 + int(prod[:m].sum()) + a * c1) & _MASK64
        s1 = (s1 + c1) & _MASK64
    if tail is not None:  # the odd last coordinate: word len(words), high half zero
        s1 = (s1 + tail) & _MASK64
        s2 = (s2 + (len(words) + 1) * tail) & _MASK64
    return float(_mix64(s1 ^ _mix64(s2 ^ _mix64(n))) >> 11)


def coordinate_mark(co) -> list:
    """The mark this release writes for a key of float32 coordinates ``co``: ``[nan, digest]``
    (:func:`coordinate_digest`). The NaN tells it from the marks of earlier releases (``[sum,
    weighted mean]``, always finite), and an earlier release comparing its checksum with it never
    finds a match: it keeps such a key as the user's rather than replace it."""
    return [float("nan"), coordinate_digest(co)]


def mark_matches(co, mark, work=None) -> bool:
    """Whether float32 coordinates ``co`` still give ``mark`` (this release's :func:`coordinate_mark`
    exactly, or an earlier release's ``[sum, weighted mean]`` by its own rule, to 1e-12);
    ``work``: a :class:`ChecksumWork` for the earlier rule (else one is made)."""
    mark = [float(x) for x in mark]
    if len(mark) == 2 and np.isnan(mark[0]):
        return coordinate_digest(co) == mark[1]
    if len(mark) != 2 or not np.all(np.isfinite(mark)):
        return False
    return bool(np.allclose(float32_checksum(co, work), mark, rtol=1e-12, atol=1e-12))


class ChecksumWork:
    """Scratch arrays for the checksums of earlier releases' marks, for many keys of ``n``
    coordinates each (one float64 buffer, the weights ``1..n``): a key's checksum then allocates
    nothing, and on a big mesh (700,000 vertices: 17 MB per array) no fresh memory is touched per key."""

    def __init__(self, n_coordinates: int):
        n = int(n_coordinates)
        self.scratch = np.empty(n, dtype=np.float64)
        self.weights = np.arange(1, n + 1, dtype=np.float64)


def key_coordinates(kb, out=None) -> np.ndarray:
    """A shape key's coordinates ``(3 n,)`` float32, into ``out`` when given (reused across keys)."""
    n = len(kb.data) * 3
    if out is None or len(out) != n:
        out = np.empty(n, dtype=np.float32)
    getattr(kb, "points", kb.data).foreach_get("co", out)  # ``points``: the fast path (4.1+)
    return out


def key_checksum(kb, work=None) -> list:
    """Earlier releases' mark of a shape key: ``[sum, index-weighted mean]`` of its float32
    coordinates (float64 arithmetic); ``work``: a :class:`ChecksumWork` for this key's size."""
    return float32_checksum(key_coordinates(kb), work)


def float32_checksum(co, work=None) -> list:
    """Earlier releases' mark (:func:`key_checksum`) of float32 coordinates already in hand; what
    their marks are verified by.

    The same float64 sums as ``c = co.astype(float64); [c.sum(), (c * arange(1, n + 1)).sum() / n]``
    (bit for bit: the marks of files written before stay valid), without temporaries."""
    c = np.asarray(co, dtype=np.float32).ravel()
    n = len(c)
    if work is None or len(work.scratch) != n:
        work = ChecksumWork(n)
    s = work.scratch
    np.copyto(s, c)
    total = float(s.sum())
    np.multiply(s, work.weights, out=s)
    return [total, float(s.sum()) / max(n, 1)]


def _owned_table(key) -> dict:
    if key is None or KEYS_PROP not in key.keys():
        return {}
    table = key[KEYS_PROP]
    return {k: [float(x) for x in table[k]] for k in table.keys()}


LEGACY_NAME = re.compile(r"DT \d{4,}$")


def legacy_keys(key) -> list:
    """Keys written by versions before the mark (their Key has no list at all), adopted only when
    the key's value F-curve is exactly what those versions wrote: in the group "DT", three
    constant keyframes (f-1, 0), (f, 1), (f+1, 0). A user key of a similar name (no such curve)
    is never adopted."""
    from . import animation
    container = animation.fcurve_collection(key, 'KEY', create=False)
    if container is None:
        return []
    curves = {}
    for fc in container.fcurves:
        curves.setdefault(fc.data_path, []).append(fc)
    out = []
    for kb in key.key_blocks:
        if kb == key.reference_key or not LEGACY_NAME.match(kb.name):
            continue
        fcs = curves.get(f'key_blocks["{kb.name}"].value', [])
        if len(fcs) != 1 or fcs[0].group is None or fcs[0].group.name != "DT":
            continue
        kp = fcs[0].keyframe_points
        if len(kp) != 3:
            continue
        co = np.empty(6, dtype=np.float32)
        kp.foreach_get("co", co)
        x, y = co[0::2], co[1::2]
        if (np.array_equal(np.diff(x), [1.0, 1.0]) and np.array_equal(y, [0.0, 1.0, 0.0])
                and all(p.interpolation == 'CONSTANT' for p in kp)):
            out.append(kb)
    return out


def owned_keys(obj) -> list:
    """The shape keys of ``obj`` that the add-on wrote and nobody changed since (list of ShapeKey)."""
    key = obj.data.shape_keys
    table = _owned_table(key)
    if not table:
        return legacy_keys(key) if key is not None and KEYS_PROP not in key.keys() else []
    out = []
    read = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)  # one buffer for every key
    work = None  # (earlier releases' marks only: their float64 scratch)
    for kb in key.key_blocks:
        want = table.get(kb.name)
        if want is None or kb == key.reference_key:
            continue
        co = key_coordinates(kb, read)
        if work is None and not (len(want) == 2 and np.isnan(want[0])):
            work = ChecksumWork(len(co))
        if mark_matches(co, want, work):
            out.append(kb)
    return out


def mark_keys(key, kbs, written=None, marks=None):
    """Record ``kbs`` (just written by the add-on) as owned (:func:`coordinate_mark`), forgetting
    names no longer present. ``written``: the float32 coordinates written into each, or ``marks``:
    their :func:`coordinate_mark` already made (either saves reading the keys back)."""
    table = {k: v for k, v in _owned_table(key).items() if k in key.key_blocks}
    for i, kb in enumerate(kbs):
        if marks is not None:
            table[kb.name] = list(marks[i])
        else:
            table[kb.name] = coordinate_mark(written[i] if written is not None else key_coordinates(kb))
    key[KEYS_PROP] = table


def forget_keys(key, names):
    if key is None or KEYS_PROP not in key.keys():
        return
    table = {k: v for k, v in _owned_table(key).items() if k not in set(names) and k in key.key_blocks}
    if table:
        key[KEYS_PROP] = table
    else:
        del key[KEYS_PROP]


# ------------------------------------------------------------------------------------- modifier
SCENE_MODIFIERS_PROP = "deformation_transfer_modifiers"


def _modifier_sign(mod) -> str:
    # the modifiers of a library override get new uids on reload: the cache file the add-on wrote
    return f"MESH_CACHE:{mod.filepath}"


def owned_modifier(obj, type_='MESH_CACHE'):
    """The add-on's Mesh Cache modifier on ``obj`` (found by its persistent uid), or None.

    The uid is stored on the object; a library override drops that property and renews the uids on
    reload, so for overrides the scenes showing the object also list the cache files of the Mesh
    Cache modifiers the add-on set up (``"MESH_CACHE:<file path>"``)."""
    uid = obj.get(MODIFIER_PROP)
    if uid is not None:
        for m in obj.modifiers:
            if m.persistent_uid == int(uid) and m.type == type_:
                return m
    signs = set()
    for scene in obj.users_scene:
        if SCENE_MODIFIERS_PROP in scene.keys():
            signs.update(str(v) for v in scene[SCENE_MODIFIERS_PROP])
    if signs:
        for m in obj.modifiers:
            if m.type == type_ and _modifier_sign(m) in signs:
                return m
    return None


def mark_modifier(obj, mod):
    """Mark ``mod`` (set up completely, its file path included) as the add-on's."""
    obj[MODIFIER_PROP] = int(mod.persistent_uid)
    if obj.override_library is None:
        return
    for scene in obj.users_scene:
        old = [str(v) for v in scene.get(SCENE_MODIFIERS_PROP, [])]
        scene[SCENE_MODIFIERS_PROP] = sorted(set(old) | {_modifier_sign(mod)})


def forget_modifier(obj):
    if MODIFIER_PROP in obj.keys():
        del obj[MODIFIER_PROP]


# ----------------------------------------------------------------------------------- linked data
def _library_name(idb):
    lib = idb.library
    return os.path.basename(lib.filepath) if lib is not None and lib.filepath else "a library"


def check_output_object(obj, output: str, role: str = "target"):
    """Refuse writing ``output`` ('SHAPE_KEYS', 'POINT_CACHE', 'MESH_DATA' for mesh attributes, or
    'ANY' for Fit) onto linked data.

    A linked object is never written (its changes are not saved). A library override keeps added
    modifiers, but its mesh stays linked and shape keys added to it are lost on reload: shape-key
    output needs a local mesh, point-cache output works on an override.
    """
    if obj is None:
        return
    if obj.library is not None:
        raise BlenderInputError(
            f"The {role} '{obj.name}' is linked from {_library_name(obj)} and cannot be changed: make it "
            "local (Object > Relations > Make Local) or use a library override")
    if output in ('SHAPE_KEYS', 'MESH_DATA'):
        mesh = obj.data
        if mesh.library is not None or mesh.override_library is not None:
            how = "library override" if obj.override_library is not None else "object"
            what = ("shape keys on it are not saved; use Point cache output, or make" if output == 'SHAPE_KEYS'
                    else "what is written on it (colours) is not saved; make")
            raise BlenderInputError(
                f"The {role} '{obj.name}' is a {how} whose mesh '{mesh.name}' is linked from "
                f"{_library_name(mesh)}: {what} the mesh local (Object > Relations > Make Local > "
                "Object and Data)")


# ------------------------------------------------------------------------------------ transforms
def check_transform(obj, role: str):
    """Refuse an object whose matrix cannot be inverted (a zero scale), before any work."""
    M = np.array([list(r) for r in obj.matrix_world], dtype=np.float64)[:3, :3]
    col = np.linalg.norm(M, axis=0)
    det = abs(float(np.linalg.det(M)))
    if not np.all(np.isfinite(M)) or col.min() <= 0 or det <= 1e-12 * float(np.prod(col)) or det == 0.0:
        scale = ", ".join(f"{s:g}" for s in obj.scale)
        raise BlenderInputError(
            f"The {role} '{obj.name}' has a degenerate object transform (scale ({scale}) or a parent "
            "flattens it): give it a non-zero scale on every axis")


def float32_offset_warning(obj, local_vertices) -> str:
    """A warning when ``obj``'s local vertices ``(n, 3)`` lie so far from its origin (compared with
    the mesh's size) that float32 storage (PC2, shape keys) loses visible precision; '' otherwise.
    The point cache stores local coordinates, so an *object* offset costs nothing; only a mesh
    modelled far from its own origin does."""
    V = np.asarray(local_vertices, dtype=np.float64)
    if not len(V):
        return ""
    from ..solver.mesh import bounding_box_diagonal
    size = bounding_box_diagonal(V)
    far = float(np.abs(V).max())
    err = far * 2.0 ** -24
    if size <= 0 or err <= 1e-5 * size:
        return ""
    return (f"'{obj.name}''s vertices lie up to {far:.3g} from its origin: the point cache stores float32, "
            f"about {err:.2g} ({100 * err / size:.2g} % of the mesh size) of precision is lost; set the origin "
            "near the mesh (Object > Set Origin > Origin to Geometry) and transfer again")


# ------------------------------------------------------------------------------------------ size
def check_shape_key_size(n_frames: int, n_vertices: int):
    """Refuse shape-key output that would not fit, with the estimate and the alternative."""
    need = int(n_frames) * int(n_vertices) * SHAPE_KEY_BYTES_PER_VERTEX_FRAME
    if n_frames > MAX_SHAPE_KEY_FRAMES or need > MAX_SHAPE_KEY_BYTES:
        raise BlenderInputError(
            f"Shape-key output of {n_frames} frames x {n_vertices} vertices would need about "
            f"{need / 1e9:.1f} GB (limit {MAX_SHAPE_KEY_FRAMES} frames or {MAX_SHAPE_KEY_BYTES / 1e9:.1f} GB): "
            "use Point cache output, which streams the frames to a file, or a shorter frame range")


# ----------------------------------------------------------------------------------------- paths
def check_writable_file(path: str, what: str = "point cache"):
    """Refuse a file path that cannot be written, before any work: a bad name, a folder in its
    place, a file where a folder should be, or a folder without write access."""
    if "\0" in path:
        raise BlenderInputError(f"Cannot write the {what}: its path contains a NUL character")
    name = os.path.basename(path)
    if not name or name in (".", ".."):
        raise BlenderInputError(f"Cannot write the {what} to '{path}': it needs a file name")
    for part in path.split(os.sep):
        if len(os.fsencode(part)) > 255:
            raise BlenderInputError(f"Cannot write the {what} to '{path}': the name '{part[:40]}...' is "
                                    "longer than 255 bytes")
    if os.path.isdir(path):
        raise BlenderInputError(f"Cannot write the {what} to '{path}': it is a folder")
    folder = os.path.dirname(os.path.abspath(path))
    probe = folder
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        raise BlenderInputError(f"Cannot write the {what} to '{path}': '{probe}' is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise BlenderInputError(f"Cannot write the {what} to '{path}': no write permission in '{probe}'")


def os_error_message(exc: OSError, path: str, what: str = "point cache") -> str:
    """One line for an OSError met while writing ``path`` (no traceback text)."""
    if exc.errno == errno.ENOSPC:
        why = "the disk is full"
    elif exc.errno in (errno.EACCES, errno.EPERM):
        why = "permission denied"
    else:
        why = exc.strerror or type(exc).__name__
    return f"Cannot write the {what} to '{path}': {why}; nothing was changed"
