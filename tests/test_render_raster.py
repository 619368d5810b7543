"""Headless renderer: PNG bytes, rasteriser coverage/depth/shading against hand-computed
truths, font and contact-sheet layout."""
import struct
import zlib

import numpy as np
import pytest

from deformation_transfer.tooling.render import (PNGError, RenderError, contact_sheet, decode_png,
                                         encode_png, frame_points, read_png, render_mesh,
                                         text_mask, text_width, view_rotation, write_png)
from deformation_transfer.tooling.render.raster import Framing


def _png_with_filters(img, filters):
    """An independent PNG encoder that applies the given row filters (1=Sub, 2=Up)."""
    h, w, c = img.shape
    rows = []
    prev = np.zeros(w * c, dtype=np.int64)
    for y in range(h):
        line = img[y].reshape(-1).astype(np.int64)
        f = filters[y % len(filters)]
        if f == 0:
            out = line
        elif f == 1:
            left = np.concatenate([np.zeros(c, np.int64), line[:-c]])
            out = (line - left) % 256
        elif f == 2:
            out = (line - prev) % 256
        elif f == 3:
            left = np.concatenate([np.zeros(c, np.int64), line[:-c]])
            out = (line - (left + prev) // 2) % 256
        rows.append(bytes([f]) + bytes(out.astype(np.uint8)))
        prev = line

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


def test_png_round_trip_and_layout(tmp_path):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(13, 17, 3), dtype=np.uint8)
    p = write_png(tmp_path / "a.png", img)
    data = open(p, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", data[16:24])
    assert (w, h) == (17, 13)
    assert np.array_equal(read_png(p), img)
    rgba = rng.integers(0, 256, size=(4, 5, 4), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(rgba)), rgba)
    grey = rng.integers(0, 256, size=(6, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(encode_png(grey))[..., 0], grey)
    # floats in [0, 1] are rounded to 8 bits
    f = np.array([[[0.0, 0.5, 1.0]]])
    assert decode_png(encode_png(f))[0, 0].tolist() == [0, 128, 255]


def test_png_decoder_reads_other_filters():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, size=(8, 9, 3), dtype=np.uint8)
    assert np.array_equal(decode_png(_png_with_filters(img, [1, 2, 3, 0])), img)


def test_png_bad_input():
    with pytest.raises(PNGError):
        encode_png(np.zeros((3, 3, 2)))
    with pytest.raises(PNGError):
        encode_png(np.full((2, 2, 3), np.nan))
    with pytest.raises(PNGError):
        decode_png(b"not a png at all")
    bad = bytearray(encode_png(np.zeros((2, 2, 3), np.uint8)))
    bad[30] ^= 0xFF          # inside IHDR/IDAT -> CRC mismatch
    with pytest.raises(PNGError):
        decode_png(bytes(bad))


def _front_view():
    # camera on +Z looking down: screen right = +X, up = +Y  (elevation 90 is refused, so
    # build the rotation by hand)
    return np.eye(3)


def test_square_covers_its_area_exactly():
    # a 40 x 20 pixel rectangle (pixel-aligned) made of two triangles, facing the viewer
    V = np.array([[0, 0, 0], [40, 0, 0], [40, 20, 0], [0, 20, 0]], dtype=float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    fr = Framing(center=np.array([20.0, 10.0]), scale=1.0, width=60, height=40)
    img = render_mesh(V, F, 60, 40, rotation=_front_view(), framing=fr, color=(1, 0, 0),
                      background=(0, 0, 1), light=(0, 0, 1), ambient=0.2, supersample=1)
    red = (img[..., 0] > 0.5)
    assert red.sum() == 40 * 20                     # exactly the pixel centres inside
    ys, xs = np.nonzero(red)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 49, 10, 29)
    # light along the normal: full intensity; background untouched elsewhere
    assert np.allclose(img[red], [1, 0, 0])
    assert np.allclose(img[~red], [0, 0, 1])


