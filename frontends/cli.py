"""The ``deformation-transfer`` command (no bpy): argparse subcommands on OBJ files.

    deformation-transfer correspond --source SRC_REF.obj --target TGT_REF.obj \\
        --markers MARKERS.txt --out CORR.npz [--fitted auto|source|target] [--threshold X] ...
    deformation-transfer transfer --source SRC_REF.obj --target TGT_REF.obj \\
        --correspondence CORR.npz|identity --out OUT_DIR [--pc2 FILE] SRC_POSE_1.obj ...
    deformation-transfer join-pc2 --out ALL.pc2 CHUNK_1.pc2 CHUNK_2.pc2 ...
    deformation-transfer edit ...     (editing/cli_edit.py)
    deformation-transfer demo ...     (demo/cli.py)

Conventions shared by every subcommand (plug-ins included, see ``SUBCOMMANDS``):
* exit status 0 on success, 2 on bad input with ONE line ``deformation-transfer: error: ...``
  on stderr, 130 when interrupted;
* progress lines go to stderr (``--quiet`` silences them); ``--json`` prints exactly one
  JSON object on stdout (phase timings in seconds, statistics, paths written), otherwise a
  short human summary goes to stdout;
* every input is read and validated before anything is written, and outputs are written
  to temporary names and renamed at the end, so a failed run leaves no output file.

``main()`` imports nothing heavy: numpy/scipy and the core are imported by the chosen
subcommand only.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import json
import os
import sys
import tempfile
import time

PROG = "deformation-transfer"
EXIT_OK, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 2, 130

# Subcommand registry: name -> (module, one-line help).  ``module`` None = built in here;
# otherwise a module path relative to this package (or absolute) exposing
#     add_arguments(parser: argparse.ArgumentParser) -> None
#     run(args: argparse.Namespace) -> int
# It is imported only when its subcommand is chosen (``--help`` lists all without
# importing them).  ``args.reporter`` is a ready ``Reporter`` (progress, phases, --json).
SUBCOMMANDS: dict[str, tuple[str | None, str]] = {
    "correspond": (None, "fit a triangle correspondence between two reference meshes "
                         "from marker pairs"),
    "transfer": (None, "transfer source poses onto the target through a correspondence"),
    "join-pc2": (None, "join PC2 point-cache chunks (e.g. farm chunks) in frame order"),
    "edit": (".edit", "rebuild a pose sequence with edited frames "
                      "(animation editing)"),
    "demo": (".demo.cli", "build procedural creatures, transfer and edit a walk, "
                          "write demo.blend and a contact sheet"),
}

# Optional hooks a plug-in module may offer to extend ``transfer`` (issue 5: transfer
# with an edit).  If ``frontends/edit.py`` defines them they are used:
#     add_transfer_arguments(parser)                       -> None
#     prepare_transfer_frames(args, source: ObjMesh, frames (k, n_s, 3) float64,
#                             pose_paths: list[str], reporter: Reporter) -> frames
# ``prepare_transfer_frames`` runs after every input is read and validated and before the
# solve; it must raise ValueError (nothing written yet) on bad input.
#     transfer_target_frames(args, source: ObjMesh, target: ObjMesh, pairs (K,2) or None,
#                            frames, reporter) -> (m_t, 3, 3) target reference frames or None
# (optional; passed to TransferSolver(target_frames=...): the edited target reference).
TRANSFER_HOOK_MODULE = ".edit"


class UsageError(Exception):
    """Bad command line (raised instead of argparse printing usage and exiting)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _one_line(msg) -> str:
    text = " ".join(str(msg).split())
    return text or msg.__class__.__name__


def _import(module: str):
    if module.startswith("."):
        return importlib.import_module(module, __package__ or "deformation_transfer.frontends")
    return importlib.import_module(module)


def _optional_module(module: str):
    """Import ``module`` or return None when it (or its package) does not exist."""
    try:
        return _import(module)
    except ModuleNotFoundError as exc:
        full = importlib.util.resolve_name(module, __package__ or "deformation_transfer.frontends")
        if exc.name and (full == exc.name or full.startswith(exc.name + ".")):
            return None
        raise


# ============================================================================ reporting

