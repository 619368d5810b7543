"""The ``deformation-transfer`` command (no bpy): argparse subcommands on OBJ files.

    deformation-transfer correspond --source SRC_REF.obj --target TGT_REF.obj \\
        --markers MARKERS.txt --out CORR.npz [--fitted auto|source|target] [--threshold X] ...
    deformation-transfer transfer --source SRC_REF.obj --target TGT_REF.obj \\
        --correspondence CORR.npz|identity --out OUT_DIR [--pc2 FILE] SRC_POSE_1.obj ...
    deformation-transfer join-pc2 --out ALL.pc2 CHUNK_1.pc2 CHUNK_2.pc2 ...
    deformation-transfer edit ...     (frontends/edit.py)
    deformation-transfer demo ...     (frontends/demo/cli.py)

Shared front-end pieces (reporter, mesh and pose reading, output checks and staging) live in
``frontends/common.py``.

Conventions shared by every subcommand (plug-ins included, see ``SUBCOMMANDS``):
* exit status 0 on success, 2 on bad input with ONE line ``deformation-transfer: error: ...``
  on stderr, 130 when interrupted;
* progress lines go to stderr (``--quiet`` silences them); ``--json`` prints exactly one
  JSON object on stdout (phase timings in seconds, statistics, paths written), otherwise a
  short human summary goes to stdout;
* every input is read and validated before anything is written, and outputs are written
  to temporary names and renamed at the end, so a failed run leaves no output file.

``main()`` imports nothing heavy: only the error family (``solver.errors``; the ``solver`` package
loads its numerical modules on first use) before a subcommand is chosen; numpy/scipy and the rest
of the core are imported by the chosen subcommand.
Errors: every bad input is a ``DeformationTransferError`` (the project's one error root,
``UsageError`` included) or an ``OSError``; each becomes one ``error:`` line and exit status 2.
A ``MemoryError`` anywhere also ends in one line (``out of memory while <phase> (<sizes>): <hint>;
nothing was written``) and exit status 2: the outputs are staged, so none is left behind.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import os
import sys

from ..solver.errors import Cancelled, DeformationTransferError
from .common import (EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, PROG, Parser, PoseSequence,
                     Reporter, StagedOutputs, UsageError, check_json_out, check_output_path,
                     error_line, out_of_memory_line, output_names, read_mesh, read_poses,
                     write_error)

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


# ============================================================================ correspond

def _add_correspond_arguments(p: argparse.ArgumentParser) -> None:
    from ..solver.sparse import BACKENDS   # here, not at the top: numpy/scipy load with a subcommand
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
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="sparse Cholesky for the fitting (default auto: multifrontal, the fitting "
                        "refactors its matrix every step; see solver/sparse.py)")
    p.add_argument("--coarse", default="auto", metavar="auto|off|N",
                   help="coarse-to-fine fitting through a proxy of N triangles (default auto: "
                        "a 20,000-triangle proxy when the fitted mesh has more than 60,000; a mesh "
                        "onto one of more than 120,000 goes through that one's proxy; off: the "
                        "direct fit)")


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


def _sizes(src, tgt, poses: int | None = None) -> str:
    """What a command works on, for its out-of-memory line."""
    text = (f"source {src.n_vertices:,} vertices / {len(src.triangles):,} triangles, "
            f"target {tgt.n_vertices:,} / {len(tgt.triangles):,}")
    return text if poses is None else f"{text}, {poses} pose(s)"


def _fit_settings(args):
    """The validated FitSettings of the correspond options (the core's one parser)."""
    from ..correspondence import parse_fit_settings
    return parse_fit_settings(fitted=args.fitted, pair_threshold=args.threshold, w_smooth=args.w_smooth,
                              w_identity=args.w_identity, w_closest=args.w_closest,
                              max_normal_angle_deg=args.max_normal_angle,
                              align=False if args.no_align else None, orient=False if args.no_orient else None,
                              settle=False if args.no_settle else None, backend=args.backend)


def _run_correspond(args) -> int:
    rep: Reporter = args.reporter
    from ..fileio import read_markers
    check_output_path(args.out, [args.source, args.target, args.markers])
    coarse = _coarse_option(args.coarse)
    with rep.phase("read"):
        rep.progress(f"reading '{args.source}' and '{args.target}'")
        src = read_mesh(args.source, "source reference")
        tgt = read_mesh(args.target, "target reference")
        markers = read_markers(args.markers, n_source=src.n_vertices,
                               n_target=tgt.n_vertices)
        rep.size = _sizes(src, tgt)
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
    stats = dict(corr.stats)
    ft = dict(corr.timings)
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
        "fitted": corr.fitted,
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

def _add_transfer_arguments(p: argparse.ArgumentParser) -> None:
    from ..solver.sparse import BACKENDS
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
    p.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="sparse factorization backend (default auto: cholespy if installed, else "
                        "superlu; see solver/sparse.py)")
    p.add_argument("--batch-frames", type=int, default=None, metavar="N",
                   help="poses read, solved and written per batch (default: as many as fit in "
                        f"about {STREAM_BUDGET_BYTES >> 20} MiB); memory does not grow with "
                        "the number of poses")
    p.add_argument("poses", nargs="+", metavar="SRC_POSE.obj",
                   help="posed source meshes (same vertex count and order as --source)")
    from . import edit
    edit.add_transfer_arguments(p)                     # --edit, --edit-mode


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
    identity, inputs, outs = _check_transfer_outputs(args)
    k = len(args.poses)
    with rep.phase("read"):
        rep.progress(f"reading '{args.source}', '{args.target}' and {k} pose file(s)")
        src = read_mesh(args.source, "source reference")
        tgt = read_mesh(args.target, "target reference")
        rep.size = _sizes(src, tgt, k)
        batch = args.batch_frames or stream_batch_frames(src.n_vertices, len(src.triangles),
                                                         tgt.n_vertices)
        if k <= batch:      # one batch: read (and fully validate) everything now
            frames = read_poses(args.poses, src, "source pose", rep)
        else:               # stream: cheap pass over every pose now, full reads batch by batch
            frames = PoseSequence(args.poses, src, "source pose", rep)
    if args.pc2:
        from ..fileio.pc2 import pc2_header
        pc2_header(tgt.n_vertices, args.pc2_start, args.pc2_rate, k)
    with rep.phase("correspondence"):
        corr, pairs = _transfer_pairs(args, src, tgt, identity)
    source_map = None if corr is None else corr.source_map(src.vertices, tgt.vertices)
    target_frames = _edited_target_frames(args, src, tgt, pairs, frames, source_map, rep)
    solver, written = _solve_and_write(args, rep, src, tgt, pairs, frames, batch, outs,
                                       target_frames, source_map)
    return _finish_transfer(args, rep, src, tgt, corr, solver, outs, written, identity)


