"""The serialisable ``Correspondence`` and the mesh fingerprint that guards it.

File format (``.npz``, read with ``allow_pickle=False``; also the ``to_dict`` layout):

    format                 str   "deformation_transfer.correspondence"
    version                int   1
    fitted                 str   "source" | "target"
    pairs                  (K, 2) int64 (source_tri, target_tri)   (a flat (2K,) is accepted)
    fitted_vertices        (n, 3) float64, the fitted mesh in the other mesh's frame (flat ok)
    markers                (q, 2) int64 marker pairs used (may be empty)
    source_counts          (2,) int64 [n_vertices, n_triangles]
    source_triangles_hash  str   sha256 of the triangle indices (int64, C order)
    source_signature       (S, 3) float64 shape signature (see mesh_fingerprint)
    target_counts / target_triangles_hash / target_signature   same for the target
    stats_json, timings_json, settings_json   str (JSON objects)
    orientation_json       str (JSON object, optional; issue 12): "correction" (9 floats, row-major
                           3x3) and "source_markers" (3q floats) of the fit-time orientation

Strings are plain str, arrays numpy arrays: everything maps onto Blender ID properties
(after converting int64 arrays to int32 / lists).
"""

import hashlib
import json
import os

import numpy as np

from .errors import CorrespondenceFileError, StaleCorrespondenceError, CorrespondenceError
from ..solver.mesh import bounding_box_diagonal
from .geometry import as_mesh

__all__ = ["Correspondence", "mesh_fingerprint", "FORMAT_NAME", "FORMAT_VERSION"]

FORMAT_NAME = "deformation_transfer.correspondence"
FORMAT_VERSION = 1
_N_SAMPLES = 64
_N_PROJECTIONS = 8
# tolerances, as fractions of the mesh's bounding-box diagonal: loose enough for float32
# or printed-OBJ round trips, tight enough for any real edit of the reference shape.
_TOL_POINTS = 1e-5
_TOL_PROJ = 2e-6


def _projection_weights(n):
    """(P, n) deterministic weights in [-1, 1] (no RNG: stable across numpy versions)."""
    i = np.arange(n, dtype=np.float64)[None, :] + 1.0
    phi = np.sqrt(np.array([2.0, 3.0, 5.0, 7.0, 11.0, 13.0, 17.0, 19.0]))[:_N_PROJECTIONS, None]
    return np.cos(i * phi * 12.9898 + phi)