class Reporter:
    """Progress on stderr, phase timings, and the final stdout output of a subcommand.

    ``with reporter.phase("read"):`` accumulates seconds in ``reporter.timings["read"]``;
    ``reporter.progress(msg)`` prints ``deformation-transfer: msg`` on stderr (unless
    quiet); ``reporter.callback(label)`` gives a core-style ``progress(fraction, message)``
    function; ``reporter.finish(result, summary)`` prints the JSON object (with
    ``timings`` added) under ``--json``, else the summary, and returns 0.
    """

    def __init__(self, command: str, json_mode: bool = False, quiet: bool = False,
                 stdout=None, stderr=None, json_out: str | None = None):
        self.command = command
        self.json_mode = bool(json_mode)
        self.json_out = json_out    # path: the JSON object is also written there (atomically)
        self.quiet = bool(quiet)
        self.stdout = stdout if stdout is not None else sys.stdout
        self.stderr = stderr if stderr is not None else sys.stderr
        self.timings: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def progress(self, message: str) -> None:
        if not self.quiet:
            print(f"{PROG}: {message}", file=self.stderr, flush=True)

    def callback(self, label: str):
        last = [None]

        def cb(fraction, message=""):
            text = f"{label}: {100.0 * float(fraction):3.0f}% {message}".rstrip()
            if text != last[0]:
                last[0] = text
                self.progress(text)
        return cb

    @contextlib.contextmanager
    def phase(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    def finish(self, result: dict, summary: str = "") -> int:
        self.timings["total"] = time.perf_counter() - self._t0
        text = None
        if self.json_mode or self.json_out:
            out = {"command": self.command}
            out.update(result)
            out["timings"] = {**self.timings, **out.get("timings", {})}
            text = json.dumps(_jsonable(out), sort_keys=False)
        if self.json_out:
            # a file of its own: nothing else (Blender's banner, a plug-in's print) ends up in it
            from ..fileio import atomic_write
            with atomic_write(self.json_out, "w") as fh:
                fh.write(text + "\n")
        if self.json_mode:
            print(text, file=self.stdout, flush=True)
        elif summary:
            print(summary, file=self.stdout, flush=True)
        return EXIT_OK


def _jsonable(obj):
    """Convert numpy scalars/arrays (and tuples) inside ``obj`` to JSON types."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


# ============================================================================ shared helpers

# Coordinates beyond this are refused on reading (issue 10 case 9): the geometry squares and
# multiplies them (normals, areas, the normal equations), which overflows float64 long before
# 1e308 and would end in RuntimeWarnings and a misleading "singular"/"zero area" error.  Blender
# itself stores float32 (at most 3.4e38); no real scene comes near 1e30.
MAX_COORDINATE = 1e30


def check_coordinates(V, what: str) -> None:
    """FileFormatError when a coordinate of ``V`` ((..., 3) floats) exceeds MAX_COORDINATE."""
    import numpy as np

    from ..fileio import FileFormatError
    if V.size:
        big = float(np.abs(V).max())
        if not big <= MAX_COORDINATE:
            raise FileFormatError(f"{what}: coordinates too large (up to {big:.3g}; at most "
                                  f"{MAX_COORDINATE:.0e} is supported)")


def read_mesh(path: str, what: str, need_faces: bool = True):
    """Read an OBJ (``fileio.read_obj``); ``need_faces``: error if it has no faces.
    Coordinates must not exceed ``MAX_COORDINATE`` in magnitude."""
    from ..fileio import FileFormatError, read_obj
    mesh = read_obj(path, what)
    check_coordinates(mesh.vertices, f"{what} '{path}'")
    if need_faces and mesh.triangles.shape[0] == 0:
        raise FileFormatError(f"{what} '{path}' has no faces ('f' lines)")
    return mesh


def _read_pose(p, reference, what: str):
    """One pose OBJ checked against ``reference`` -> (n, 3) float64."""
    from ..fileio import FileFormatError
    m = read_mesh(p, f"{what} file", need_faces=False)
    if m.n_vertices != reference.n_vertices:
        raise FileFormatError(
            f"{what} file '{p}' has {m.n_vertices} vertices but its reference "
            f"'{reference.path}' has {reference.n_vertices}")
    if m.n_polygons and not m.same_faces(reference):
        raise FileFormatError(f"{what} file '{p}' has different faces from its reference "
                              f"'{reference.path}' (vertex order or topology changed)")
    return m.vertices


def read_poses(paths, reference, what: str = "pose", reporter: Reporter | None = None):
    """Read every pose OBJ and check it against ``reference`` (an ObjMesh).

    A pose must have the reference's vertex count; if it has faces they must be the
    reference's faces.  Returns ``(k, n, 3)`` float64.  Raises FileFormatError.
    """
    import numpy as np

    from ..fileio import FileFormatError
    paths = list(paths)
    if not paths:
        raise FileFormatError(f"no {what} files given")
    frames = np.empty((len(paths), reference.n_vertices, 3), dtype=np.float64)
    for i, p in enumerate(paths):
        frames[i] = _read_pose(p, reference, what)
        if reporter is not None and (i + 1) % 50 == 0:
            reporter.progress(f"read {i + 1} of {len(paths)} {what} files")
    return frames


class PoseSequence:
    """Pose OBJ files as a lazy ``(k, n, 3)`` sequence, for jobs that stream (bounded memory).

    Construction makes the cheap pass over every file (exists, is a file, has the reference's
    vertex count: ``fileio.scan.count_obj_vertices``, confirmed by a full read on a mismatch),
    so a wrong pose is refused before any work.  ``seq[i]`` reads pose ``i`` ((n, 3));
    ``seq[a:b]`` reads poses ``a..b-1`` ((b-a, n, 3)), each fully validated as ``read_poses``
    does (numbers, faces, coordinate bound).  Memory: one pose at a time for the pass.
    """

    def __init__(self, paths, reference, what: str = "pose", reporter: Reporter | None = None):
        from ..fileio import FileFormatError
        from ..fileio.scan import count_obj_vertices
        self.paths = list(paths)
        self.reference = reference
        self.what = what
        if not self.paths:
            raise FileFormatError(f"no {what} files given")
        counted: dict[str, int] = {}
        for i, p in enumerate(self.paths):
            key = os.path.realpath(os.fspath(p))
            if key not in counted:
                counted[key] = count_obj_vertices(p, f"{what} file")
                if counted[key] != reference.n_vertices:
                    _read_pose(p, reference, what)          # the real reader's message
                    counted[key] = reference.n_vertices
            if reporter is not None and (i + 1) % 500 == 0:
                reporter.progress(f"checked {i + 1} of {len(self.paths)} {what} files")

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def shape(self):
        return (len(self.paths), self.reference.n_vertices, 3)

    def __getitem__(self, index):
        import numpy as np
        if isinstance(index, slice):
            chosen = self.paths[index]
            out = np.empty((len(chosen), self.reference.n_vertices, 3), dtype=np.float64)
            for j, p in enumerate(chosen):
                out[j] = _read_pose(p, self.reference, self.what)
            return out
        return _read_pose(self.paths[index], self.reference, self.what)


def output_names(pose_paths, out_dir: str, inputs=()):
    """Output paths ``OUT_DIR/<pose file name>``; errors on duplicates and on paths that
    would overwrite an input file."""
    from ..fileio import FileFormatError
    outs = []
    seen = {}
    protected = {os.path.realpath(p) for p in list(pose_paths) + list(inputs)}
    for p in pose_paths:
        name = os.path.basename(os.fspath(p))
        if name in seen:
            raise FileFormatError(f"pose files '{seen[name]}' and '{p}' have the same name; "
                                  "their outputs would collide")
        seen[name] = p
        out = os.path.join(out_dir, name)
        if os.path.realpath(out) in protected:
            raise FileFormatError(f"output '{out}' would overwrite the input file '{p}'; "
                                  "choose another --out directory")
        outs.append(out)
    return outs


def _name_max(directory: str) -> int:
    try:
        return int(os.pathconf(directory, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def check_output_path(path: str, inputs=(), directory: bool = False, names=()) -> None:
    """Fail early (before any work) if ``path`` cannot be an output: it is a directory / a
    file / an input, a component is too long, it goes through a missing directory with
    ``..``, or the nearest existing folder is not a writable directory.  ``names``: file
    names that will be written inside ``path`` (``directory=True``), checked for length."""
    from ..fileio import FileFormatError
    path = os.fspath(path)
    if not path:
        raise FileFormatError("empty output path")
    if "\0" in path:
        raise FileFormatError("output path contains a NUL character")
    if directory:
        if os.path.exists(path) and not os.path.isdir(path):
            raise FileFormatError(f"--out '{path}' exists and is not a directory")
    else:
        if os.path.isdir(path):
            raise FileFormatError(f"--out '{path}' is a directory")
    real = os.path.realpath(path)
    for p in inputs:
        if os.path.realpath(os.fspath(p)) == real:
            raise FileFormatError(f"output '{path}' is also an input file")
    # walk the path as the OS will: '..' after a directory that does not exist fails there
    parts = path.replace(os.sep, "/").split("/")
    prefix = "/" if path.startswith("/") else ""
    for i, part in enumerate(parts):
        if part in ("", "."):
            continue
        if part == ".." and prefix and not os.path.isdir(prefix):
            raise FileFormatError(f"cannot create '{path}': '{prefix}' does not exist, so "
                                  "'..' after it cannot be resolved")
        prefix = os.path.join(prefix, part) if prefix else part
    parent = path if directory else os.path.dirname(os.path.abspath(path))
    probe = parent
    while probe and not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if probe and os.path.exists(probe) and not os.path.isdir(probe):
        raise FileFormatError(f"cannot create '{path}': '{probe}' is not a directory")
    if probe:
        limit = _name_max(probe)
        missing = os.path.relpath(os.path.abspath(path), os.path.abspath(probe))
        check = [c for c in missing.split(os.sep) if c not in ("", ".", "..")] + list(names)
        for c in check:
            if len(os.fsencode(c)) > limit:
                raise FileFormatError(f"cannot create '{path}': the name '{c[:40]}...' is "
                                      f"{len(os.fsencode(c))} bytes long (at most {limit})")
        if not os.access(probe, os.W_OK | os.X_OK):
            raise FileFormatError(f"cannot write into '{probe}': permission denied")


def _default_file_mode():
    """Mode a newly created file gets under the current umask (0644 for umask 022)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _write_error(final, exc):
    from ..fileio import FileFormatError
    why = exc.strerror or str(exc) if isinstance(exc, OSError) else str(exc)
    return FileFormatError(f"cannot write '{final}': {why}; nothing was written")


class StagedOutputs:
    """Output files written all-or-nothing, staged *before* the work starts.

    ``add(final_path, suffix=None) -> tmp_path`` creates the missing directories and an empty
    temporary file next to ``final_path`` (so an unwritable folder, a full inode table or a
    too-long name fails now, not after an hour of solving); the caller writes ``tmp_path``
    (possibly in many pieces, e.g. a streamed PC2); ``commit()`` renames every temporary onto
    its final name.  Leaving the ``with`` block without ``commit()`` -- on any error -- removes
    the temporaries and the directories created here, so a failed run leaves nothing behind
    and old files keep their contents.  Temporary names are short (``.<name prefix>.<random>
    .tmp<suffix>``) so that a final name near the file-system limit still works.
    ``suffix``: what the temporary name must end with (e.g. ".npz" for ``np.savez``); default
    the final extension.  OSErrors become one-line FileFormatErrors naming the final path.
    """

    def __init__(self):
        self._created: list[str] = []
        self._temps: list[tuple[str, str]] = []
        self._done = False

    def add(self, final, suffix: str | None = None) -> str:
        final = os.fspath(final)
        try:
            d = os.path.dirname(os.path.abspath(final))
            missing = []
            while not os.path.isdir(d):
                missing.append(d)
                d = os.path.dirname(d)
            for m in reversed(missing):
                os.mkdir(m)
                self._created.append(m)
            d, base = os.path.split(os.path.abspath(final))
            ext = os.path.splitext(base)[1] if suffix is None else suffix
            fd, tmp = tempfile.mkstemp(prefix="." + base[:32] + ".", suffix=".tmp" + ext[:16],
                                       dir=d)
            os.close(fd)
            self._temps.append((tmp, final))
            os.chmod(tmp, _default_file_mode())  # mkstemp makes 0600; outputs are shared (farms)
        except OSError as exc:
            raise _write_error(final, exc) from None
        return tmp

    def write(self, tmp: str, write) -> None:
        """Call ``write(tmp)``; an OSError (disk full...) becomes one line naming the output."""
        try:
            write(tmp)
        except OSError as exc:
            final = dict(self._temps).get(tmp, tmp)
            raise _write_error(final, exc) from None

    def commit(self) -> list[str]:
        for tmp, final in self._temps:
            try:
                os.replace(tmp, final)
            except OSError as exc:
                raise _write_error(final, exc) from None
        self._done = True
        return [final for _, final in self._temps]

    def abort(self) -> None:
        for tmp, _ in self._temps:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        for d in reversed(self._created):
            with contextlib.suppress(OSError):
                os.rmdir(d)
        self._temps, self._created = [], []

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if not self._done:
            self.abort()
        return False


def write_outputs(items) -> list[str]:
    """Write several files all-or-nothing.

    ``items``: list of ``(final_path, write(tmp_path))`` or ``(final_path, write, suffix)``
    (``suffix``: what the temporary name must end with, e.g. ".npz" for ``np.savez``;
    default the final extension).  Missing directories are created;
    each file is first written to a temporary name in the final directory and
    all are renamed at the end.  On any error the temporaries -- and directories created
    here -- are removed and the error re-raised.  Returns the final paths.
    (``StagedOutputs`` does the same in steps, to stage outputs before the work.)
    """
    with StagedOutputs() as staged:
        temps = [staged.add(item[0], item[2] if len(item) > 2 else None) for item in items]
        for tmp, item in zip(temps, items):
            staged.write(tmp, item[1])
        staged.commit()
    return [item[0] for item in items]


# ============================================================================ correspond

def _add_correspond_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", required=True, metavar="SRC_REF.obj",
                   help="source reference mesh")
    p.add_argument("--target", required=True, metavar="TGT_REF.obj",
                   help="target reference mesh")
    p.add_argument("--markers", required=True, metavar="MARKERS.txt",
                   help="marker pairs, one 'source_vertex target_vertex' per line (0-based)")
    p.add_argument("--out", required=True, metavar="CORR.npz",
                   help="correspondence file to write")
    p.add_argument("--fitted", choices=("auto", "source", "target"), default=None,
                   help="which reference mesh is deformed onto the other (default auto: "
                        "the one with fewer triangles)")
    p.add_argument("--threshold", type=float, default=None, metavar="X",
                   help="largest centroid distance of a triangle pair, as a fraction of "
                        "the source bounding-box diagonal")
    p.add_argument("--w-smooth", type=float, default=None, metavar="W",
                   help="weight of the smoothness term E_S (default 1)")
    p.add_argument("--w-identity", type=float, default=None, metavar="W",
                   help="weight of the identity term E_I (default 0.001)")
    p.add_argument("--w-closest", default=None, metavar="W0,W1,...",
                   help="schedule of closest-point weights, one solve each "
                        "(default 0,1,50,500,5000)")
    p.add_argument("--max-normal-angle", type=float, default=None, metavar="DEG",
                   help="largest normal angle for closest points and pairs (default 90)")
    p.add_argument("--no-align", action="store_true",
                   help="do not pre-align the fitted mesh by the markers' similarity")
    p.add_argument("--no-orient", action="store_true",
                   help="no automatic orientation: the two reference poses already face the same "
                        "way (then fewer than 3 markers, or markers on one line, are accepted)")
    p.add_argument("--no-settle", action="store_true",
                   help="stop after the closest-point schedule (the thesis's fixed schedule); by "
                        "default its last weight repeats until the closest points stop moving")
    p.add_argument("--backend", choices=("auto", "multifrontal", "superlu", "cholespy"), default=None,
                   help="sparse Cholesky for the fitting (default auto = multifrontal)")
    p.add_argument("--coarse", default="auto", metavar="auto|off|N",
                   help="coarse-to-fine fitting through a proxy of N triangles (default auto: "
                        "a 30,000-triangle proxy when the fitted mesh has more than 60,000)")


