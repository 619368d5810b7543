"""The demo pipeline (no bpy here except in :func:`write_blend`, which imports it lazily).

Everything is made by code: a procedural horse (source) with a skeleton and a keyframed walk,
a procedural camel (target: longer neck, longer legs, hump, other resolution and
triangulation, placed elsewhere at another scale) with no animation, and marker pairs from the
creatures' shared construction points. Then

1. correspondence (``correspondence.fit_correspondence``),
2. transfer of the walk (``solver.TransferSolver(...).transfer``),
3. an animation edit: a bump sculpted on the camel's flank at one frame, propagated over the
   transferred walk (``editing``),
4. a contact sheet ``demo.png`` (``render``: reference poses, source row, transferred row,
   edited row),
5. ``demo.blend`` (source mesh + armature with keyframed bones, target with one shape key per
   frame, the edited sequence as another object, markers and correspondence stored).

World space: +X forward, +Y left, +Z up. Deformation transfer applies the source's
deformation gradients to the target as they are, so source and target face the same way; the
target differs by location and scale (its object transform in the .blend).
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import time

import numpy as np

from .placement import target_to_world

__all__ = ["SIZES", "DemoSize", "DemoData", "build_data", "run_demo", "DemoResult"]


@dataclasses.dataclass(frozen=True)
class DemoSize:
    source_triangles: int
    target_triangles: int
    frames: int
    thumb: tuple          # (width, height) of one contact-sheet cell in pixels
    columns: int          # frames shown per row
    supersample: int


SIZES = {
    "full": DemoSize(8000, 12000, 24, (176, 132), 6, 2),
    "small": DemoSize(1400, 2200, 12, (96, 72), 4, 1),
}

EDIT_LANDMARK = "flank.R"     # on the side the camera sees


@dataclasses.dataclass
class DemoData:
    source: object            # procedural Creature (world = its object space)
    animation: object         # procedural Animation
    source_frames: np.ndarray  # (k, ns, 3) world
    target: object            # procedural Creature in its own object space
    target_world: np.ndarray  # (nt, 3) world rest vertices of the target
    markers: np.ndarray       # (K, 2) int64 (source vertex, target vertex)


@dataclasses.dataclass
class DemoResult:
    paths: dict               # {"blend": ..., "png": ...} (only those written)
    timings: dict             # step -> seconds
    stats: dict               # vertex/triangle counts, coverage, edit checks
    transferred: np.ndarray   # (k, nt, 3) world
    edited: np.ndarray        # (k, nt, 3) world
    edit_frame: int           # 0-based index of the sculpted frame


def build_data(size: DemoSize, frames: int) -> DemoData:
    """Source horse + walk, target camel (own object space), markers."""
    from ...tooling.procedural import make_creature, marker_pairs, skin, walk_cycle
    horse = make_creature("horse", size.source_triangles, seed=1, triangulation="alternate")
    camel = make_creature("camel", size.target_triangles, seed=2, triangulation="random")
    anim = walk_cycle(horse, n_frames=int(frames), cycles=1.0, gait="walk")
    src_frames = skin(horse, anim)
    return DemoData(horse, anim, src_frames, camel, target_to_world(camel.vertices),
                    marker_pairs(horse, camel))


def propagate_edit(reference, triangles, frames, edit_index, edited, progress=None):
    """Rebuild ``frames`` ``(k, n, 3)`` so that every frame carries the edit made to frame
    ``edit_index`` (``edited`` ``(n, 3)``), posed mode (``editing.propagate_edits``)."""
    from ...editing import propagate_edits
    return np.asarray(propagate_edits(reference, triangles, frames, {int(edit_index): edited},
                                      mode="posed", progress=progress), dtype=np.float64)


def _shown_frames(k: int, columns: int, must: int) -> list:
    idx = sorted(set(np.linspace(0, k - 1, min(columns, k)).round().astype(int).tolist()))
    if must not in idx:
        idx[int(np.argmin([abs(i - must) for i in idx]))] = must
    return sorted(set(idx))


def render_sheet(data: DemoData, transferred, edited, edit_index, size: DemoSize, path,
                 moved_vertices=None):
    """Render the contact sheet to ``path`` (PNG). Returns the image ``(H, W, 3)``."""
    from ...tooling.render import contact_sheet, frame_points, render_mesh, view_rotation, write_png
    w, h = size.thumb
    R = view_rotation(-72.0, 14.0)
    ss = size.supersample
    k = len(data.source_frames)
    cols = _shown_frames(k, size.columns, edit_index)
    Fs, Ft = data.source.triangles, data.target.triangles
    src_col, tgt_col, edit_col = (0.78, 0.66, 0.52), (0.62, 0.70, 0.80), (0.93, 0.45, 0.35)

    ref = [render_mesh(data.source.vertices, Fs, w, h, R, color=src_col, supersample=ss),
           render_mesh(data.target_world, Ft, w, h, R, color=tgt_col, supersample=ss)]
    fs = frame_points(data.source_frames[cols], w, h, R)
    ft = frame_points(np.concatenate([transferred[cols], edited[cols]]), w, h, R)
    row_s = [render_mesh(data.source_frames[i], Fs, w, h, R, fs, src_col, supersample=ss) for i in cols]
    row_t = [render_mesh(transferred[i], Ft, w, h, R, ft, tgt_col, supersample=ss) for i in cols]
    face_cols = None
    if moved_vertices is not None and np.any(moved_vertices):
        hit = np.asarray(moved_vertices)[Ft].mean(axis=1)[:, None]
        face_cols = (1 - hit) * np.asarray(tgt_col) + hit * np.asarray(edit_col)
    row_e = [render_mesh(edited[i], Ft, w, h, R, ft, tgt_col, face_colors=face_cols, supersample=ss)
             for i in cols]
    caps = [f"FRAME {i + 1}" + (" *" if i == edit_index else "") for i in cols]
    sheet = contact_sheet(
        [ref, row_s, row_t, row_e],
        labels=["REFERENCE POSES: SOURCE (HORSE), TARGET (CAMEL)", "SOURCE WALK",
                "TRANSFERRED TO THE TARGET",
                f"EDITED: BUMP SCULPTED ON FRAME {edit_index + 1} (*), PROPAGATED"],
        captions=[["SOURCE", "TARGET"], caps, caps, caps],
        title="DEFORMATION TRANSFER DEMO")
    write_png(path, sheet)
    return sheet


def run_demo(out_dir: str = "demo_out", frames: int | None = None, size: str = "full",
             blend: bool = True, png: bool = True, progress=None) -> DemoResult:
    """Run the whole demo; writes ``out_dir/demo.blend`` and ``out_dir/demo.png``.

    frames: length of the walk (default per size: full 24, small 12; at least 2).
    progress: ``progress(message)`` for one line per step (default: silent).
    Raises DeformationTransferError (a ValueError) on bad arguments (nothing written then).
    """
    sz, k, out_dir = _check_arguments(out_dir, frames, size)
    steps = _Steps(progress or (lambda msg: None))
    say, step, stats = steps.say, steps.step, {}

    say(f"building procedural creatures ({size}, {k} frames)")
    with step("build"):
        data = build_data(sz, k)
    Vs, Fs = data.source.vertices, data.source.triangles
    Vt, Ft = data.target_world, data.target.triangles
    stats.update(source_vertices=len(Vs), source_triangles=len(Fs), target_vertices=len(Vt),
                 target_triangles=len(Ft), frames=k, markers=len(data.markers))

    from ...correspondence import fit_correspondence
    say(f"fitting the correspondence ({len(data.markers)} marker pairs)")
    with step("correspondence"):
        corr = fit_correspondence(Vs, Fs, Vt, Ft, data.markers)
    stats["pairs"] = int(len(corr.pairs))
    stats["coverage"] = {kk: float(v) for kk, v in corr.stats.items()
                         if isinstance(v, (int, float, np.floating, np.integer))}

    from ...solver import TransferSolver
    say("transferring the walk")
    with step("transfer"):
        solver = TransferSolver(Vt, Ft, corr.pairs, source_vertices=Vs, source_triangles=Fs,
                                source_map=corr.source_map(Vs, Vt))
        transferred = solver.transfer(data.source_frames)

    edit_index, sculpt, edited, moved = _edit_step(data, transferred, steps, stats)
    paths = {}
    os.makedirs(out_dir, exist_ok=True)
    if png:
        say("rendering the contact sheet")
        with step("render"):
            p = os.path.join(out_dir, "demo.png")
            render_sheet(data, transferred, edited, edit_index, sz, p, moved)
        paths["png"] = p
    if blend:
        say("writing demo.blend")
        with step("blend"):
            p = os.path.join(out_dir, "demo.blend")
            from .blendfile import write_blend
            write_blend(p, data, corr, transferred, edited, edit_index, sculpt)
        paths["blend"] = p
    timings = steps.timings
    timings["total"] = sum(timings.values())
    return DemoResult(paths, timings, stats, transferred, edited, edit_index)


def _check_arguments(out_dir, frames, size):
    """``(DemoSize, frames, out_dir)`` checked; DeformationTransferError on a bad one."""
    from ...solver.errors import DeformationTransferError
    if size not in SIZES:
        raise DeformationTransferError(f"unknown demo size '{size}' (choose from {', '.join(SIZES)})")
    sz = SIZES[size]
    k = sz.frames if frames is None else int(frames)
    if k < 2 or k > 1000:
        raise DeformationTransferError(f"--frames must be between 2 and 1000, got {k}")
    out_dir = os.fspath(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise DeformationTransferError(f"--out '{out_dir}' exists and is not a directory")
    return sz, k, out_dir


class _Steps:
    """Seconds per demo step (``with steps.step(name):``), one progress line per finished step."""

    def __init__(self, say):
        self.say, self.timings = say, {}

    @contextlib.contextmanager
    def step(self, name):
        t0 = time.perf_counter()
        yield
        self.timings[name] = time.perf_counter() - t0
        self.say(f"{name}: {self.timings[name]:.2f} s")


def _edit_step(data, transferred, steps, stats):
    """A bump sculpted on the target at the middle frame, propagated over the transferred walk.
    Returns ``(edit_index, sculpt (nt, 3), edited (k, nt, 3), moved (nt,) bool)``; the edit's
    checks go into ``stats``."""
    from ...solver.errors import DeformationTransferError
    from ...solver.mesh import bounding_box_diagonal
    from ...tooling.procedural import bump
    Vt, Ft = data.target_world, data.target.triangles
    k = len(transferred)
    edit_index = k // 2
    lm = data.target.landmarks[EDIT_LANDMARK]
    diag = bounding_box_diagonal(Vt)
    height, radius = 0.04 * diag, 0.12 * diag
    sculpt = bump(transferred[edit_index], Ft, lm, height, radius)
    steps.say(f"propagating an edit of frame {edit_index + 1} (a bump at the {EDIT_LANDMARK} landmark)")
    with steps.step("edit"):
        edited = propagate_edit(Vt, Ft, transferred, edit_index, sculpt)
    moved = np.linalg.norm(sculpt - transferred[edit_index], axis=1) > 1e-9
    stats["edit_frame_error_relative"] = float(
        np.abs(edited[edit_index] - sculpt).max() / diag)
    stats["edit_apex_offset_relative"] = [float(np.linalg.norm(edited[i, lm] - transferred[i, lm]) / diag)
                                          for i in range(k)]
    for arr, what in ((transferred, "transfer"), (edited, "edit")):
        if not np.all(np.isfinite(arr)):
            raise DeformationTransferError(f"the {what} produced non-finite coordinates")
    return edit_index, sculpt, edited, moved