def _check_transfer_outputs(args):
    """The options and every output checked before any read (nothing needs a file yet).
    Returns ``(identity, inputs, outs)``: the identity correspondence asked for, the input
    paths, the OBJ output paths (``OUT_DIR/<pose file name>``)."""
    from ..fileio import FileFormatError
    from ..fileio.pc2 import pc2_header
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
    return identity, inputs, outs


def _transfer_pairs(args, src, tgt, identity):
    """``(corr, pairs)``: the loaded Correspondence and its (K, 2) pairs, or ``(None, None)``
    for ``--correspondence identity`` (which needs the same topology)."""
    import numpy as np

    from ..fileio import FileFormatError
    if identity:
        if src.n_vertices != tgt.n_vertices or not np.array_equal(src.triangles, tgt.triangles):
            raise FileFormatError(
                "--correspondence identity needs source and target with the same "
                f"topology (source {src.n_vertices} vertices / {len(src.triangles)} "
                f"triangles, target {tgt.n_vertices} / {len(tgt.triangles)}, or "
                "different faces)")
        return None, None
    from ..correspondence import Correspondence
    corr = Correspondence.load(args.correspondence, src.vertices, src.triangles,
                               tgt.vertices, tgt.triangles)
    return corr, corr.pairs


def _edited_target_frames(args, src, tgt, pairs, frames, source_map, rep):
    """``transfer --edit``: the target reference frames (m_t, 3, 3) carrying the edit of one
    source pose (``edit.py``), or None without ``--edit``.  The edit is read and checked here,
    after every other input and before anything is written."""
    from . import edit
    with rep.phase("edit"):
        source_edit = edit.read_transfer_edit(args, src, list(args.poses))
    if source_edit is None:
        return None
    with rep.phase("edit"):
        return edit.transfer_target_frames(args, src, tgt, pairs, frames, source_edit,
                                           source_map, rep)


def _solve_and_write(args, rep, src, tgt, pairs, frames, batch, outs, target_frames, source_map):
    """Factor the transfer system, then read, solve and write the poses batch by batch into
    staged outputs (created empty before the solve; renamed only when every batch is written).
    Returns ``(solver, written paths)``."""
    from ..fileio import obj_faces_text
    from ..solver import TransferSolver
    faces = obj_faces_text(tgt.polygons, tgt.n_vertices) if outs else ""
    with StagedOutputs() as staged:
        # every output exists (empty, under a temporary name) before the solve starts
        obj_tmps = [staged.add(o) for o in outs]
        pc2_tmp = staged.add(args.pc2) if args.pc2 else None
        with rep.phase("setup"):
            rep.progress("building and factoring the transfer system")
            solver = TransferSolver(tgt.vertices, tgt.triangles, pairs,
                                    source_vertices=src.vertices, source_triangles=src.triangles,
                                    target_frames=target_frames, backend=args.backend,
                                    source_map=source_map)
        with contextlib.ExitStack() as stack:
            pc2 = None
            if pc2_tmp is not None:
                from ..fileio.pc2 import Pc2Writer
                pc2 = _pc2_step(args.pc2, lambda: stack.enter_context(
                    Pc2Writer(pc2_tmp, tgt.n_vertices, len(frames), args.pc2_start,
                              args.pc2_rate)))
            _transfer_batches(args, rep, solver, frames, batch, staged, obj_tmps, faces, pc2)
            if pc2 is not None:
                _pc2_step(args.pc2, pc2.close)
        with rep.phase("write"):
            rep.progress(f"writing {len(outs) + bool(args.pc2)} file(s)")
            written = staged.commit()
    return solver, written