def _coarse_option(value):
    from ..fileio import FileFormatError
    v = str(value).strip().lower()
    if v == "auto":
        return None
    if v in ("off", "0", "no", "none"):
        return False
    if v.isdigit() and int(v) >= 100:
        return int(v)
    raise FileFormatError(f"--coarse expects auto, off or a proxy triangle count >= 100, "
                          f"got '{value}'")


def _fit_settings(args):
    from ..correspondence import FitSettings
    from ..fileio import FileFormatError
    kw = {}
    if args.fitted is not None:
        kw["fitted"] = args.fitted
    if args.threshold is not None:
        kw["pair_threshold"] = args.threshold
    if args.w_smooth is not None:
        kw["w_smooth"] = args.w_smooth
    if args.w_identity is not None:
        kw["w_identity"] = args.w_identity
    if args.w_closest is not None:
        try:
            kw["w_closest"] = tuple(float(x) for x in args.w_closest.replace(" ", "").split(",")
                                    if x != "")
        except ValueError:
            raise FileFormatError(f"--w-closest expects comma-separated numbers, got "
                                  f"'{args.w_closest}'") from None
    if args.max_normal_angle is not None:
        kw["max_normal_angle_deg"] = args.max_normal_angle
    if args.no_align:
        kw["align"] = False
    if getattr(args, "no_orient", False):
        kw["orient"] = False
    if getattr(args, "no_settle", False):
        kw["settle"] = False
    if args.backend is not None:
        kw["backend"] = args.backend
    settings = FitSettings(**kw)
    if hasattr(settings, "validated"):
        settings = settings.validated()
    return settings


