"""What every front end shares (no bpy): the usage error and its parser, the one-line message,
the ``Reporter`` (progress, phases, ``--json``), reading OBJ meshes and poses with their checks, and
the output checks and all-or-nothing writing (``check_output_path``, ``StagedOutputs``,
``write_outputs``).  Used by the command line (:mod:`.cli`), its plug-in subcommands
(:mod:`.edit`, :mod:`.demo.cli`) and the headless Blender commands (:mod:`.headless`); the
conventions are in :mod:`.cli`'s docstring and docs/ARCHITECTURE.md ("CLI").
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time

from ..solver.errors import DeformationTransferError

PROG = "deformation-transfer"
EXIT_OK, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 2, 130


class UsageError(DeformationTransferError):
    """Bad command line (raised instead of argparse printing usage and exiting)."""


class Parser(argparse.ArgumentParser):
    """argparse that raises UsageError instead of printing the usage and exiting."""

    def error(self, message):
        raise UsageError(message)


def error_line(exc: BaseException) -> str:
    """The one line a front end prints for an input error: ``one_line(exc)``, and the file name
    of an OSError that does not name it already."""
    msg = one_line(exc)
    if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in msg:
        msg = f"{msg}: '{exc.filename}'"
    return msg


def one_line(msg) -> str:
    """``msg`` (an exception or text) as one line; the class name when it is empty."""
    text = " ".join(str(msg).split())
    return text or msg.__class__.__name__


# ============================================================================ out of memory

_PHASE_WORDS = {"read": "reading the inputs", "fit": "fitting the correspondence",
                "setup": "building and factoring the transfer system",
                "solve": "solving the poses", "write": "writing the outputs",
                "correspondence": "loading the correspondence", "edit": "carrying the edit",
                "join": "joining the point caches"}
_MEMORY_HINTS = {
    "correspond": "try a smaller coarse proxy (--coarse 20000) or close other programs",
    "transfer": "try fewer frames per batch (--batch-frames 8) or close other programs",
    "edit": "try fewer poses at a time or close other programs",
}


_LATEST = object()


def out_of_memory_line(command: str | None, reporter=_LATEST,
                       nothing: str = "nothing was written") -> str:
    """The one line a front end prints for a MemoryError: what ran out (the phase running in
    ``reporter``, default the Reporter made last, and the size of the meshes), a hint for
    ``command``, and ``nothing`` (what was left unchanged)."""
    rep = Reporter.latest if reporter is _LATEST else reporter
    phase = None
    if rep is not None:
        phase = rep.failed_in or (rep.phases[-1] if rep.phases else None)
    where = f" while {_PHASE_WORDS.get(phase, phase)}" if phase else ""
    size = f" ({rep.size})" if rep is not None and rep.size else ""
    hint = _MEMORY_HINTS.get(command or "", "close other programs or use smaller meshes")
    return f"out of memory{where}{size}: {hint}; {nothing}"


# ============================================================================ reporting

class Reporter:
    """Progress on stderr, phase timings, and the final stdout output of a subcommand.

    ``with reporter.phase("read"):`` accumulates seconds in ``reporter.timings["read"]``;
    ``reporter.progress(msg)`` prints ``deformation-transfer: msg`` on stderr (unless
    quiet); ``reporter.callback(label)`` gives a core-style ``progress(fraction, message)``
    function; ``reporter.finish(result, summary)`` prints the JSON object (with
    ``timings`` added) under ``--json``, else the summary, and returns 0.
    ``phases``: the phases running now (innermost last), ``failed_in``: the innermost phase an
    exception left, ``size``: what the command works on; they word an out-of-memory line
    (``out_of_memory_line``).
    """

    latest = None    # the Reporter made last (what out_of_memory_line words by default)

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
        self.phases: list[str] = []      # the phases running now, innermost last
        self.failed_in: str | None = None  # the innermost phase an exception left
        self.size = ""                   # what the command works on, for messages: "N vertices"
        Reporter.latest = self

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
        self.phases.append(name)
        try:
            yield
        except BaseException:
            if self.failed_in is None:       # the innermost phase an error left
                self.failed_in = name
            raise
        finally:
            self.phases.pop()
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
    """One pose OBJ checked against ``reference`` -> (n, 3) float64 (``fileio.read_obj_pose``:
    faces byte for byte the reference's are not parsed again)."""
    from ..fileio import FileFormatError, read_obj_pose
    V, same = read_obj_pose(p, reference, f"{what} file")
    check_coordinates(V, f"{what} file '{p}'")
    if V.shape[0] != reference.n_vertices:
        raise FileFormatError(
            f"{what} file '{p}' has {V.shape[0]} vertices but its reference "
            f"'{reference.path}' has {reference.n_vertices}")
    if same is False:
        raise FileFormatError(f"{what} file '{p}' has different faces from its reference "
                              f"'{reference.path}' (vertex order or topology changed)")
    return V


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


def write_error(final, exc):
    """A one-line FileFormatError for an OSError while writing ``final``."""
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
            raise write_error(final, exc) from None
        return tmp

    def write(self, tmp: str, write) -> None:
        """Call ``write(tmp)``; an OSError (disk full...) becomes one line naming the output."""
        try:
            write(tmp)
        except OSError as exc:
            final = dict(self._temps).get(tmp, tmp)
            raise write_error(final, exc) from None

    def commit(self) -> list[str]:
        for tmp, final in self._temps:
            try:
                os.replace(tmp, final)
            except OSError as exc:
                raise write_error(final, exc) from None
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


def check_json_out(args) -> None:
    """Refuse a ``--json-out`` path that cannot be written, before any work."""
    if args.json_out is not None:
        check_output_path(args.json_out)