def test_triangle_area_and_lambert_shade():
    # right triangle with legs 50 px: area 1250 px^2 (pixel-centre count within the border)
    V = np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0]], dtype=float)
    F = np.array([[0, 1, 2]])
    fr = Framing(center=np.array([25.0, 25.0]), scale=1.0, width=70, height=70)
    L = np.array([0.0, 0.6, 0.8])  # |n . l| = 0.8
    img = render_mesh(V, F, 70, 70, rotation=_front_view(), framing=fr, color=(1, 1, 1),
                      background=(0, 0, 0), light=L, ambient=0.25, supersample=1)
    ink = img[..., 0] > 0
    assert abs(int(ink.sum()) - 1250) <= 50 + 1     # one border row of pixels at most
    assert np.allclose(img[ink], 0.25 + 0.75 * 0.8)


def test_depth_test_nearest_wins():
    # two overlapping squares; the blue one is nearer the viewer (larger z)
    sq = np.array([[0, 0], [30, 0], [30, 30], [0, 30]], dtype=float)
    V = np.concatenate([np.c_[sq, np.zeros(4)], np.c_[sq + 10, np.full(4, 1.0)]])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    cols = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=float)
    fr = Framing(center=np.array([20.0, 20.0]), scale=1.0, width=40, height=40)
    for order in (slice(None), slice(None, None, -1)):   # draw order must not matter
        img = render_mesh(V, F[order], 40, 40, rotation=_front_view(), framing=fr,
                          face_colors=cols[order], background=(1, 1, 1), light=(0, 0, 1),
                          supersample=1)
        # screen y is flipped: world (25, 25) -> pixel row 40 - 25 - ... ; test overlap centre
        px = fr.to_pixels(np.array([[25.0, 25.0, 0.0]]))[0]
        assert np.allclose(img[int(px[1]), int(px[0])], [0, 0, 1])
        px = fr.to_pixels(np.array([[5.0, 5.0, 0.0]]))[0]
        assert np.allclose(img[int(px[1]), int(px[0])], [1, 0, 0])


def test_view_rotation_is_orthonormal_and_side_view():
    R = view_rotation(-90, 0)
    assert np.allclose(R @ R.T, np.eye(3))
    assert np.allclose(R[0], [1, 0, 0]) and np.allclose(R[1], [0, 0, 1])
    with pytest.raises(RenderError):
        view_rotation(0, 90)


def test_framing_fits_points_and_supersample_consistent():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(50, 3))
    fr = frame_points(P, 100, 80, margin=0.1)
    px = fr.to_pixels(P @ view_rotation().T)
    assert px[:, 0].min() >= 10 - 1e-9 and px[:, 0].max() <= 90 + 1e-9
    assert px[:, 1].min() >= 8 - 1e-9 and px[:, 1].max() <= 72 + 1e-9
    # an icosahedron-like blob renders inside its box at both sample rates
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    a = render_mesh(V, F, 64, 64, supersample=1, background=(1, 1, 1))
    b = render_mesh(V, F, 64, 64, supersample=3, background=(1, 1, 1))
    cov_a, cov_b = (a < 0.999).any(-1).mean(), (1 - b.min(-1)).mean()
    assert 0.2 < cov_a < 0.9 and abs(cov_a - (b < 0.999).any(-1).mean()) < 0.05
    assert np.isfinite(cov_b)


def test_render_bad_input():
    V = np.zeros((3, 3))
    F = np.array([[0, 1, 2]])
    with pytest.raises(RenderError):
        render_mesh(V, np.array([[0, 1, 5]]), 10, 10)
    with pytest.raises(RenderError):
        render_mesh(np.full((3, 3), np.nan), F, 10, 10)
    with pytest.raises(RenderError):
        render_mesh(np.eye(3), F, 0, 10)


def test_font_and_contact_sheet():
    m = text_mask("I", 1)
    assert m.shape == (7, 5) and m[0].tolist() == [False, True, True, True, False]
    assert text_mask("AB", 2).shape == (14, text_width("AB", 2)) == (14, 22)
    tile = np.zeros((10, 12, 3))
    sheet = contact_sheet([[tile, tile, tile], [tile]], labels=["ROW 1", "ROW 2"],
                          captions=[["1", "2", "3"], ["4"]], title="T", pad=4)
    line = 7 + 4
    assert sheet.shape == (4 + line + 4 + 2 * (line + 10 + line + 4), 4 + 3 * 16, 3)
    # text ink is dark, tiles are black, background is white
    assert sheet.min() == 0.0 and sheet.max() == 1.0
    with pytest.raises(ValueError):
        contact_sheet([[tile, np.zeros((5, 5, 3))]])