def _run_correspond(args) -> int:
    rep: Reporter = args.reporter
    from ..fileio import read_markers
    check_output_path(args.out, [args.source, args.target, args.markers])
    coarse = _coarse_option(getattr(args, "coarse", "auto"))
    with rep.phase("read"):
        rep.progress(f"reading '{args.source}' and '{args.target}'")
        src = read_mesh(args.source, "source reference")
        tgt = read_mesh(args.target, "target reference")
        markers = read_markers(args.markers, n_source=src.n_vertices,
                               n_target=tgt.n_vertices)
    settings = _fit_settings(args)
    from ..correspondence import fit_correspondence
    from ..correspondence import MarkerError
    with StagedOutputs() as staged:
        tmp = staged.add(args.out, ".npz")      # the output can be written: before the fit
        with rep.phase("fit"):
            try:
                corr = fit_correspondence(src.vertices, src.triangles, tgt.vertices, tgt.triangles,
                                          markers, settings=settings,
                                          progress=rep.callback("correspond"), coarse=coarse)
            except MarkerError as exc:
                if "automatic orientation off" in str(exc):  # name the flag that does it
                    raise MarkerError(f"{exc} (--no-orient)") from None
                raise
        with rep.phase("write"):
            staged.write(tmp, corr.save)
            staged.commit()
    stats = dict(getattr(corr, "stats", {}) or {})
    ft = dict(getattr(corr, "timings", {}) or {})
    iters = sorted((int(k.rsplit("_", 1)[1]), v) for k, v in ft.items()
                   if k.startswith("iteration_") and k.rsplit("_", 1)[1].isdigit())
    summary_timings = {"fit_iterations": [v for _, v in iters]}
    if "pairing" in ft:
        summary_timings["pairing"] = ft["pairing"]
    result = {
        "source": {"path": args.source, "vertices": src.n_vertices,
                   "triangles": int(src.triangles.shape[0])},
        "target": {"path": args.target, "vertices": tgt.n_vertices,
                   "triangles": int(tgt.triangles.shape[0])},
        "markers": int(markers.shape[0]),
        "fitted": getattr(corr, "fitted", None),
        "pairs": int(len(corr.pairs)),
        "coverage": stats,
        "fit_timings": ft,
        "timings": summary_timings,
        "output": args.out,
    }
    from ..correspondence.quality import coverage_sentence
    cov = coverage_sentence(stats)
    return rep.finish(result, f"wrote {args.out}: {len(corr.pairs)} triangle pairs"
                              + (f" ({cov})" if cov else ""))


