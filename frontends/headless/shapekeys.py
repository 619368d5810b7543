"""``transfer --blend`` for named shape keys and for the setups stored in a .blend (issue 13).

    blender -b --command deformation_transfer transfer --blend FILE --source OBJ --target OBJ \\
        --shape-keys [--keys PATTERN] [--overwrite-user-keys] [--correspondence stored|identity] [--save]
    blender -b --command deformation_transfer transfer --blend FILE --setup NAME [--keys PATTERN] [--save]
    blender -b --command deformation_transfer transfer --blend FILE --all [--save]

``--shape-keys`` transfers the source's named shape keys onto the target (using the stored setup
of that source -> target when there is one; in a file with setups but none for this pair, a new
setup is added, the others are left as they are; the file's active setup stays active).  ``--setup NAME`` runs one stored setup
as it is set up (its source kind: shape keys or animation), ``--all`` every stored setup in turn:
a setup that cannot run (its target deleted ...) is reported by name on stderr (``warning:``)
and in the JSON's ``failed``, the others are done, and the exit status stays 0.  Other bad
input: exit 2 with one ``error:`` line and nothing saved.  ``headless.commands.main`` routes here when
``--shape-keys``, ``--setup`` or ``--all`` is given.
"""
from __future__ import annotations

import os

from .. import cli

FLAGS = ("--shape-keys", "--setup", "--all")


def wants(argv) -> bool:
    return any(a in FLAGS or a.startswith("--setup=") for a in argv)


def _parser():
    from .commands import PROG
    p = cli._Parser(prog=f"{PROG} transfer",
                    description="Transfer named shape keys, or run the setups stored in a .blend")
    p.add_argument("command", choices=("transfer",))
    p.add_argument("--blend", required=True, metavar="FILE", help=".blend file to work on")
    p.add_argument("--source", metavar="OBJ", help="source object name (with --shape-keys)")
    p.add_argument("--target", metavar="OBJ", help="target object name (with --shape-keys)")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--shape-keys", action="store_true",
                      help="transfer the source's named shape keys onto the target")
    what.add_argument("--setup", metavar="NAME", help="run the stored setup NAME")
    what.add_argument("--all", action="store_true", help="run every stored setup in turn")
    p.add_argument("--keys", metavar="PATTERN", default=None,
                   help="only shape keys matching: comma-separated patterns (* ? wildcards; "
                        "without wildcards, names containing the text)")
    p.add_argument("--overwrite-user-keys", action="store_true",
                   help="replace target keys of a chosen name that were not made by the add-on")
    p.add_argument("--correspondence", choices=("stored", "identity"), default="stored")
    p.add_argument("--save", action="store_true", help="save the .blend with the results")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--json-out", metavar="FILE", default=None,
                   help="write that JSON object to FILE (atomically): parse this, not stdout, "
                        "where Blender prints its own lines")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return p


