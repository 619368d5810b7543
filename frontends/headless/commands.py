"""Command-line commands inside Blender (``bpy.utils.register_cli_command``, Blender 4.2+).

    blender -b --command deformation_transfer demo [--out DIR] [--frames N] [--size small|full]
    blender -b --command deformation_transfer correspond|transfer|edit|join-pc2 ...
        (exactly the arguments of the ``deformation-transfer`` command, on OBJ files)
    blender -b --command deformation_transfer correspond --blend FILE --source OBJ --target OBJ \\
        [--markers MARKERS.txt] [fit options] [--out CORR.npz] [--save]
    blender -b --command deformation_transfer transfer --blend FILE --source OBJ --target OBJ \\
        [--frame-start N --frame-end M] [--pc2 FILE] [--correspondence stored|identity] [--save]
    blender -b --command deformation_transfer edit --blend FILE --source OBJ --target OBJ \\
        --edit FRAME=EDITED_OBJ [--edit ...] [--mode posed|reference] \\
        [--frame-start N --frame-end M] [--pc2 FILE] [--save]
    blender -b --command deformation_transfer transfer --blend FILE --source OBJ --target OBJ \\
        --shape-keys [--keys PATTERN] [--save]          (named shape keys; headless/shapekeys.py)
    blender -b --command deformation_transfer transfer --blend FILE --setup NAME | --all [--save]

With ``--blend`` the names after ``--source``/``--target`` are objects of that file: the
source is read through the evaluated depsgraph frame by frame (armature, shape keys,
modifiers, caches), the target's reference is its undeformed mesh; results go into the file
as one shape key per frame (``--save`` writes the file back) or, with ``--pc2 FILE``, into a
point cache holding only the frames ``--frame-start..--frame-end`` (farm chunks; join them
with ``join-pc2``; see docs/FARM.md). ``edit`` rebuilds the source's animation carrying the
edits (each ``EDITED_OBJ`` a mesh with the source's vertex order, sculpted from frame
``FRAME``) onto the object ``--target`` (created as a plain mesh when missing).

Exit status 0 on success, 2 with one line ``... error: ...`` on stderr for bad input,
130 when interrupted; progress on stderr.  ``--json-out FILE`` (every command) writes the result
as one JSON object to FILE, atomically: the reliable way to read it, since Blender may print its
own lines on stdout after ``--json``'s. ``main(argv)`` runs the same thing from Python (the
``bpy`` module) and never calls ``sys.exit``.
"""
from __future__ import annotations

import contextlib
import os
import sys

from ...solver.errors import Cancelled, DeformationTransferError
from .. import cli, common
from . import COMMAND_ID, PROG, add_output_arguments

BLEND_COMMANDS = ("correspond", "transfer", "edit")

_handle = None


# ============================================================================ registration

def execute(argv) -> int:
    """The handler Blender calls with the arguments after the command id; returns the exit code."""
    return main(list(argv))


def register():
    """Register the CLI command (no-op where ``register_cli_command`` does not exist)."""
    global _handle
    import bpy
    fn = getattr(bpy.utils, "register_cli_command", None)
    if fn is None or _handle is not None:
        return
    _handle = fn(COMMAND_ID, execute)


def unregister():
    global _handle
    if _handle is None:
        return
    import bpy
    bpy.utils.unregister_cli_command(_handle)
    _handle = None


def is_registered() -> bool:
    return _handle is not None


# ============================================================================ main