# ============================================================================ transfer

def _source_map(corr, Vs, Vt):
    """(3, 3) map of the source into the target's frame (rotation and size from the markers on
    the meshes as given now); the size ratio alone for identity correspondences."""
    if corr is not None and hasattr(corr, "source_map"):
        return corr.source_map(Vs, Vt)
    return None


def _add_transfer_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", required=True, metavar="SRC_REF.obj",
                   help="source reference mesh (the poses' rest shape)")
    p.add_argument("--target", required=True, metavar="TGT_REF.obj",
                   help="target reference mesh (its faces are written to every output)")
    p.add_argument("--correspondence", required=True, metavar="CORR.npz|identity",
                   help="file from 'correspond', or 'identity' when source and target share "
                        "their topology")
    p.add_argument("--out", metavar="OUT_DIR",
                   help="directory for one OBJ per pose, named after the pose file")
    p.add_argument("--pc2", metavar="FILE", help="also (or only) write a PC2 point cache of "
                                                 "the target, one sample per pose")
    p.add_argument("--pc2-start", type=float, default=1.0, metavar="FRAME",
                   help="frame of the first PC2 sample (default 1)")
    p.add_argument("--pc2-rate", type=float, default=1.0, metavar="FRAMES",
                   help="frames between PC2 samples (default 1)")
    p.add_argument("--backend", choices=("auto", "superlu", "cholespy"), default="auto",
                   help="sparse factorization backend (default auto)")
    p.add_argument("--batch-frames", type=int, default=None, metavar="N",
                   help="poses read, solved and written per batch (default: as many as fit in "
                        f"about {STREAM_BUDGET_BYTES >> 20} MiB); memory does not grow with "
                        "the number of poses")
    p.add_argument("poses", nargs="+", metavar="SRC_POSE.obj",
                   help="posed source meshes (same vertex count and order as --source)")
    hooks = _optional_module(TRANSFER_HOOK_MODULE)
    if hooks is not None and hasattr(hooks, "add_transfer_arguments"):
        hooks.add_transfer_arguments(p)
        p.set_defaults(_transfer_hooks=hooks)