def _pc2_step(path, step):
    """``step()`` with an OSError (disk full...) turned into one line naming the PC2 output."""
    try:
        return step()
    except OSError as exc:
        raise write_error(path, exc) from None


def _transfer_batches(args, rep, solver, frames, batch, staged, obj_tmps, faces, pc2):
    """Read, solve and write ``frames`` (an array or a lazy ``PoseSequence``, k poses) ``batch``
    poses at a time: one OBJ per pose into its staged temporary, and/or the open PC2 writer."""
    import numpy as np

    from ..fileio import FileFormatError, write_obj
    k = len(frames)
    report = rep.callback("transfer")
    # one output array for every batch, and the solver's scratch kept between them (streaming):
    # after the first batch no solve touches new memory; both are written out before the next.
    # One BLAS thread throughout: OpenBLAS's workers spin after a threaded product, on the cores
    # the back-substitution's threads use next.
    from ..solver.sparse import single_threaded_blas
    solved = np.empty((min(batch, k), solver.n, 3))
    with solver.streaming(), single_threaded_blas():
        for start in range(0, k, batch):
            stop = min(k, start + batch)
            with rep.phase("read"):
                X = frames[start:stop]
            with rep.phase("solve"):
                def progress(fraction, message="", start=start, kb=stop - start):
                    done = start + int(round(float(fraction) * kb))
                    report(done / k, f"solved frame {done} of {k}")
                result = solver.transfer(X, progress=progress, out=solved[:stop - start])
            if not np.isfinite(result).all():  # the solver guarantees this; never write NaN
                raise FileFormatError("the transfer produced non-finite coordinates")
            with rep.phase("write"):
                for j, tmp in enumerate(obj_tmps[start:stop]):
                    staged.write(tmp, lambda t, Y=result[j]: write_obj(t, Y, faces_text=faces))
                if pc2 is not None:
                    _pc2_step(args.pc2, lambda: pc2.write(result))
            del X, result


def _finish_transfer(args, rep, src, tgt, corr, solver, outs, written, identity) -> int:
    """The result object (``--json``) and the summary line of ``transfer``."""
    k = len(args.poses)
    st = dict(solver.timings)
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
        "backend": solver.backend,
        "pairs": int(len(solver.pairs)),
        "n_degenerate": int(solver.n_degenerate),
        "coverage": dict(corr.stats) if corr is not None else {},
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


def build_parser(argv, prog: str = PROG, subcommands=None):
    """The argument parser, with arguments only for the subcommand named in ``argv``.

    Returns ``(parser, name, run)``; ``run`` is None when no subcommand is chosen.
    """
    registry = dict(SUBCOMMANDS if subcommands is None else subcommands)
    parser = Parser(prog=prog, description="Deformation transfer (Sumner & Popovic 2004) "
                     "and animation editing on OBJ files.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND",
                                parser_class=Parser)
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
    name = reporter = None
    try:
        parser, name, run = build_parser(argv, prog, subcommands)
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:          # --help
            return int(exc.code or 0)
        if run is None:
            parser.print_help(err)
            return EXIT_BAD_INPUT
        json_mode = args.json
        check_json_out(args)
        args.reporter = reporter = Reporter(name, json_mode, args.quiet,
                                            stdout=stdout if stdout is not None else sys.stdout,
                                            stderr=err, json_out=args.json_out)
        args.prog = prog
        # under --json nothing but the one JSON object may reach stdout: stray prints of
        # the core or of a plug-in go to stderr
        with contextlib.redirect_stdout(err) if json_mode else contextlib.nullcontext():
            code = run(args)
        return EXIT_OK if code is None else int(code)
    except (DeformationTransferError, OSError) as exc:
        print(f"{prog}: error: {error_line(exc)}", file=err, flush=True)
        return EXIT_BAD_INPUT
    except MemoryError:   # the outputs are staged: a failed run leaves none
        print(f"{prog}: error: {out_of_memory_line(name, reporter)}", file=err, flush=True)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{prog}: error: interrupted; nothing was written", file=err, flush=True)
        return EXIT_INTERRUPTED
    except Cancelled:  # from a progress callback: nothing was written
        print(f"{prog}: error: cancelled; nothing was written", file=err, flush=True)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
