"""Contact sheets: rows of equally sized thumbnails with a label over each row and an
optional caption under each thumbnail (float images in [0, 1])."""
from __future__ import annotations

import numpy as np

from .font import GLYPH_H, draw_text, text_width

__all__ = ["contact_sheet"]


def contact_sheet(rows, labels=None, captions=None, title: str | None = None, pad: int = 6,
                  background=(1.0, 1.0, 1.0), text_color=(0.1, 0.1, 0.1),
                  text_scale: int = 1) -> np.ndarray:
    """Compose ``rows`` (list of lists of ``(h, w, 3)`` images, all the same size; rows may
    be shorter than the longest) into one image ``(H, W, 3)``.

    labels: one string per row (drawn above it) or None; captions: per row a list of strings,
    one under each image, or None; title: a line at the top.
    """
    rows = [list(r) for r in rows]
    if not rows or not any(rows):
        raise ValueError("contact_sheet needs at least one image")
    h, w = np.asarray(next(im for r in rows for im in r)).shape[:2]
    for r in rows:
        for im in r:
            if np.asarray(im).shape[:2] != (h, w):
                raise ValueError("all contact-sheet images must have the same size")
    line = GLYPH_H * text_scale + 4
    ncol = max(len(r) for r in rows)
    has_caps = captions is not None and any(captions)
    row_h = (line if labels is not None else 0) + h + (line if has_caps else 0) + pad
    top = pad + (line + pad if title else 0)
    W = pad + ncol * (w + pad)
    H = top + len(rows) * row_h
    out = np.empty((H, W, 3))
    out[:] = np.asarray(background, dtype=np.float64)
    if title:
        draw_text(out, title, pad, pad, text_color, text_scale)
    y = top
    for i, r in enumerate(rows):
        if labels is not None:
            draw_text(out, labels[i] or "", pad, y + 1, text_color, text_scale)
            y += line
        for j, im in enumerate(r):
            x = pad + j * (w + pad)
            out[y:y + h, x:x + w] = np.asarray(im, dtype=np.float64)[..., :3]
            if has_caps and captions[i] and j < len(captions[i]):
                cap = captions[i][j] or ""
                cx = x + max(0, (w - text_width(cap, text_scale)) // 2)
                draw_text(out, cap, cx, y + h + 2, text_color, text_scale)
        y += h + (line if has_caps else 0) + pad
    return out