def main(argv=None, stdout=None, stderr=None) -> int:
    """Run one command; returns its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--blend" in argv or any(a.startswith("--blend=") for a in argv):
        return _main_blend(argv, stdout, stderr)
    hint = _needs_blend_hint(argv)
    if hint:
        err = stderr if stderr is not None else sys.stderr
        print(f"{PROG}: error: {hint}", file=err, flush=True)
        return common.EXIT_BAD_INPUT
    return cli.main(argv, prog=PROG, stdout=stdout, stderr=stderr)


# options the OBJ-file form of a command needs and its --blend form does not
_FILE_MODE_REQUIRED = {"correspond": ("--markers", "--out"),
                       "transfer": ("--correspondence",),
                       "edit": ("--reference", "--out")}


def _needs_blend_hint(argv):
    """The message for a .blend command given neither ``--blend`` nor its OBJ-file options
    (argparse would only name the missing file-mode option), else None."""
    chosen = next((a for a in argv if not a.startswith("-")), None)
    if chosen not in _FILE_MODE_REQUIRED or any(a in ("-h", "--help") for a in argv):
        return None
    missing = [o for o in _FILE_MODE_REQUIRED[chosen]
               if o not in argv and not any(a.startswith(o + "=") for a in argv)]
    if not missing:
        return None
    file_form = {"transfer": "a correspondence file (--correspondence CORR.npz|identity)"}.get(
        chosen, " and ".join(missing))
    return (f"{chosen} inside Blender needs --blend FILE (objects of a .blend file), or, to work "
            f"on OBJ files, {file_form}")


def _main_blend(argv, stdout, stderr) -> int:
    err = stderr if stderr is not None else sys.stderr
    common.Reporter.latest = None
    try:
        # named shape keys and stored setups (issue 13): --shape-keys / --setup NAME / --all
        from . import shapekeys as shapekey_commands
        if shapekey_commands.wants(argv):
            return shapekey_commands.main(argv, stdout, stderr)
        parser = common.Parser(prog=PROG, description="Deformation transfer on objects of a .blend")
        sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=common.Parser)
        runs = {}
        for name, (add, run, text) in _BLEND.items():
            sp = sub.add_parser(name, help=text, description=text)
            add(sp)
            _add_blend_common(sp)
            runs[name] = run
        chosen = next((a for a in argv if not a.startswith("-")), None)
        if chosen not in runs:
            raise common.UsageError(f"--blend works with {', '.join(BLEND_COMMANDS)}, not "
                                    f"'{chosen}'" if chosen else "give a command before --blend")
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:
            return int(exc.code or 0)
        common.check_json_out(args)
        args.reporter = common.Reporter(chosen, args.json, args.quiet, stdout=stdout, stderr=stderr,
                                        json_out=args.json_out)
        code = runs[chosen](args)
        return common.EXIT_OK if code is None else int(code)
    except (DeformationTransferError, OSError, RuntimeError) as exc:
        # RuntimeError: bpy operators (open/save) report failures this way
        print(f"{PROG}: error: {common.one_line(exc)}", file=err, flush=True)
        return common.EXIT_BAD_INPUT
    except MemoryError:
        chosen = next((a for a in argv if not a.startswith("-")), None)
        print(f"{PROG}: error: "
              f"{common.out_of_memory_line(chosen, nothing='the .blend was not saved')}",
              file=err, flush=True)
        return common.EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{PROG}: error: interrupted; the .blend was not saved", file=err, flush=True)
        return common.EXIT_INTERRUPTED
    except Cancelled:  # from a job's progress callback
        print(f"{PROG}: error: cancelled; the .blend was not saved", file=err, flush=True)
        return common.EXIT_INTERRUPTED


def _add_blend_common(p):
    p.add_argument("--blend", required=True, metavar="FILE", help=".blend file to work on")
    p.add_argument("--source", required=True, metavar="OBJ", help="source object name")
    p.add_argument("--target", required=True, metavar="OBJ", help="target object name")
    add_output_arguments(p)


def _add_frames(p):
    p.add_argument("--frame-start", type=int, default=None, metavar="N",
                   help="first frame (default: the scene's)")
    p.add_argument("--frame-end", type=int, default=None, metavar="N",
                   help="last frame (default: the scene's)")
    p.add_argument("--pc2", metavar="FILE", help="write a PC2 point cache of exactly these "
                   "frames (no shape keys); a farm chunk")


# ---------------------------------------------------------------------- shared blend steps

class _Session:
    """Open the .blend, make sure the add-on's scene settings exist, find the objects.

    ``output``: the file the command writes besides the .blend (its ``--pc2`` or ``--out``), or
    None; ``output_option``: that option as the message names it when nothing would be written;
    ``check_output``: check ``output`` now, before the file is opened (``--pc2``);
    ``target_may_be_new``: ``--target`` names an object the command may create (``edit``).
    """

    def __init__(self, args, output, output_option, check_output=False, target_may_be_new=False):
        import bpy
        self.bpy = bpy
        path = os.path.abspath(args.blend)
        if not os.path.isfile(path):
            raise common.UsageError(f"--blend '{args.blend}' is not a file")
        if check_output and output:
            common.check_output_path(output, [path])
        if not args.save and not output:
            raise common.UsageError(f"nothing would be written: give --save and/or {output_option}")
        self.path = path
        args.reporter.progress(f"opening '{args.blend}'")
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
        from ...blender import addon
        self.registered_here = addon.ensure_registered()
        self.scene = bpy.context.scene
        self.view_layer = bpy.context.view_layer
        try:
            self.settings = self.scene.deformation_transfer
            self.source = self._object(args.source, "source")
            self.target = None if target_may_be_new else self._object(args.target, "target")
        except BaseException:
            self.close()
            raise

    def _object(self, name, role):
        from ...blender import geometry
        obj = self.bpy.data.objects.get(name)
        if obj is None:
            meshes = sorted(o.name for o in self.bpy.data.objects if o.type == 'MESH')
            raise common.UsageError(f"--{role} '{name}': no such object in the file (mesh objects: "
                                    f"{', '.join(meshes[:12]) or 'none'})")
        geometry.check_mesh_object(obj, role)
        return obj

    def frames(self, args):
        """``(start, end)`` of --frame-start/--frame-end, the scene's where not given (the frame-range
        rule of the Blender layer: ``blender.frames``)."""
        from ...blender.frames import frame_numbers
        frames = frame_numbers((self.scene.frame_start, self.scene.frame_end), args.frame_start, args.frame_end)
        return frames[0], frames[-1]

    def save(self, rep):
        rep.progress(f"saving '{self.path}'")
        self.bpy.ops.wm.save_mainfile(filepath=self.path)

    def close(self):
        if self.registered_here:
            from ...blender import addon
            addon.unregister()


# ---------------------------------------------------------------------- correspond

def _add_correspond(p):
    p.add_argument("--markers", metavar="MARKERS.txt",
                   help="marker pairs file (default: the markers stored in the file)")
    p.add_argument("--out", metavar="CORR.npz", help="also write the correspondence file")
    p.add_argument("--fitted", choices=("auto", "source", "target"), default=None)
    p.add_argument("--threshold", type=float, default=None, metavar="X",
                   help="pair threshold relative to the source diagonal")
    p.add_argument("--w-smooth", type=float, default=None, metavar="W")
    p.add_argument("--w-identity", type=float, default=None, metavar="W")
    p.add_argument("--w-closest", default=None, metavar="W0,W1,...")
    p.add_argument("--reference-frame", type=int, default=None, metavar="N",
                   help="use the evaluated source at frame N as its reference (default: "
                        "the file's setting)")


def _run_correspond(args):
    rep = args.reporter
    from ...blender import jobs, pipeline
    s = _Session(args, args.out, "--out CORR.npz")
    try:
        st = s.settings
        st.source, st.target = s.source, s.target
        if args.reference_frame is not None:
            st.source_reference, st.source_reference_frame = 'FRAME', int(args.reference_frame)
        if args.markers:
            from ...fileio import read_markers
            m = read_markers(args.markers, n_source=len(s.source.data.vertices),
                             n_target=len(s.target.data.vertices))
            st.markers.clear()
            for a, b in m:
                item = st.markers.add()
                item.source_vertex, item.target_vertex = int(a), int(b)
        if len(st.markers) == 0:
            raise common.UsageError("no marker pairs: give --markers FILE or store markers in the file")
        if args.out:
            common.check_output_path(args.out, [s.path])
        pipeline.set_fit_options(st, fitted=args.fitted, pair_threshold=args.threshold, w_smooth=args.w_smooth,
                                 w_identity=args.w_identity, w_closest=args.w_closest)
        rep.progress(f"fitting '{s.source.name}' -> '{s.target.name}' with {len(st.markers)} markers")
        with rep.phase("fit"):
            res = jobs.run_sync(pipeline.fit_job(s.scene, s.view_layer), rep.callback("correspond"))
        corr = res["correspondence"]
        written = []
        if args.out:
            common.write_outputs([(args.out, corr.save, ".npz")])
            written.append(args.out)
        if args.save:
            with rep.phase("save"):
                s.save(rep)
            written.append(s.path)
        stats = dict(corr.stats)
        return rep.finish({"blend": s.path, "source": s.source.name, "target": s.target.name,
                           "markers": len(st.markers), "pairs": int(len(corr.pairs)),
                           "coverage": stats, "outputs": written},
                          f"fitted {len(corr.pairs)} triangle pairs ({pipeline.format_stats(stats)}); "
                          f"wrote {', '.join(written)}")
    finally:
        s.close()


# ---------------------------------------------------------------------- transfer

def _add_transfer(p):
    _add_frames(p)
    p.add_argument("--correspondence", choices=("stored", "identity"), default="stored",
                   help="the correspondence stored in the file (from Fit or 'correspond "
                        "--blend'), or identity for meshes of the same topology")


def _run_transfer(args):
    rep = args.reporter
    from ...blender import jobs, pipeline
    s = _Session(args, args.pc2, "--pc2 FILE", check_output=True)
    try:
        st = s.settings
        st.source, st.target = s.source, s.target
        start, end = s.frames(args)
        st.use_scene_range = False
        st.frame_start, st.frame_end = start, end
        if args.correspondence == "identity":
            jobs.run_sync(pipeline.identity_job(s.scene, s.view_layer))
        if args.pc2:
            st.output, st.cache_path = 'POINT_CACHE', os.path.abspath(args.pc2)
        else:
            st.output = 'SHAPE_KEYS'
        rep.progress(f"transferring frames {start}..{end} of '{s.source.name}' onto '{s.target.name}'")
        with rep.phase("transfer"):
            res = jobs.run_sync(pipeline.transfer_job(s.scene, s.view_layer, s.path),
                                rep.callback("transfer"))
        written = [res["path"]] if res.get("path") else []
        if args.save:
            with rep.phase("save"):
                s.save(rep)
            written.append(s.path)
        k = end - start + 1
        what = f"PC2 '{args.pc2}'" if args.pc2 else "shape keys"
        return rep.finish({"blend": s.path, "source": s.source.name, "target": s.target.name,
                           "frame_start": start, "frame_end": end, "frames": k,
                           "output": "pc2" if args.pc2 else "shape_keys", "outputs": written,
                           "transfer_timings": res.get("timings", {})},
                          f"transferred {k} frame(s) {start}..{end} as {what}"
                          + (f"; saved {s.path}" if args.save else ""))
    finally:
        s.close()


# ---------------------------------------------------------------------- edit

def _add_edit(p):
    _add_frames(p)
    p.add_argument("--edit", action="append", required=True, metavar="FRAME=EDITED_OBJ",
                   help="frame number and the mesh object sculpted from it (repeatable)")
    p.add_argument("--mode", choices=("posed", "reference"), default="posed",
                   help="edit space (default posed: the edited frame is reproduced)")


def _parse_edits(items, session):
    edits = {}
    for item in items:
        frame, sep, name = item.partition("=")
        try:
            f = int(frame)
        except ValueError:
            f = None
        if not sep or f is None or not name:
            raise common.UsageError(f"--edit expects FRAME=EDITED_OBJ, got '{item}'")
        if f in edits:
            raise common.UsageError(f"frame {f} is edited twice")
        obj = session._object(name, "edit")
        if len(obj.data.vertices) != len(session.source.data.vertices):
            raise common.UsageError(f"edited object '{name}' has {len(obj.data.vertices)} vertices, the "
                                    f"source '{session.source.name}' has {len(session.source.data.vertices)}")
        edits[f] = obj
    return edits


def _output_object(session, name):
    """The object receiving the edited animation: existing mesh (same vertex count) or a new
    plain copy of the source's undeformed mesh (no modifiers, no armature)."""
    from ...blender import geometry
    bpy = session.bpy
    obj = bpy.data.objects.get(name)
    n = len(session.source.data.vertices)
    if obj is not None:
        geometry.check_mesh_object(obj, "target")
        if obj == session.source:
            raise common.UsageError("--target must not be the source: the result goes on another object")
        if len(obj.data.vertices) != n:
            raise common.UsageError(f"--target '{name}' has {len(obj.data.vertices)} vertices, the "
                                    f"source has {n}")
        if any(m.type in ('ARMATURE', 'MESH_CACHE') for m in obj.modifiers) or obj.parent:
            raise common.UsageError(f"--target '{name}' has deforming modifiers or a parent; it would "
                                    "be deformed twice: give a new object name")
        return obj
    me = session.source.data.copy()
    me.name = name
    if me.shape_keys is not None:
        tmp = bpy.data.objects.new(name, me)
        tmp.shape_key_clear()
        bpy.data.objects.remove(tmp)
    obj = bpy.data.objects.new(name, me)
    obj.matrix_world = session.source.matrix_world.copy()
    for coll in session.source.users_collection[:1] or [session.scene.collection]:
        coll.objects.link(obj)
    return obj


