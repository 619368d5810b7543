"""A tiny 5 x 7 bitmap font (drawn for this project) and text drawing into float images.

Lower-case letters are drawn as capitals; characters without a glyph draw as a blank.
"""
from __future__ import annotations

import numpy as np

__all__ = ["GLYPH_W", "GLYPH_H", "text_mask", "draw_text", "text_width"]

GLYPH_W, GLYPH_H = 5, 7

# Each glyph: 7 rows of 5 columns, '#' = ink.
_GLYPHS = {
    "A": ".###. #...# #...# ##### #...# #...# #...#",
    "B": "####. #...# #...# ####. #...# #...# ####.",
    "C": ".###. #...# #.... #.... #.... #...# .###.",
    "D": "###.. #..#. #...# #...# #...# #..#. ###..",
    "E": "##### #.... #.... ####. #.... #.... #####",
    "F": "##### #.... #.... ####. #.... #.... #....",
    "G": ".###. #...# #.... #.### #...# #...# .####",
    "H": "#...# #...# #...# ##### #...# #...# #...#",
    "I": ".###. ..#.. ..#.. ..#.. ..#.. ..#.. .###.",
    "J": "..### ...#. ...#. ...#. ...#. #..#. .##..",
    "K": "#...# #..#. #.#.. ##... #.#.. #..#. #...#",
    "L": "#.... #.... #.... #.... #.... #.... #####",
    "M": "#...# ##.## #.#.# #.#.# #...# #...# #...#",
    "N": "#...# #...# ##..# #.#.# #..## #...# #...#",
    "O": ".###. #...# #...# #...# #...# #...# .###.",
    "P": "####. #...# #...# ####. #.... #.... #....",
    "Q": ".###. #...# #...# #...# #.#.# #..#. .##.#",
    "R": "####. #...# #...# ####. #.#.. #..#. #...#",
    "S": ".#### #.... #.... .###. ....# ....# ####.",
    "T": "##### ..#.. ..#.. ..#.. ..#.. ..#.. ..#..",
    "U": "#...# #...# #...# #...# #...# #...# .###.",
    "V": "#...# #...# #...# #...# #...# .#.#. ..#..",
    "W": "#...# #...# #...# #.#.# #.#.# #.#.# .#.#.",
    "X": "#...# #...# .#.#. ..#.. .#.#. #...# #...#",
    "Y": "#...# #...# .#.#. ..#.. ..#.. ..#.. ..#..",
    "Z": "##### ....# ...#. ..#.. .#... #.... #####",
    "0": ".###. #...# #..## #.#.# ##..# #...# .###.",
    "1": "..#.. .##.. ..#.. ..#.. ..#.. ..#.. .###.",
    "2": ".###. #...# ....# ...#. ..#.. .#... #####",
    "3": "####. ....# ....# .###. ....# ....# ####.",
    "4": "...#. ..##. .#.#. #..#. ##### ...#. ...#.",
    "5": "##### #.... ####. ....# ....# #...# .###.",
    "6": ".###. #.... #.... ####. #...# #...# .###.",
    "7": "##### ....# ...#. ..#.. .#... .#... .#...",
    "8": ".###. #...# #...# .###. #...# #...# .###.",
    "9": ".###. #...# #...# .#### ....# ....# .###.",
    " ": "..... ..... ..... ..... ..... ..... .....",
    ".": "..... ..... ..... ..... ..... .##.. .##..",
    ",": "..... ..... ..... ..... .##.. ..#.. .#...",
    ":": "..... .##.. .##.. ..... .##.. .##.. .....",
    "-": "..... ..... ..... ####. ..... ..... .....",
    "+": "..... ..#.. ..#.. ##### ..#.. ..#.. .....",
    "/": "....# ....# ...#. ..#.. .#... #.... #....",
    "(": "...#. ..#.. .#... .#... .#... ..#.. ...#.",
    ")": ".#... ..#.. ...#. ...#. ...#. ..#.. .#...",
    "=": "..... ..... ##### ..... ##### ..... .....",
    "%": "##..# ##.#. ...#. ..#.. .#... .#.## #..##",
    "#": ".#.#. ##### .#.#. .#.#. .#.#. ##### .#.#.",
    "*": "..... #.#.# .###. ##### .###. #.#.# .....",
    "_": "..... ..... ..... ..... ..... ..... #####",
    ">": ".#... ..#.. ...#. ....# ...#. ..#.. .#...",
    "<": "...#. ..#.. .#... #.... .#... ..#.. ...#.",
}


def _build():
    table = {}
    for ch, spec in _GLYPHS.items():
        rows = spec.split()
        assert len(rows) == GLYPH_H and all(len(r) == GLYPH_W for r in rows), ch
        table[ch] = np.array([[c == "#" for c in r] for r in rows], dtype=bool)
    return table


_TABLE = _build()


def text_width(text: str, scale: int = 1) -> int:
    """Width in pixels of ``text`` (one pixel column between glyphs, times ``scale``)."""
    n = len(text)
    return 0 if n == 0 else (n * (GLYPH_W + 1) - 1) * int(scale)


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """Boolean ink mask ``(7 * scale, text_width)`` of one line of text."""
    s = int(scale)
    if s < 1:
        raise ValueError("text scale must be >= 1")
    w = text_width(text, 1)
    mask = np.zeros((GLYPH_H, max(w, 0)), dtype=bool)
    for i, ch in enumerate(text):
        g = _TABLE.get(ch.upper(), _TABLE[" "])
        mask[:, i * (GLYPH_W + 1):i * (GLYPH_W + 1) + GLYPH_W] = g
    return np.repeat(np.repeat(mask, s, axis=0), s, axis=1)


def draw_text(image: np.ndarray, text: str, x: int, y: int, color=(0.0, 0.0, 0.0),
              scale: int = 1) -> np.ndarray:
    """Draw ``text`` into the float image ``(h, w, 3)`` in place with its top-left corner at
    pixel ``(x, y)``; ink outside the image is clipped. Returns the image."""
    m = text_mask(text, scale)
    h, w = image.shape[:2]
    x0, y0 = max(int(x), 0), max(int(y), 0)
    x1, y1 = min(int(x) + m.shape[1], w), min(int(y) + m.shape[0], h)
    if x1 <= x0 or y1 <= y0:
        return image
    sub = m[y0 - int(y):y1 - int(y), x0 - int(x):x1 - int(x)]
    region = image[y0:y1, x0:x1]
    region[sub] = np.asarray(color, dtype=np.float64)
    return image