def main(argv, stdout=None, stderr=None) -> int:
    """Parse and run; exceptions are left to ``commands._main_blend``'s handlers."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    if args.shape_keys and (not args.source or not args.target):
        raise cli.UsageError("--shape-keys needs --source OBJ and --target OBJ")
    if not args.shape_keys and (args.source or args.target):
        raise cli.UsageError("--source/--target go with --shape-keys; --setup and --all use the "
                             "objects stored in the setups")
    if args.all and args.keys is not None:
        raise cli.UsageError("--keys goes with --shape-keys or --setup, not --all")
    if not args.save:
        raise cli.UsageError("nothing would be written: give --save")
    path = os.path.abspath(args.blend)
    if not os.path.isfile(path):
        raise cli.UsageError(f"--blend '{args.blend}' is not a file")
    extra = {}
    if args.json_out is not None:  # the robust-cli branch's --json-out, where the cli has it
        if not hasattr(cli, "check_json_out"):
            raise cli.UsageError("--json-out is not supported by this version")
        cli.check_json_out(args)
        extra["json_out"] = args.json_out
    rep = cli.Reporter("transfer", args.json, args.quiet, stdout=stdout, stderr=stderr, **extra)
    import bpy

    from ...blender import geometry, jobs, pipeline, setups, shapekey_transfer
    from ..demo.blendfile import ensure_registered
    rep.progress(f"opening '{args.blend}'")
    bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    registered_here = ensure_registered()
    try:
        scene, view_layer = bpy.context.scene, bpy.context.view_layer
        col = setups.items(scene)
        names = [it.name for it in col]

        def cb(label):
            c = rep.callback(label)
            return lambda fraction, message="": c(fraction, message)
        if args.all:
            with rep.phase("transfer"):
                res = jobs.run_sync(setups.transfer_all_job(scene, view_layer, path), cb("transfer all"))
            for name, msg in res["failed"]:
                print(f"{PROG_ERR}: warning: setup '{name}' not done: {cli._one_line(msg)}",
                      file=rep.stderr, flush=True)
            done = [n for n, _ in res["done"]]
            failed = ", ".join(n for n, _ in res["failed"])
            _save(args, rep, bpy, path)
            return rep.finish({"blend": path, "setups_done": done,
                               "failed": [{"setup": n, "error": m} for n, m in res["failed"]],
                               "saved": bool(args.save)},
                              f"transferred {len(done)} setup(s)"
                              + (f"; not done: {failed}" if failed else "")
                              + f"; saved {path}")
        original = getattr(scene, setups.LOADED) if len(col) else None
        if args.setup is not None:
            i = setups.find(scene, args.setup)
            if i is None:
                raise cli.UsageError(f"--setup '{args.setup}': no such setup in the file (setups: "
                                     f"{', '.join(names) or 'none'})")
            setups.activate(scene, i)
            st = scene.deformation_transfer
        else:
            objs = []
            for role, name in (("source", args.source), ("target", args.target)):
                obj = bpy.data.objects.get(name)
                if obj is None:
                    raise cli.UsageError(f"--{role} '{name}': no such object in the file")
                geometry.check_mesh_object(obj, role)
                objs.append(obj)
            match = next((j for j, it in enumerate(col)
                          if it.state.source == objs[0] and it.state.target == objs[1]), None)
            if match is not None:    # the stored setup of this pair
                setups.activate(scene, match)
            elif len(col):           # the file's other setups stay as they are: a new one
                setups.add(scene)
            st = scene.deformation_transfer
            st.source, st.target = objs
            st.source_kind = 'SHAPE_KEYS'
            st.source_reference = 'REST'
            if args.correspondence == "identity":
                jobs.run_sync(pipeline.identity_job(scene, view_layer))
        if args.overwrite_user_keys:
            st.shape_keys.overwrite_user_keys = True
        label = f"setup '{args.setup}'" if args.setup is not None else \
            f"shape keys of '{st.source.name}' onto '{st.target.name}'"
        rep.progress(f"transferring {label}")
        label_src = st.source.name if st.source is not None else None
        label_tgt = st.target.name if st.target is not None else None
        with rep.phase("transfer"):
            res = jobs.run_sync(setups.transfer_job_for_active(scene, view_layer, path, pattern=args.keys),
                                cb("transfer"))
        if original is not None and 0 <= original < len(col):
            setups.activate(scene, original)  # the file keeps its active setup
        warnings = shapekey_transfer.warnings(res) if res.get("shape_keys") else []
        for w in warnings:
            rep.progress("warning: " + w)
        _save(args, rep, bpy, path)
        out = {"blend": path, "setup": args.setup, "source": label_src, "target": label_tgt,
               "transfer_timings": res.get("timings", {}), "warnings": warnings}
        if res.get("shape_keys"):
            out.update({k: res[k] for k in ("created", "updated", "skipped", "orphaned")})
            summary = shapekey_transfer.done_message(res)
        else:
            summary = f"transferred {res['timings'].get('frames')} frame(s)"
        return rep.finish(out, summary + f"; saved {path}")
    finally:
        if registered_here:
            from ... import unregister
            unregister()


PROG_ERR = "blender --command deformation_transfer"


def _save(args, rep, bpy, path):
    if args.save:
        with rep.phase("save"):
            rep.progress(f"saving '{path}'")
            bpy.ops.wm.save_mainfile(filepath=path)