# Memory the streamed transfer may hold for frames (source poses, results, solver work per
# frame); the batch is chosen from it unless --batch-frames is given.
STREAM_BUDGET_BYTES = 256 << 20


def stream_batch_frames(n_source: int, m_source: int, n_target: int,
                        budget: int = STREAM_BUDGET_BYTES) -> int:
    """Frames per streamed batch: what fits ``budget`` bytes (float64 source pose, fourth-vertex
    offsets, right-hand sides and result per frame), a multiple of the solver's batch."""
    from ..solver.transfer import FRAME_BATCH
    per_frame = 8 * 3 * (2 * n_source + 2 * m_source + 3 * n_target)
    k = max(1, budget // max(per_frame, 1))
    return int(min(4096, max(FRAME_BATCH, k - k % FRAME_BATCH)))


def _run_transfer(args) -> int:
    rep: Reporter = args.reporter
    import numpy as np

    from ..fileio import FileFormatError, obj_faces_text, write_obj
    from ..fileio.pc2 import Pc2Writer, pc2_header
    if not args.out and not args.pc2:
        raise UsageError("give --out OUT_DIR and/or --pc2 FILE")
    if args.batch_frames is not None and args.batch_frames < 1:
        raise UsageError("--batch-frames must be at least 1")
    if args.pc2:   # the header values first: they need no file
        pc2_header(0, args.pc2_start, args.pc2_rate, len(args.poses))
    identity = args.correspondence == "identity"
    inputs = [args.source, args.target, *args.poses] + ([] if identity else
                                                        [args.correspondence])
    outs = []
    if args.out:
        names = {os.path.basename(os.fspath(p)) for p in args.poses}
        check_output_path(args.out, inputs, directory=True, names=sorted(names))
        outs = output_names(args.poses, args.out, inputs)
    if args.pc2:
        check_output_path(args.pc2, inputs)
        if os.path.abspath(args.pc2) in {os.path.abspath(o) for o in outs}:
            raise FileFormatError(f"--pc2 '{args.pc2}' collides with an OBJ output")

    k = len(args.poses)
    with rep.phase("read"):
        rep.progress(f"reading '{args.source}', '{args.target}' and {k} pose file(s)")
        src = read_mesh(args.source, "source reference")
        tgt = read_mesh(args.target, "target reference")
        batch = args.batch_frames or stream_batch_frames(src.n_vertices, len(src.triangles),
                                                         tgt.n_vertices)
        if k <= batch:      # one batch: read (and fully validate) everything now
            frames = read_poses(args.poses, src, "source pose", rep)
        else:               # stream: cheap pass over every pose now, full reads batch by batch
            frames = PoseSequence(args.poses, src, "source pose", rep)
    if args.pc2:
        pc2_header(tgt.n_vertices, args.pc2_start, args.pc2_rate, k)

    corr = None
    with rep.phase("correspondence"):
        if identity:
            if src.n_vertices != tgt.n_vertices or not np.array_equal(src.triangles,
                                                                      tgt.triangles):
                raise FileFormatError(
                    "--correspondence identity needs source and target with the same "
                    f"topology (source {src.n_vertices} vertices / {len(src.triangles)} "
                    f"triangles, target {tgt.n_vertices} / {len(tgt.triangles)}, or "
                    "different faces)")
            pairs = None
        else:
            from ..correspondence import Correspondence
            corr = Correspondence.load(args.correspondence, src.vertices, src.triangles,
                                       tgt.vertices, tgt.triangles)
            pairs = corr.pairs
    args._source_map = _source_map(corr, src.vertices, tgt.vertices)  # also read by the edit hook

    hooks = getattr(args, "_transfer_hooks", None)
    if hooks is not None and hasattr(hooks, "prepare_transfer_frames"):
        with rep.phase("edit"):
            frames = hooks.prepare_transfer_frames(args, src, frames, list(args.poses), rep)

    target_frames = None
    if hooks is not None and hasattr(hooks, "transfer_target_frames"):
        with rep.phase("edit"):
            target_frames = hooks.transfer_target_frames(args, src, tgt, pairs, frames, rep)

    faces = obj_faces_text(tgt.polygons, tgt.n_vertices) if outs else ""
    from ..solver import TransferSolver
    with StagedOutputs() as staged:
        # every output exists (empty, under a temporary name) before the solve starts
        obj_tmps = [staged.add(o) for o in outs]
        pc2_tmp = staged.add(args.pc2) if args.pc2 else None
        with rep.phase("setup"):
            rep.progress("building and factoring the transfer system")
            solver = TransferSolver(tgt.vertices, tgt.triangles, pairs,
                                    source_vertices=src.vertices, source_triangles=src.triangles,
                                    target_frames=target_frames, backend=args.backend,
                                    source_map=args._source_map)
        report = rep.callback("transfer")
        with contextlib.ExitStack() as stack:
            pc2 = None
            if pc2_tmp is not None:
                try:
                    pc2 = stack.enter_context(Pc2Writer(pc2_tmp, tgt.n_vertices, k,
                                                        args.pc2_start, args.pc2_rate))
                except OSError as exc:
                    raise _write_error(args.pc2, exc) from None
            for start in range(0, k, batch):
                stop = min(k, start + batch)
                with rep.phase("read"):
                    X = frames[start:stop]
                with rep.phase("solve"):
                    def progress(fraction, message="", start=start, kb=stop - start):
                        done = start + int(round(float(fraction) * kb))
                        report(done / k, f"solved frame {done} of {k}")
                    result = solver.transfer(X, progress=progress)
                if not np.isfinite(result).all():  # the solver guarantees this; never write NaN
                    raise FileFormatError("the transfer produced non-finite coordinates")
                with rep.phase("write"):
                    for j, tmp in enumerate(obj_tmps[start:stop]):
                        staged.write(tmp, lambda t, Y=result[j]: write_obj(t, Y, faces_text=faces))
                    if pc2 is not None:
                        try:
                            pc2.write(result)
                        except OSError as exc:
                            raise _write_error(args.pc2, exc) from None
                del X, result
            if pc2 is not None:
                try:
                    pc2.close()
                except OSError as exc:
                    raise _write_error(args.pc2, exc) from None
        with rep.phase("write"):
            rep.progress(f"writing {len(outs) + bool(args.pc2)} file(s)")
            written = staged.commit()

    st = dict(getattr(solver, "timings", {}))
    # "solve" holds the one-off source operators ("prepare", first call) and k frames
    prepare = float(st.get("prepare") or 0.0)
    per_frame = max(rep.timings["solve"] - prepare, 0.0) / k
    timings = {"factor": st.get("factor"), "build": st.get("build"), "prepare": prepare,
               "precompute": rep.timings["setup"] + prepare, "solve_per_frame": per_frame,
               "rhs_per_frame": st.get("rhs", 0.0) / k,
               "backsolve_per_frame": st.get("solve", 0.0) / k,
               "place_per_frame": st.get("place", 0.0) / k}
    out = {
        "source": {"path": args.source, "vertices": src.n_vertices,
                   "triangles": int(src.triangles.shape[0])},
        "target": {"path": args.target, "vertices": tgt.n_vertices,
                   "triangles": int(tgt.triangles.shape[0])},
        "correspondence": "identity" if identity else args.correspondence,
        "poses": k,
        "backend": getattr(solver, "backend", args.backend),
        "pairs": int(len(solver.pairs)),
        "n_degenerate": int(getattr(solver, "n_degenerate", 0)),
        "coverage": dict(getattr(corr, "stats", {}) or {}) if corr is not None else {},
        "solver_timings": st,
        "timings": timings,
        "outputs": [o for o in written if o != args.pc2],
        "pc2": args.pc2,
    }
    where = f" to {args.out}" if args.out else ""
    pc2 = f" and {args.pc2}" if args.pc2 else ""
    return rep.finish(out, f"wrote {len(outs)} pose(s){where}{pc2} "
                           f"({per_frame * 1000:.1f} ms per frame)")


# ============================================================================ join-pc2

def _add_join_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, metavar="FILE", help="joined PC2 file to write")
    p.add_argument("chunks", nargs="+", metavar="CHUNK.pc2",
                   help="PC2 chunks (any order; sorted by start frame; must be contiguous)")


