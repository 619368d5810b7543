"""Point-cache output: a PC2 file (``fileio.pc2``) plus a Mesh Cache modifier that plays it.

Positions are in the object's local space (that is what the Mesh Cache modifier replaces).
"""
from __future__ import annotations

import os
import time

import numpy as np

from ..fileio import pc2
from . import safety
from .errors import BlenderInputError

MODIFIER_NAME = "DT Point Cache"


def path_property_options() -> dict:
    """Keyword arguments for a FILE_PATH ``StringProperty`` that accepts '//' paths.

    Blender 4.5+/5.0 warns when a '//' path is assigned to a path property that does not declare
    ``PATH_SUPPORTS_BLEND_RELATIVE``; older versions (4.3) reject that option at registration
    ("enum identifier not found"), so it is passed only where the property RNA knows it.
    """
    import bpy
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties:
        return {"options": {'PATH_SUPPORTS_BLEND_RELATIVE'}}
    return {}


# Modifier types that move vertices: on a transfer target they deform the transferred poses again.
DEFORMING_MODIFIERS = frozenset({
    'ARMATURE', 'CAST', 'CURVE', 'DISPLACE', 'HOOK', 'LAPLACIANDEFORM', 'LATTICE', 'MESH_DEFORM',
    'SHRINKWRAP', 'SIMPLE_DEFORM', 'SMOOTH', 'CORRECTIVE_SMOOTH', 'LAPLACIANSMOOTH', 'SURFACE_DEFORM',
    'WARP', 'WAVE', 'MESH_CACHE', 'MESH_SEQUENCE_CACHE', 'NODES', 'CLOTH', 'SOFT_BODY'})


def other_deformers(obj) -> list:
    """Names of ``obj``'s enabled (viewport or render) deforming modifiers other than the DT Point
    Cache: on a transfer target the result is deformed by them a second time. Cheap (panel draw)."""
    own = safety.owned_modifier(obj)
    return [m.name for m in obj.modifiers
            if m.type in DEFORMING_MODIFIERS and m != own and (m.show_viewport or m.show_render)]


def deformer_warning(obj) -> str:
    """One-line warning about :func:`other_deformers` of ``obj`` ('' when there are none)."""
    names = other_deformers(obj)
    if not names:
        return ""
    return (f"'{obj.name}' has deforming modifiers ({', '.join(names)}): the transferred animation "
            "is deformed by them again; disable or remove them")


def write_pc2(path: str, frames_local: np.ndarray, start_frame: float = 1.0, sample_rate: float = 1.0):
    """Write ``frames_local`` ``(k, n, 3)`` to ``path`` as PC2 (the core's atomic writer)."""
    frames_local = np.asarray(frames_local, dtype=np.float64)
    if frames_local.ndim != 3 or frames_local.shape[2] != 3 or frames_local.shape[0] == 0:
        raise BlenderInputError(f"Point-cache data has shape {frames_local.shape}, expected (k, n, 3)")
    if not np.all(np.isfinite(frames_local)):
        raise BlenderInputError("The transferred positions contain NaN or infinite values")
    with Pc2Stream(path, len(frames_local), frames_local.shape[1], start_frame, sample_rate) as out:
        out.write(frames_local)


class Pc2Stream:
    """A PC2 file written batch by batch (peak memory: one batch), atomically.

    ``with Pc2Stream(path, k, n, start) as out: out.write(batch (b, n, 3)); ...``: the samples go to a
    temporary file next to ``path`` that replaces ``path`` only when all ``k`` were written; on any
    error (or an early exit) the temporary file and the folders made for it are removed and an
    OSError becomes one :class:`BlenderInputError` line. ``path`` is untouched until the end.
    """

    def __init__(self, path, n_samples, n_points, start_frame=1.0, sample_rate=1.0):
        self.path = os.path.abspath(path)
        self.k, self.n = int(n_samples), int(n_points)
        self.start, self.rate = float(start_frame), float(sample_rate)
        self.written = 0
        self._fh = None
        self._tmp = None
        self._made = []

    def _fail(self, exc):
        self._cleanup()
        if isinstance(exc, OSError):
            raise BlenderInputError(safety.os_error_message(exc, self.path)) from None
        raise exc

    def __enter__(self):
        try:
            folder = os.path.dirname(self.path)
            missing = []
            while folder and not os.path.exists(folder):
                missing.append(folder)
                folder = os.path.dirname(folder)
            for d in reversed(missing):
                os.mkdir(d)
                self._made.append(d)
            self._tmp = f"{self.path}.{os.getpid()}.tmp"
            self._fh = open(self._tmp, "wb")
            self._fh.write(pc2.pc2_header(self.n, self.start, self.rate, self.k))
        except OSError as exc:
            self._fail(exc)
        return self

    def write(self, batch):
        batch = np.asarray(batch)
        if batch.ndim != 3 or batch.shape[1:] != (self.n, 3) or self.written + len(batch) > self.k:
            self._fail(BlenderInputError(f"Point-cache batch has shape {batch.shape}, expected (b, {self.n}, 3)"))
        if not np.all(np.isfinite(batch)):
            self._fail(BlenderInputError("The transferred positions contain NaN or infinite values"))
        try:
            self._fh.write(np.ascontiguousarray(batch, dtype="<f4").tobytes())
        except OSError as exc:
            self._fail(exc)
        self.written += len(batch)

    def _cleanup(self):
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError:
                pass
            self._fh = None
        if self._tmp and os.path.exists(self._tmp):
            try:
                os.remove(self._tmp)
            except OSError:
                pass
        for d in reversed(self._made):
            try:
                os.rmdir(d)
            except OSError:
                pass
        self._made = []

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None or self.written != self.k:
            self._cleanup()
            return False
        try:
            self._fh.close()
            self._fh = None
            os.replace(self._tmp, self.path)
        except OSError as e:
            self._fail(e)
        return False


