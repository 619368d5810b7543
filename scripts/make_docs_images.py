#!/usr/bin/env python3
"""Render the README's images with the project's own tools (no GPU, no display).

    .venv/bin/python scripts/make_docs_images.py [--out docs/images]

Writes ``demo.png`` (the demo's contact sheet) and ``correspondence.png``: the demo's source and
target reference poses coloured as Blender's "Color Correspondence" button colours them (source by
position, each target triangle by a paired source triangle), and the fitted mesh.
"""
import argparse
import os
import shutil
import tempfile

import numpy as np

from deformation_transfer.correspondence import fit_correspondence
from deformation_transfer.correspondence.colors import source_triangle_colors, target_triangle_colors
from deformation_transfer.frontends.demo.pipeline import SIZES, build_data, run_demo
from deformation_transfer.tooling.render import contact_sheet, render_mesh, view_rotation, write_png


def correspondence_image(path):
    data = build_data(SIZES["full"], 2)
    Vs, Fs = data.source.vertices, data.source.triangles
    Vt, Ft = data.target_world, data.target.triangles
    corr = fit_correspondence(Vs, Fs, Vt, Ft, data.markers)
    src_colors = source_triangle_colors(Vs, Fs)
    tgt_colors = target_triangle_colors(src_colors, corr.pairs, len(Ft))
    R = view_rotation(-72.0, 14.0)
    w, h = 300, 220
    fitted_F = Fs if corr.fitted == "source" else Ft
    fitted_colors = src_colors if corr.fitted == "source" else tgt_colors
    row = [render_mesh(Vs, Fs, w, h, R, face_colors=src_colors, ambient=0.45),
           render_mesh(Vt, Ft, w, h, R, face_colors=tgt_colors, ambient=0.45),
           render_mesh(corr.fitted_vertices, fitted_F, w, h, R, face_colors=fitted_colors, ambient=0.45)]
    sheet = contact_sheet([row], labels=["COLOR CORRESPONDENCE"],
                          captions=[["SOURCE", "TARGET (PAIRED COLOURS)", f"FITTED {corr.fitted.upper()}"]])
    write_png(path, sheet)
    return corr


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                  "docs", "images"))
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        res = run_demo(tmp, blend=False)
        shutil.copy(res.paths["png"], os.path.join(args.out, "demo.png"))
    corr = correspondence_image(os.path.join(args.out, "correspondence.png"))
    print(f"wrote {args.out}/demo.png and correspondence.png "
          f"(coverage: {np.round(corr.stats.get('target_paired_fraction', np.nan), 3)} of target triangles paired)")


if __name__ == "__main__":
    main()