def _run_join(args) -> int:
    rep: Reporter = args.reporter
    from ..fileio import join_pc2
    check_output_path(args.out, args.chunks)
    with rep.phase("join"):
        h = join_pc2(args.out, args.chunks)
    end = h.start + (h.num_samples - 1) * h.sample_rate
    return rep.finish({"output": args.out, "chunks": len(args.chunks),
                       "points": h.num_points, "samples": h.num_samples,
                       "start": h.start, "sample_rate": h.sample_rate},
                      f"wrote {args.out}: {h.num_samples} samples x {h.num_points} points, "
                      f"frames {h.start:g}..{end:g}")


_BUILTIN = {
    "correspond": (_add_correspond_arguments, _run_correspond),
    "transfer": (_add_transfer_arguments, _run_transfer),
    "join-pc2": (_add_join_arguments, _run_join),
}


# ============================================================================ main

def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (timings, statistics, outputs) on stdout")
    p.add_argument("--json-out", metavar="FILE", default=None,
                   help="also write that JSON object to FILE (atomically; the reliable way to "
                        "read it where other programs print on stdout, e.g. inside Blender)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")


def check_json_out(args) -> None:
    """Refuse a ``--json-out`` path that cannot be written, before any work."""
    path = getattr(args, "json_out", None)
    if path is not None:
        check_output_path(path)