def _run_edit(args):
    rep = args.reporter
    import numpy as np

    from ...blender import safety, shapekeys
    s = _Session(args, args.pc2, "--pc2 FILE", check_output=True, target_may_be_new=True)
    try:
        start, end = s.frames(args)
        edits = _parse_edits(args.edit, s)
        if not args.save and not args.pc2:
            raise common.UsageError("nothing would be written: give --save and/or --pc2 FILE")
        frames = list(range(start, end + 1))
        if not args.pc2:  # shape keys hold every frame at once: refused up front above the limit
            safety.check_shape_key_size(len(frames), len(s.source.data.vertices))
        prop = _edit_propagator(args, rep, s, edits, start, end)
        tgt = _output_object(s, args.target)
        written = []
        keep = _propagate_onto(args, rep, s, prop, tgt, frames)
        with rep.phase("write"):
            if args.pc2:
                written.append(args.pc2)
            else:
                shapekeys.write_shape_keys(tgt, np.concatenate(keep), frames)
        if args.save:
            with rep.phase("save"):
                s.save(rep)
            written.append(s.path)
        return rep.finish({"blend": s.path, "source": s.source.name, "target": tgt.name,
                           "edits": {str(f): o.name for f, o in edits.items()},
                           "mode": args.mode, "frame_start": start, "frame_end": end,
                           "outputs": written, "edit_timings": dict(prop.timings)},
                          f"edited {len(frames)} frame(s) {start}..{end} onto '{tgt.name}'; "
                          f"wrote {', '.join(written)}")
    finally:
        s.close()