class FrameSink:
    """Where a batched job puts its frames (target local space, batches ``(b, n, 3)``): streamed into
    a PC2 file (``path`` given; :class:`Pc2Stream`, atomic) or kept in memory for the shape keys the
    job writes at its end (``path`` None), one float32 ``(n, 3)`` array per frame (no list of
    batches joined at the end: that would hold the frames twice; and one array per frame, so the
    shape-key writer frees each frame once its key holds it: :func:`.shapekeys.write_shape_keys`).

    ``with FrameSink(path, k, n, start) as sink: sink.write(batch, matrix); ...``, then
    ``sink.take_frames()``: the kept frames (a list of ``(n, 3)`` float32 arrays, handed over: the
    sink forgets them), or None when streamed. ``matrix``
    (4, 4), optional: applied to the batch on the way (world -> the object's local space), block by
    block (``geometry.affine_into``), straight into the float32 output. A non-finite result raises
    :class:`BlenderInputError` with ``nonfinite`` as its line. Leaving the ``with`` by an exception
    (a cancel included) removes the stream's temporary file. ``seconds``: time spent writing
    (converting the batches included).
    """

    def __init__(self, path, n_frames, n_points, start_frame,
                 nonfinite="The transferred positions contain NaN or infinite values"):
        self.stream = Pc2Stream(path, n_frames, n_points, start_frame) if path is not None else None
        self.k, self.n = int(n_frames), int(n_points)
        self._keep = [] if path is None else None
        self._scratch = None
        self.written = 0
        self.nonfinite = nonfinite
        self.seconds = 0.0

    def __enter__(self):
        if self.stream is not None:
            self.stream.__enter__()
        return self

    def write(self, batch, matrix=None):
        from .geometry import affine_into
        t = time.perf_counter()
        batch = np.asarray(batch)
        b = len(batch)
        if batch.ndim != 3 or batch.shape[1:] != (self.n, 3) or self.written + b > self.k:
            raise BlenderInputError(f"Frame batch has shape {batch.shape}, expected (b, {self.n}, 3)")
        if self._keep is None and (self._scratch is None or len(self._scratch) < b):
            self._scratch = np.empty((b, self.n, 3), dtype=np.float32)
        for j in range(b):  # frame by frame: (n, 3) blocks, vectorised
            dest = self._scratch[j] if self._keep is None else np.empty((self.n, 3), dtype=np.float32)
            if matrix is None:
                dest[...] = batch[j]
            else:
                affine_into(matrix, batch[j], dest)
            if not np.isfinite(dest).all():
                raise BlenderInputError(self.nonfinite)
            if self._keep is not None:
                self._keep.append(dest)
        if self.stream is not None:
            self.stream.write(self._scratch[:b])
        self.written += b
        self.seconds += time.perf_counter() - t

    def __exit__(self, *exc_info):
        if self.stream is not None:
            t = time.perf_counter()
            self.stream.__exit__(*exc_info)
            self.seconds += time.perf_counter() - t
        return False

    def take_frames(self):
        """The kept frames (a list of ``(n, 3)`` float32 arrays; None when streamed), handed over."""
        if self._keep is None:
            return None
        out, self._keep = self._keep, []
        return out


def read_pc2(path: str) -> tuple[np.ndarray, float, float]:
    """Read a PC2 file: ``(frames (k, n, 3) float64, start_frame, sample_rate)``."""
    try:
        frames, start, rate = pc2.read_pc2(path)
    except ValueError as exc:
        raise BlenderInputError(str(exc)) from None
    return np.asarray(frames, dtype=np.float64), start, rate


