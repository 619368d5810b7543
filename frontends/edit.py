"""``deformation-transfer edit`` (animation editing) and the ``--edit`` option of ``transfer``; no bpy.

    deformation-transfer edit --reference REF.obj --edit POSE_K.obj=EDITED_K.obj [--edit ...]
        [--mode posed|reference] [--backend auto|superlu|cholespy] --out OUT_DIR POSE_1.obj ...

rebuilds every pose with the edit(s), one OBJ per pose in OUT_DIR named after it (faces of
REF.obj). ``transfer ... --edit SOURCE_POSE.obj=EDITED.obj`` transfers with the edit of that source
pose carried onto the target (thesis 4.4.4). Plug-in interface of ``cli.py``: ``add_arguments`` /
``run`` and the transfer hooks ``add_transfer_arguments`` / ``prepare_transfer_frames`` /
``transfer_target_frames``. Everything is read and checked before anything is written.
"""
from __future__ import annotations

import os

from .cli import StagedOutputs, check_output_path, output_names, read_mesh, read_poses
from ..fileio import FileFormatError


def _parse_edit(spec: str):
    if "=" not in spec:
        raise FileFormatError(f"--edit '{spec}' must be POSE.obj=EDITED.obj")
    pose, edited = spec.split("=", 1)
    if not pose or not edited:
        raise FileFormatError(f"--edit '{spec}' must be POSE.obj=EDITED.obj")
    return pose, edited


def _pose_index(pose: str, pose_paths, option="--edit"):
    real = os.path.realpath(pose)
    for i, p in enumerate(pose_paths):
        if p == pose or os.path.realpath(p) == real:
            return i
    raise FileFormatError(f"{option} names the pose '{pose}', which is not in the list of pose files")


def _read_edited(path: str, reference, what: str):
    m = read_mesh(path, what, need_faces=False)
    if m.n_vertices != reference.n_vertices:
        raise FileFormatError(f"{what} '{path}' has {m.n_vertices} vertices but its reference "
                              f"'{reference.path}' has {reference.n_vertices}")
    if m.n_polygons and not m.same_faces(reference):
        raise FileFormatError(f"{what} '{path}' has different faces from its reference '{reference.path}'")
    return m.vertices


# ============================================================================ edit

def add_arguments(p) -> None:
    p.add_argument("--reference", required=True, metavar="REF.obj",
                   help="reference (rest) pose of the animation; its faces are written to every output")
    p.add_argument("--edit", action="append", required=True, metavar="POSE_K.obj=EDITED_K.obj",
                   help="an edited frame: a pose from the list and its edited version (repeat for "
                        "several keyframes; frames between two keyframes blend their edits)")
    p.add_argument("--mode", choices=("posed", "reference"), default="posed",
                   help="posed (default): the edited frame is reproduced exactly; reference: the "
                        "thesis's edit in the reference pose's space")
    p.add_argument("--backend", choices=("auto", "superlu", "cholespy"), default="auto",
                   help="sparse factorization backend (default auto)")
    p.add_argument("--out", required=True, metavar="OUT_DIR",
                   help="directory for one OBJ per pose, named after the pose file")
    p.add_argument("poses", nargs="+", metavar="POSE.obj",
                   help="the animation's poses in frame order (same vertex count and order as --reference)")


def run(args) -> int:
    rep = args.reporter
    import numpy as np

    from ..fileio import write_obj
    from ..editing.propagate import EditPropagator
    specs = [_parse_edit(s) for s in args.edit]
    inputs = [args.reference, *args.poses, *(e for _, e in specs)]
    check_output_path(args.out, inputs, directory=True)
    outs = output_names(args.poses, args.out, inputs)
    keys = {}
    for pose, edited in specs:
        i = _pose_index(pose, args.poses)
        if i in keys:
            raise FileFormatError(f"pose '{pose}' is edited twice (--edit)")
        keys[i] = edited
    with rep.phase("read"):
        rep.progress(f"reading '{args.reference}', {len(args.poses)} pose(s) and {len(keys)} edit(s)")
        ref = read_mesh(args.reference, "reference")
        frames = read_poses(args.poses, ref, "pose", rep)
        edits = {i: _read_edited(path, ref, "edited file") for i, path in keys.items()}
    from ..fileio.obj import obj_faces_text
    faces = obj_faces_text(ref.polygons, ref.n_vertices)
    with StagedOutputs() as staged:
        temps = [staged.add(out) for out in outs]       # outputs can be written: before the solve
        with rep.phase("setup"):
            rep.progress("building and factoring the editing system")
            ep = EditPropagator(ref.vertices, ref.triangles, frames, edits, mode=args.mode,
                                backend=args.backend)
        with rep.phase("solve"):
            result = ep.propagate(progress=rep.callback("edit"))
        if not np.isfinite(result).all():
            raise FileFormatError("the edit produced non-finite coordinates")
        with rep.phase("write"):
            rep.progress(f"writing {len(temps)} file(s)")
            for tmp, X in zip(temps, result):
                staged.write(tmp, lambda t, X=X: write_obj(t, X, faces_text=faces))
            written = staged.commit()
    k = len(frames)
    t = ep.timings
    out = {
        "reference": {"path": args.reference, "vertices": ref.n_vertices,
                      "triangles": int(ref.triangles.shape[0])},
        "poses": k, "edits": {args.poses[i]: p for i, p in sorted(keys.items())},
        "mode": args.mode, "formulation": ep.formulation, "backend": ep.backend,
        "edited_triangles": int(len(ep.subset)),
        "edit_timings": dict(t),
        "timings": {"gradients": t.get("gradients"), "edit": t.get("edit"), "build": t.get("build"),
                    "factor": t.get("factor"), "solve_per_frame": rep.timings["solve"] / k},
        "outputs": written,
    }
    return rep.finish(out, f"wrote {k} edited pose(s) to {args.out} "
                           f"({rep.timings['solve'] / k * 1000:.1f} ms per frame)")


# ============================================================================ transfer --edit

def add_transfer_arguments(p) -> None:
    p.add_argument("--edit", metavar="SRC_POSE.obj=EDITED.obj", default=None,
                   help="carry an edit of one source pose onto the target (thesis 4.4.4)")
    p.add_argument("--edit-mode", choices=("posed", "reference"), default="posed",
                   help="space of the --edit (default posed)")


def prepare_transfer_frames(args, source, frames, pose_paths, reporter):
    """Validate and read ``--edit`` (nothing is written yet); the frames are returned unchanged."""
    args._edit_pose = None
    if not getattr(args, "edit", None):
        return frames
    pose, edited = _parse_edit(args.edit)
    i = _pose_index(pose, pose_paths)
    args._edit_pose = (i, _read_edited(edited, source, "edited source file"))
    return frames


def transfer_target_frames(args, source, target, pairs, frames, reporter):
    """Target reference frames (m_t, 3, 3) carrying the ``--edit``, or None (no edit / moves nothing)."""
    if getattr(args, "_edit_pose", None) is None:
        return None
    from ..editing.transfer_edit import transfer_edit_frames
    i, edited = args._edit_pose
    reporter.progress(f"carrying the edit of '{args.poses[i]}' onto the target")
    return transfer_edit_frames(source.vertices, source.triangles, target.vertices, target.triangles, pairs,
                                frames[i], edited, mode=args.edit_mode,
                                source_map=getattr(args, "_source_map", None))