def _edit_propagator(args, rep, s, edits, start, end):
    """The EditPropagator of the source's rest mesh and the edited frames (``edits``: scene
    frame -> edited object); it reads only the edited frames' original poses."""
    from ...blender import geometry
    from ...blender.editing import FLOAT32_TOLERANCE
    from ...editing import EditPropagator
    keys = sorted(edits)
    with rep.phase("read"):
        P, F = geometry.read_rest(s.source)
        # the edited frames' original poses: all the propagator needs besides the batches
        originals = geometry.read_frames(s.scene, s.source, keys, view_layer=s.view_layer)
        pairs = {f - start: (originals[i], geometry.read_rest(edits[f])[0]) for i, f in enumerate(keys)}
    rep.progress(f"propagating {len(keys)} edit(s) over frames {start}..{end}")
    with rep.phase("edit"):
        # Blender stores float32: differences below that rounding are not an artist's edit
        return EditPropagator(P, F, None, pairs, mode=args.mode, tolerance=FLOAT32_TOLERANCE)


def _propagate_onto(args, rep, s, prop, tgt, frames):
    """Read, propagate and write ``frames`` in batches: a point cache (``--pc2``) is streamed, so
    its memory does not grow with the shot.  Returns the batches of float32 shape-key coordinates
    ((b, n, 3) each, in ``tgt``'s object space); none with ``--pc2``."""
    import numpy as np

    from ...blender import geometry, pointcache
    from ...blender.editing import BATCH_FRAMES
    inv = np.linalg.inv(geometry.matrix_to_numpy(tgt.matrix_world))
    keep = []
    report = rep.callback("edit")
    start = frames[0]
    n = len(s.source.data.vertices)
    buffer = np.empty((min(BATCH_FRAMES, len(frames)), n, 3))
    with contextlib.ExitStack() as stack:
        stream = None
        if args.pc2:
            stream = stack.enter_context(pointcache.Pc2Stream(os.path.abspath(args.pc2), len(frames), n, start))
        # one reader for every batch (one reader scene, or one weights read and check of a large
        # skinned source's pose path), removed on exit, error or cancel
        with rep.phase("read"):
            reader = stack.enter_context(geometry.frame_reader(s.scene, s.view_layer, s.source, "source",
                                                               frames=len(frames)))
        for b0 in range(0, len(frames), BATCH_FRAMES):
            batch = frames[b0:b0 + BATCH_FRAMES]
            with rep.phase("read"):
                X = geometry.read_frames(s.scene, s.source, batch, view_layer=s.view_layer,
                                         out=buffer, reader=reader)
            with rep.phase("edit"):
                Y = prop.propagate(X, offset=b0, progress=lambda f, m="", b0=b0, k=len(batch):
                                   report((b0 + f * k) / len(frames), m))
            with rep.phase("write"):
                local = geometry.apply_matrix(inv, Y)
                if stream is not None:
                    stream.write(local)
                else:
                    keep.append(local.astype(np.float32))
            del X, Y
    return keep


_BLEND = {
    "correspond": (_add_correspond, _run_correspond,
                   "fit the correspondence between two objects of the .blend and store it"),
    "transfer": (_add_transfer, _run_transfer,
                 "transfer the source object's animation onto the target object"),
    "edit": (_add_edit, _run_edit, "rebuild the source object's animation with edited frames"),
}