def default_cache_path(blend_filepath: str, obj_name: str) -> str:
    """``<blend folder>/<blend name>_<object>.pc2``. An unsaved file has no default: it is refused
    (two unsaved files would share one name in the temp folder)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in obj_name)
    if not blend_filepath:
        raise BlenderInputError("Point-cache output in an unsaved file: save the .blend first (the cache "
                                "goes next to it), or give a cache file path")
    folder = os.path.dirname(blend_filepath)
    stem = os.path.splitext(os.path.basename(blend_filepath))[0]
    return os.path.join(folder, f"{stem}_{safe}.pc2")


def resolve_cache_path(user_path: str, blend_filepath: str, obj_name: str) -> str:
    """Absolute path of the point cache: the user's (``//`` = next to the .blend) or the default
    ``<blend folder>/<blend name>_<object>.pc2``. A ``//`` path or the default needs a saved .blend;
    a path that cannot be written (a bad name, a folder, a file where a folder should be, a folder
    without write access) is refused before any work (``safety.check_writable_file``)."""
    import bpy
    if user_path:
        if user_path.startswith("//") and not blend_filepath:
            raise BlenderInputError(f"The cache path '{user_path}' is relative to the .blend file: "
                                    "save the .blend first, or give an absolute path")
        if "\0" in user_path:
            raise BlenderInputError("Cannot write the point cache: its path contains a NUL character")
        path = os.path.abspath(bpy.path.abspath(user_path, start=os.path.dirname(blend_filepath) or None))
    else:
        path = default_cache_path(blend_filepath, obj_name)
    safety.check_writable_file(path)
    return path


def setup_mesh_cache(obj, path: str, start_frame: int):
    """Add (or reuse) the ``DT Point Cache`` Mesh Cache modifier on ``obj`` playing ``path`` so that
    sample 0 shows at scene frame ``start_frame``.  Returns the modifier.

    The modifier goes to the top of the stack: it replaces the mesh's own vertices, so it must come
    before any modifier that changes the topology (Subdivision, Mirror...)."""
    import bpy
    mod = safety.owned_modifier(obj)
    if mod is None:  # never a user modifier of the same name: Blender gives ours a free name
        mod = obj.modifiers.new(MODIFIER_NAME, 'MESH_CACHE')
    index = list(obj.modifiers).index(mod)
    if index != 0:
        obj.modifiers.move(index, 0)
    mod.cache_format = 'PC2'
    # relative to the .blend when it is saved, so a moved project folder still plays
    mod.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
    mod.time_mode = 'FRAME'
    mod.play_mode = 'SCENE'
    mod.frame_start = float(start_frame)
    mod.frame_scale = 1.0
    mod.deform_mode = 'OVERWRITE'
    mod.interpolation = 'LINEAR'
    mod.forward_axis = 'POS_Y'
    mod.up_axis = 'POS_Z'
    try:  # an enum set up to 4.x, a boolean vector in 5.0
        mod.flip_axis = set()
    except (TypeError, ValueError):
        mod.flip_axis = (False, False, False)
    mod.factor = 1.0
    safety.mark_modifier(obj, mod)
    return mod


def write_result(obj, frames_local, frame_numbers, output: str, path: str | None, warnings=None,
                 pc2_written=False):
    """Write a result onto ``obj``: ``output`` 'POINT_CACHE' (PC2 at ``path`` + Mesh Cache modifier,
    the object's DT shape keys removed) or 'SHAPE_KEYS' (one DT key per frame, the add-on's Mesh
    Cache modifier removed), so the two kinds never play on top of each other. Only what the add-on
    made is removed (``safety``). ``pc2_written``: the PC2 file was already streamed to ``path``.
    ``frames_local``: ``(k, n, 3)``, or for shape keys a list of ``(n, 3)`` float32 frames that is
    emptied as the keys are written (:func:`.shapekeys.write_shape_keys`). Returns the shape keys'
    names (None for a point cache)."""
    from . import shapekeys
    if output == 'POINT_CACHE':
        if not pc2_written:
            write_pc2(path, frames_local, start_frame=frame_numbers[0])
        shapekeys.remove_transfer_keys(obj)
        mod = setup_mesh_cache(obj, path, frame_numbers[0])
        if warnings is not None:
            from .geometry import rest_vertices
            far = safety.float32_offset_warning(obj, rest_vertices(obj))
            if far:
                warnings.append(far)
        if mod.name != MODIFIER_NAME and warnings is not None and MODIFIER_NAME in obj.modifiers:
            warnings.append(f"'{obj.name}' has a modifier of its own named '{MODIFIER_NAME}' (left untouched): "
                            f"the point cache plays in '{mod.name}'")
    else:
        mod = safety.owned_modifier(obj)
        if mod is not None:
            obj.modifiers.remove(mod)
        safety.forget_modifier(obj)
        return shapekeys.write_shape_keys(obj, frames_local, frame_numbers, warnings=warnings)
    return None