def mesh_fingerprint(V, F):
    """Fingerprint of a reference mesh.

    V: (n, 3), F: (m, 3). Returns a dict with ``counts`` (2,) int64 [n, m],
    ``triangles_hash`` (sha256 hex of F as int64) and ``signature`` (S, 3) float64:
    bounding-box min and max, 64 evenly spaced vertices, and 8 fixed pseudo-random
    projections ``sum_i w_i (v_i - bbox_min) / sqrt(n)`` (sensitive to moving any vertex).
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    n = V.shape[0]
    lo = V.min(axis=0)
    hi = V.max(axis=0)
    idx = np.unique(np.linspace(0, n - 1, min(n, _N_SAMPLES)).round().astype(np.int64))
    W = _projection_weights(n)
    proj = W @ (V - lo) / np.sqrt(n)
    sig = np.vstack([lo, hi, V[idx], proj])
    return {
        "counts": np.array([n, F.shape[0]], dtype=np.int64),
        "triangles_hash": hashlib.sha256(F.tobytes()).hexdigest(),
        "signature": sig,
    }


def _compare_fingerprint(fp, V, F, which):
    """None when (V, F) matches the fingerprint, else a one-line reason."""
    n, m = int(fp["counts"][0]), int(fp["counts"][1])
    if V.shape[0] != n or F.shape[0] != m:
        return (f"it was made for a {which} mesh with {n} vertices / {m} triangles, "
                f"this one has {V.shape[0]} / {F.shape[0]}")
    now = mesh_fingerprint(V, F)
    if now["triangles_hash"] != fp["triangles_hash"]:
        return f"the {which} mesh's triangles (connectivity) differ from the ones it was made for"
    diag = max(bounding_box_diagonal(V), 1e-300)
    a = np.asarray(fp["signature"], dtype=np.float64)
    b = now["signature"]
    if a.shape != b.shape:
        return f"the {which} mesh's shape signature has an unexpected size"
    npt = a.shape[0] - _N_PROJECTIONS
    dp = float(np.abs(a[:npt] - b[:npt]).max()) / diag
    dq = float(np.abs(a[npt:] - b[npt:]).max()) / diag
    if dp > _TOL_POINTS or dq > _TOL_PROJ:
        return f"the {which} mesh's reference shape differs from the one it was made for"
    return None


def _get(d, key):
    if key not in d:
        raise CorrespondenceFileError(f"not a valid correspondence: missing field '{key}'")
    return d[key]


def _as_str(v, key):
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "US" or v.size != 1:
            raise CorrespondenceFileError(f"not a valid correspondence: field '{key}' is not text")
        v = v.reshape(()).item()
        return v.decode("utf-8") if isinstance(v, bytes) else str(v)
    if isinstance(v, str):
        return v
    raise CorrespondenceFileError(f"not a valid correspondence: field '{key}' is not text")


def _bad(key, why):
    return CorrespondenceFileError(f"not a valid correspondence: field '{key}' {why}")


def _as_array(v, key, dtype, cols):
    """``v`` as a C-contiguous array of ``dtype``, ``(-1, cols)`` (``cols`` 0: flat).

    Integer fields must hold integers (bool, float, complex or text arrays are refused, and so
    are values beyond int64); float fields real numbers, all finite.  Arrays of more than two
    dimensions, or two-dimensional ones with another row width, are refused.
    """
    try:
        a = np.asarray(v)
    except (TypeError, ValueError):
        raise _bad(key, "is not numeric") from None
    if a.size == 0:
        return np.zeros((0, cols) if cols else 0, dtype=dtype)
    kinds = "iu" if dtype is np.int64 else "iuf"
    if a.dtype.kind not in kinds:
        what = {"b": "booleans", "c": "complex numbers", "f": "floats"}.get(a.dtype.kind, a.dtype.str)
        raise _bad(key, f"holds {what}, expected {'integers' if dtype is np.int64 else 'real numbers'}")
    if a.ndim > 2 or (a.ndim == 2 and cols and a.shape[1] != cols):
        raise _bad(key, f"has a bad shape {a.shape}")
    if a.dtype.kind == "u" and a.dtype.itemsize >= 8 and int(a.max()) > np.iinfo(np.int64).max:
        raise _bad(key, "holds an integer that is too large")
    a = a.astype(dtype, copy=False)
    if cols:
        if a.size % cols:
            raise _bad(key, f"has a bad size {a.shape}")
        a = a.reshape(-1, cols)
    if dtype is np.float64 and not np.all(np.isfinite(a)):
        raise _bad(key, "is not finite")
    return np.ascontiguousarray(a)


def _checked_orientation(o):
    """The orientation blob of a file: {} or {"correction": 9 floats, "source_markers": 3q floats}."""
    if not o:
        return {}
    try:
        corr = np.asarray(o.get("correction"), dtype=np.float64)
        src = np.asarray(o.get("source_markers"), dtype=np.float64)
    except (TypeError, ValueError):
        raise CorrespondenceFileError("not a valid correspondence: bad orientation field") from None
    if corr.shape != (9,) or src.ndim != 1 or src.size % 3 or not (
            np.all(np.isfinite(corr)) and np.all(np.isfinite(src))):
        raise CorrespondenceFileError("not a valid correspondence: bad orientation field")
    return {"correction": corr.tolist(), "source_markers": src.tolist()}


def _signature_rows(n):
    """Rows of ``mesh_fingerprint``'s signature for a mesh of ``n`` vertices."""
    if n <= 0:
        return 2 + _N_PROJECTIONS
    samples = np.unique(np.linspace(0, n - 1, min(n, _N_SAMPLES)).round().astype(np.int64))
    return 2 + len(samples) + _N_PROJECTIONS


# motion_scale (target size / source size) beyond this ratio either way is not a real scene
_MAX_MOTION_SCALE = 1e6


def _check_numbers(blob, key):
    """The one number of the JSON objects that drives the output, stats' motion_scale, is a sane
    size ratio (the other statistics, timings and settings are informational)."""
    if key == "stats_json" and "motion_scale" in blob:
        ms = blob["motion_scale"]
        if isinstance(ms, bool) or not isinstance(ms, (int, float)) or \
                not (1.0 / _MAX_MOTION_SCALE <= ms <= _MAX_MOTION_SCALE):
            raise CorrespondenceFileError(
                f"not a valid correspondence: motion_scale {ms!r} is not a size ratio between "
                f"{1 / _MAX_MOTION_SCALE:g} and {_MAX_MOTION_SCALE:g}")