def build_parser(argv, prog: str = PROG, subcommands=None):
    """The argument parser, with arguments only for the subcommand named in ``argv``.

    Returns ``(parser, name, run)``; ``run`` is None when no subcommand is chosen.
    """
    registry = dict(SUBCOMMANDS if subcommands is None else subcommands)
    parser = _Parser(prog=prog, description="Deformation transfer (Sumner & Popovic 2004) "
                     "and animation editing on OBJ files.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                parser_class=_Parser)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    run = None
    for name, (module, help_text) in registry.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name != chosen:
            continue
        if module is None:
            add, run = _BUILTIN[name]
        else:
            mod = _optional_module(module)
            if mod is None:
                raise UsageError(f"the '{name}' command is not available in this "
                                 f"installation (module {module} is missing)")
            add, run = mod.add_arguments, mod.run
        add(sp)
        _add_common(sp)
    return parser, chosen if chosen in registry else None, run


def main(argv=None, prog: str = PROG, subcommands=None, stdout=None, stderr=None) -> int:
    """Run the command line; returns the exit status (never calls ``sys.exit``).

    ``argv``: arguments without the program name (default ``sys.argv[1:]``); ``prog``:
    name used in messages; ``subcommands``: registry replacing ``SUBCOMMANDS`` (e.g. for
    Blender's ``--command`` wrapper).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    err = stderr if stderr is not None else sys.stderr
    try:
        parser, name, run = build_parser(argv, prog, subcommands)
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:          # --help
            return int(exc.code or 0)
        if run is None:
            parser.print_help(err)
            return EXIT_BAD_INPUT
        json_mode = bool(getattr(args, "json", False))
        check_json_out(args)
        args.reporter = Reporter(name, json_mode, getattr(args, "quiet", False),
                                 stdout=stdout if stdout is not None else sys.stdout,
                                 stderr=err, json_out=getattr(args, "json_out", None))
        args.prog = prog
        # under --json nothing but the one JSON object may reach stdout: stray prints of
        # the core or of a plug-in go to stderr
        with contextlib.redirect_stdout(err) if json_mode else contextlib.nullcontext():
            code = run(args)
        return EXIT_OK if code is None else int(code)
    except UsageError as exc:
        print(f"{prog}: error: {_one_line(exc)}", file=err, flush=True)
        return EXIT_BAD_INPUT
    except (ValueError, OSError) as exc:
        msg = _one_line(exc)
        if isinstance(exc, OSError) and getattr(exc, "filename", None) and \
                str(exc.filename) not in msg:
            msg = f"{msg}: '{exc.filename}'"
        print(f"{prog}: error: {msg}", file=err, flush=True)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: error: interrupted; nothing was written", file=err, flush=True)
        return EXIT_INTERRUPTED
    except Exception as exc:
        # Cancelled from a progress callback, or a bug: still one line, nothing written.
        if exc.__class__.__name__ == "Cancelled":
            print(f"{prog}: error: cancelled; nothing was written", file=err, flush=True)
            return EXIT_INTERRUPTED
        raise


if __name__ == "__main__":
    sys.exit(main())
