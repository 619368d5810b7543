"""``deformation-transfer demo [--out DIR] [--frames N] [--size small|full] [--no-blend]
[--no-png]`` (a plug-in of ``cli.py``: ``add_arguments(parser)`` / ``run(args)``)."""
from __future__ import annotations

import argparse

STEP_ORDER = ("build", "correspondence", "transfer", "edit", "render", "blend")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", metavar="DIR",
                        help="folder for demo.blend and demo.png (default ./demo_out)")
    parser.add_argument("--frames", type=int, default=None, metavar="N",
                        help="frames of the walk (default 24 for --size full, 12 for small)")
    parser.add_argument("--size", choices=("small", "full"), default="full",
                        help="mesh and image sizes (default full: a few thousand vertices)")
    parser.add_argument("--no-blend", action="store_true", help="do not write demo.blend")
    parser.add_argument("--no-png", action="store_true", help="do not render demo.png")


def summary_lines(result) -> list:
    lines = []
    for name in STEP_ORDER:
        if name in result.timings:
            lines.append(f"  {name:<15s}{result.timings[name]:7.2f} s")
    lines.append(f"  {'total':<15s}{result.timings['total']:7.2f} s")
    st = result.stats
    head = (f"demo: {st['source_vertices']} -> {st['target_vertices']} vertices, "
            f"{st['frames']} frames, {st['markers']} markers, {st['pairs']} triangle pairs")
    return [head] + lines + [f"wrote {p}" for p in result.paths.values()]


def run(args) -> int:
    from .pipeline import run_demo
    rep = args.reporter
    with rep.phase("demo"):
        result = run_demo(args.out, frames=args.frames, size=args.size,
                          blend=not args.no_blend, png=not args.no_png, progress=rep.progress)
    out = {"paths": result.paths, "stats": result.stats, "edit_frame": result.edit_frame + 1,
           "timings": dict(result.timings)}
    return rep.finish(out, "\n".join(summary_lines(result)))