def _check_version(d):
    """The stored format version must be FORMAT_VERSION (an integer scalar)."""
    try:
        va = np.asarray(_get(d, "version"))
        if va.dtype.kind not in "iu" or va.size != 1:
            raise TypeError
        version = int(va.reshape(()))
    except (TypeError, ValueError):
        raise CorrespondenceFileError("not a valid correspondence: bad version field") from None
    if version != FORMAT_VERSION:
        raise CorrespondenceFileError(
            f"correspondence format version {version} is not supported (expected {FORMAT_VERSION})")


def _stored_fingerprint(d, which):
    """The stored fingerprint of the ``which`` ("source" | "target") mesh, checked."""
    counts = _as_array(_get(d, f"{which}_counts"), f"{which}_counts", np.int64, 0)
    if counts.shape != (2,) or counts.min() < 1 or counts.max() >= 2 ** 40:
        raise CorrespondenceFileError(f"not a valid correspondence: bad {which}_counts")
    th = _as_str(_get(d, f"{which}_triangles_hash"), f"{which}_triangles_hash")
    if len(th) != 64 or any(ch not in "0123456789abcdef" for ch in th):
        raise _bad(f"{which}_triangles_hash", "is not a sha256 digest")
    sig = _as_array(_get(d, f"{which}_signature"), f"{which}_signature", np.float64, 3)
    if sig.shape[0] != _signature_rows(int(counts[0])):
        raise _bad(f"{which}_signature", f"has {sig.shape[0]} rows, expected "
                                         f"{_signature_rows(int(counts[0]))}")
    return {"counts": counts, "triangles_hash": th, "signature": sig}


def _json_blob(d, key):
    """The JSON object stored under ``key`` (an empty dict when absent), checked."""
    if key not in d:
        return {}
    try:
        blob = json.loads(_as_str(d[key], key))
    except (ValueError, RecursionError):
        raise CorrespondenceFileError(f"not a valid correspondence: field '{key}' is not JSON") from None
    if not isinstance(blob, dict):
        raise CorrespondenceFileError(f"not a valid correspondence: field '{key}' is not an object")
    _check_numbers(blob, key)
    return blob


class Correspondence:
    """Triangle correspondence between a source and a target reference mesh.

    Attributes:
        pairs: (K, 2) int64 unique rows (source_triangle, target_triangle).
        fitted_vertices: (n_fitted, 3) float64, the fitted mesh after fitting, in the other
            mesh's frame and units (for inspection).
        fitted: "source" or "target", the mesh that was deformed.
        stats: dict: target_paired_fraction, source_paired_fraction, mean_distance,
            max_distance (fitted vertices to the other surface, other mesh's units),
            mean_distance_relative, max_distance_relative (fractions of the other mesh's
            bounding-box diagonal), n_pairs, n_markers, motion_scale, ... (floats/ints).
            The distances are over the fitted surface's vertices (those of its usable
            triangles; loose vertices are left out, ``n_measured_vertices`` counts them).
        timings: dict of phase seconds (empty for an identity correspondence).
        settings: dict of the FitSettings used (empty for identity).
        markers: (q, 2) int64 marker pairs used.
        fitted_gaps: None, or right after a fit (n_fitted,) its vertices' distances to the other
            surface (fractions of its diagonal), which ``quality.fit_quality`` reuses.
        source_fingerprint / target_fingerprint: see ``mesh_fingerprint``.
    """

    def __init__(self, pairs, fitted_vertices, fitted, stats, timings,
                 source_fingerprint, target_fingerprint, settings=None, markers=None,
                 orientation=None):
        self.pairs = np.ascontiguousarray(np.asarray(pairs, dtype=np.int64).reshape(-1, 2))
        self.fitted_vertices = np.ascontiguousarray(
            np.asarray(fitted_vertices, dtype=np.float64).reshape(-1, 3))
        if fitted not in ("source", "target"):
            raise CorrespondenceError(f"fitted must be 'source' or 'target', got {fitted!r}")
        self.fitted = fitted
        self.stats = dict(stats or {})
        self.timings = dict(timings or {})
        self.settings = dict(settings or {})
        self.markers = (np.zeros((0, 2), dtype=np.int64) if markers is None
                        else np.asarray(markers, dtype=np.int64).reshape(-1, 2))
        self.source_fingerprint = source_fingerprint
        self.target_fingerprint = target_fingerprint
        # issue 12: how the fit-time marker rotation was corrected (see orientation.py)
        self.orientation = dict(orientation or {})
        # (n_fitted,) the fit's own exact distance of each fitted vertex to the other surface
        # (fraction of its diagonal; NaN off the surface), set by the fit, not stored in files
        self.fitted_gaps = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def identity(cls, V, F):
        """Correspondence of a mesh with itself (same topology): pairs (i, i) for all triangles."""
        V, F = as_mesh(V, F, "mesh")
        m = F.shape[0]
        fp = mesh_fingerprint(V, F)
        stats = {"target_paired_fraction": 1.0, "source_paired_fraction": 1.0,
                 "mean_distance": 0.0, "max_distance": 0.0,
                 "mean_distance_relative": 0.0, "max_distance_relative": 0.0,
                 "other_diagonal": bounding_box_diagonal(V), "n_pairs": int(m), "n_markers": 0}
        return cls(np.repeat(np.arange(m, dtype=np.int64)[:, None], 2, axis=1), V.copy(),
                   "source", stats, {}, fp, {k: (v.copy() if isinstance(v, np.ndarray) else v)
                                             for k, v in fp.items()})

    # ------------------------------------------------------------------ validation
    @property
    def motion_scale(self):
        """Target size / source size in world units (float), from the marker similarity
        (``similarity_from_markers``): the factor by which the transfer scales the source's
        displacement. 1.0 for identity correspondences, files without it, or < 2 distinct
        markers."""
        return float(self.stats.get("motion_scale", 1.0))

    @property
    def orient(self):
        """True when the transfer turns the source's deformation into the target's frame (the
        fit's ``orient`` setting); False for identity correspondences and older files."""
        return bool(self.settings.get("orient", False)) and self.markers.shape[0] > 0

    def source_map(self, Vs, Vt):
        """(3, 3) linear map ``s R`` taking the source's frame into the target's, from the marker
        pairs on the reference meshes *as placed now* (Vs (ns, 3), Vt (nt, 3), e.g. world space
        at transfer time): pass it as ``TransferSolver(source_map=...)`` with ``motion_scale=1``.
        The rotation is the identity unless ``orient``; with ``orient`` it is the markers'
        least-squares rotation now, corrected as at fit time (``orientation["correction"]``,
        the snap to a quarter turn), so turning an object after the fit by any angle turns the
        result by exactly that angle. The scale is the marker size ratio (``motion_scale`` from
        the stats for identity correspondences / no markers)."""
        from .orientation import source_map
        if self.markers.shape[0] == 0:
            return self.motion_scale * np.eye(3)
        Vs = np.asarray(Vs, dtype=np.float64)
        Vt = np.asarray(Vt, dtype=np.float64)
        if self.markers[:, 0].max() >= len(Vs) or self.markers[:, 1].max() >= len(Vt):
            raise StaleCorrespondenceError(
                "correspondence does not fit these meshes: a marker vertex is out of range")
        return source_map(Vs, Vt, self.markers, orient=self.orient,
                          correction=self.orientation.get("correction"),
                          source_markers_at_fit=self.orientation.get("source_markers"))

    @property
    def source_counts(self):
        """(n_vertices, n_triangles) of the source reference mesh it was made for."""
        c = self.source_fingerprint["counts"]
        return int(c[0]), int(c[1])

    @property
    def target_counts(self):
        """(n_vertices, n_triangles) of the target reference mesh it was made for."""
        c = self.target_fingerprint["counts"]
        return int(c[0]), int(c[1])

    def check(self, Vs=None, Fs=None, Vt=None, Ft=None):
        """Raise StaleCorrespondenceError unless the given meshes are the ones it was made for.

        Vs, Fs / Vt, Ft: source / target reference meshes; a side given as None is not checked.
        """
        for which, V, F, fp in (("source", Vs, Fs, self.source_fingerprint),
                                ("target", Vt, Ft, self.target_fingerprint)):
            if V is None and F is None:
                continue
            if V is None or F is None:
                raise CorrespondenceError(f"check: give both vertices and triangles of the {which}")
            V, F = as_mesh(V, F, which)
            why = _compare_fingerprint(fp, V, F, which)
            if why:
                raise StaleCorrespondenceError(f"correspondence does not fit these meshes: {why}")

    def matches(self, Vs=None, Fs=None, Vt=None, Ft=None):
        """True when ``check`` passes (bad mesh arrays also give False)."""
        try:
            self.check(Vs, Fs, Vt, Ft)
        except (StaleCorrespondenceError, CorrespondenceError):
            return False
        return True

    # ------------------------------------------------------------------ dict / file
    def to_dict(self):
        """Plain dict of numpy arrays, str and int (layout in the module docstring)."""
        d = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "fitted": self.fitted,
             "pairs": self.pairs.copy(), "fitted_vertices": self.fitted_vertices.copy(),
             "markers": self.markers.copy()}
        for which, fp in (("source", self.source_fingerprint), ("target", self.target_fingerprint)):
            d[f"{which}_counts"] = np.asarray(fp["counts"], dtype=np.int64).copy()
            d[f"{which}_triangles_hash"] = str(fp["triangles_hash"])
            d[f"{which}_signature"] = np.asarray(fp["signature"], dtype=np.float64).copy()
        d["stats_json"] = json.dumps(self.stats, sort_keys=True)
        d["timings_json"] = json.dumps(self.timings, sort_keys=True)
        d["settings_json"] = json.dumps(self.settings, sort_keys=True)
        if self.orientation:
            d["orientation_json"] = json.dumps(self.orientation, sort_keys=True)
        return d

    @classmethod
    def from_dict(cls, d):
        """Inverse of ``to_dict`` (also accepts lists and flattened arrays). Raises
        CorrespondenceFileError for anything that is not a version-1 correspondence."""
        if not hasattr(d, "__getitem__") or not hasattr(d, "__contains__"):
            raise CorrespondenceFileError("not a valid correspondence: expected a mapping")
        if _as_str(_get(d, "format"), "format") != FORMAT_NAME:
            raise CorrespondenceFileError("not a deformation-transfer correspondence")
        _check_version(d)
        fitted = _as_str(_get(d, "fitted"), "fitted")
        if fitted not in ("source", "target"):
            raise CorrespondenceFileError(f"not a valid correspondence: fitted = {fitted!r}")
        pairs = _as_array(_get(d, "pairs"), "pairs", np.int64, 2)
        fv = _as_array(_get(d, "fitted_vertices"), "fitted_vertices", np.float64, 3)
        markers = _as_array(d["markers"], "markers", np.int64, 2) if "markers" in d else None
        fps = {which: _stored_fingerprint(d, which) for which in ("source", "target")}
        ns, ms = fps["source"]["counts"]
        nt, mt = fps["target"]["counts"]
        if pairs.shape[0] == 0:
            raise CorrespondenceFileError("not a valid correspondence: it holds no triangle pairs")
        if pairs.min() < 0 or pairs[:, 0].max() >= ms or pairs[:, 1].max() >= mt:
            raise CorrespondenceFileError("not a valid correspondence: a triangle pair is out of range")
        if fv.shape[0] != (ns if fitted == "source" else nt):
            raise CorrespondenceFileError(
                "not a valid correspondence: fitted_vertices does not match the fitted mesh's size")
        if markers is not None and markers.size and (
                markers.min() < 0 or markers[:, 0].max() >= ns or markers[:, 1].max() >= nt):
            raise CorrespondenceFileError("not a valid correspondence: a marker is out of range")
        blobs = {key: _json_blob(d, key)
                 for key in ("stats_json", "timings_json", "settings_json", "orientation_json")}
        return cls(pairs, fv, fitted, blobs["stats_json"], blobs["timings_json"],
                   fps["source"], fps["target"], settings=blobs["settings_json"], markers=markers,
                   orientation=_checked_orientation(blobs["orientation_json"]))

    def save(self, path):
        """Write the correspondence to ``path`` (.npz, compressed; no pickled objects)."""
        d = self.to_dict()
        arrays = {k: (np.array(v) if not isinstance(v, np.ndarray) else v) for k, v in d.items()}
        path = os.fspath(path)
        import zipfile
        from numpy.lib import format as npy_format
        # np.savez_compressed's layout, written here so that a failed write (disk full) does not
        # leave a ZipFile whose finaliser later writes to the closed file ("Exception ignored ...
        # seek of closed file" on stderr after the error line)
        with open(path, "wb") as fh:
            zf = zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED, allowZip64=True)
            try:
                for key, value in arrays.items():
                    with zf.open(key + ".npy", "w", force_zip64=True) as member:
                        npy_format.write_array(member, np.asanyarray(value), allow_pickle=False)
                zf.close()
            except BaseException:
                zf.fp = None      # abandon the archive: nothing more is written to fh
                raise

    @classmethod
    def load(cls, path, Vs=None, Fs=None, Vt=None, Ft=None):
        """Read a file written by ``save``; never unpickles. When meshes are given, also
        ``check`` them (StaleCorrespondenceError on mismatch)."""
        from .safe_npz import read_npz
        d = read_npz(path)   # sizes checked from the zip directory before decompressing
        corr = cls.from_dict(d)
        if any(x is not None for x in (Vs, Fs, Vt, Ft)):
            corr.check(Vs, Fs, Vt, Ft)
        return corr

    def __repr__(self):
        return (f"Correspondence({self.pairs.shape[0]} pairs, fitted={self.fitted}, "
                f"source {self.source_counts}, target {self.target_counts})")
