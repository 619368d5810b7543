"""Readers stop at a sane bound per file and say why (issue 10 case 6), and the vectorised
OBJ reader gives what the file holds on every layout (issue 14)."""
import os

import numpy as np
import pytest

from deformation_transfer.frontends import cli
from deformation_transfer.fileio import (FileFormatError, read_markers, read_obj, read_pc2,
                                         read_pc2_header, write_obj, write_pc2)
from deformation_transfer.fileio import _common, obj

DEV_ZERO = "/dev/zero"
needs_dev_zero = pytest.mark.skipif(not os.path.exists(DEV_ZERO), reason="no /dev/zero")


@needs_dev_zero
@pytest.mark.parametrize("reader", [read_obj, read_markers, read_pc2, read_pc2_header])
def test_endless_device_is_refused_at_once(reader):
    """/dev/zero never ends: each reader stops (NUL bytes in a text file, or a PC2 header
    that is not one) instead of reading until memory runs out."""
    with pytest.raises(FileFormatError, match="not a text file|not a PC2 file"):
        reader(DEV_ZERO)


@needs_dev_zero
def test_dev_zero_as_a_pose_on_the_command_line(tmp_path, capsys):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    F = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]
    write_obj(tmp_path / "ref.obj", V, F)
    code = cli.main(["transfer", "--source", str(tmp_path / "ref.obj"), "--target",
                     str(tmp_path / "ref.obj"), "--correspondence", "identity", "--out",
                     str(tmp_path / "out"), "-q", DEV_ZERO])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("deformation-transfer: error: ") and err.count("\n") == 1, err
    assert "/dev/zero" in err and "not a text file" in err
    assert sorted(os.listdir(tmp_path)) == ["ref.obj"]


def test_files_above_the_bound_are_refused_before_reading(tmp_path, monkeypatch):
    write_obj(tmp_path / "m.obj", np.eye(3), [[0, 1, 2]])
    (tmp_path / "k.txt").write_text("0 0\n1 1\n")
    size = os.path.getsize(tmp_path / "m.obj")
    monkeypatch.setattr(_common, "MAX_TEXT_BYTES", size - 1)
    with pytest.raises(FileFormatError, match=r"larger than .*the most read from one file"):
        read_obj(tmp_path / "m.obj")
    monkeypatch.setattr(_common, "MAX_TEXT_BYTES", size)
    assert read_obj(tmp_path / "m.obj").n_vertices == 3          # exactly at the bound: fine
    # the bound for one device or pipe read in chunks
    monkeypatch.setattr(_common, "_CHUNK", 4)
    if not os.path.exists("/proc/self/fd"):
        return
    r, w = os.pipe()
    os.write(w, b"v 0 0 0\n" * 8)
    os.close(w)
    try:
        with pytest.raises(FileFormatError, match="larger than"):
            _common.read_bytes(f"/proc/self/fd/{r}", "OBJ file", limit=40)
    finally:
        os.close(r)


def test_pc2_shorter_or_longer_than_its_header(tmp_path):
    X = np.arange(2 * 5 * 3, dtype=np.float32).reshape(2, 5, 3)
    write_pc2(tmp_path / "a.pc2", X, start=3.0)
    frames, start, rate = read_pc2(tmp_path / "a.pc2")
    np.testing.assert_array_equal(frames, X)
    assert (start, rate) == (3.0, 1.0) and frames.dtype == np.float32
    data = (tmp_path / "a.pc2").read_bytes()
    (tmp_path / "short.pc2").write_bytes(data[:-4])
    (tmp_path / "long.pc2").write_bytes(data + b"\0" * 12)
    for name in ("short.pc2", "long.pc2"):
        with pytest.raises(FileFormatError, match="bytes but its header"):
            read_pc2(tmp_path / name)


def _mesh(seed):
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(40, 3)) * 10.0 ** rng.integers(-8, 8, size=(40, 1))
    polys = [list(rng.choice(40, size=k, replace=False)) for k in
             rng.choice([3, 4, 5, 3, 4], size=25)]
    polys.append(list(rng.permutation(40)) * 8)                 # 320 corners (> 255)
    return V, polys


def _render(V, polys, layout, rng):
    """OBJ text of (V, polys) in one of several layouts; returns str."""
    vl = ["v %.17g %.17g %.17g" % tuple(v) for v in V]
    fl = []
    order = np.arange(len(V))
    for k, p in enumerate(polys):
        if layout == "negative":            # all faces after the vertices: -(n - i)
            cs = [str(i - len(V)) for i in p]
        elif layout in ("slash2", "slash3", "slashslash"):
            fmt = {"slash2": "{}/{}", "slash3": "{}/{}/{}", "slashslash": "{}//{}"}[layout]
            cs = [fmt.format(i + 1, k + 1, 7) for i in p]
        else:
            cs = [str(i + 1) for i in p]
        fl.append("f " + " ".join(cs))
    lines = ["# made by a test", "o thing", "mtllib x.mtl"] + vl + ["vt 0.5 0.5", "vn 0 0 1",
                                                                   "s off"] + fl
    if layout == "interleaved":             # many runs: v, comment, f, v, ...; indices valid
        lines = ["# head"]
        fi = 0
        for i, v in enumerate(vl):
            lines += [v, "# c%d" % i, "vt 0 0"]
            while fi < len(polys) and max(polys[fi]) <= i:
                lines.append(fl[fi])
                fi += 1
        lines += fl[fi:]                    # 300 runs of v lines (> 256: the mask path)
    text = "\n".join(lines)
    if layout == "crlf":
        text = text.replace("\n", "\r\n")
    if layout == "bom":
        text = "\ufeff" + text
    if layout != "no_final_newline":
        text += "\n"
    if layout == "tabs":
        text = text.replace("v ", "v\t").replace("f ", "f\t")
    if layout == "indented":
        text = text.replace("\nv ", "\n  v ")
    return text


@pytest.mark.parametrize("layout", ["plain", "negative", "slash2", "slash3", "slashslash",
                                    "interleaved", "crlf", "bom", "no_final_newline", "tabs",
                                    "indented"])
def test_obj_layouts_read_exactly_what_was_written(tmp_path, layout):
    """Independent truth: the arrays the text was made from (bit-exact coordinates, every
    corner, fan triangles), whichever path (vectorised or per line) the layout takes."""
    V, polys = _mesh(3)
    rng = np.random.default_rng(4)
    if layout == "interleaved":
        V = np.repeat(V, 8, axis=0)[:300]
        polys = [[int(a), int(b), int(c)] for a, b, c in
                 np.sort(rng.choice(300, size=(200, 3)), axis=1) if a != b != c != a]
    path = tmp_path / "m.obj"
    path.write_bytes(_render(V, polys, layout, rng).encode("utf-8"))
    m = read_obj(path)
    fast = obj._read_obj_fast(path.read_bytes()) is not None
    assert fast == (layout not in ("tabs", "indented"))      # which path was taken
    np.testing.assert_array_equal(m.vertices, V)
    np.testing.assert_array_equal(m.loop_total, [len(p) for p in polys])
    np.testing.assert_array_equal(m.corner_verts, np.concatenate(polys))
    tris = [(p[0], p[j], p[j + 1]) for p in polys for j in range(1, len(p) - 1)]
    np.testing.assert_array_equal(m.triangles, tris)


@pytest.mark.parametrize("text, match", [
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4: face vertex index 4 is out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4: a face needs at least 3 corners"),
    ("v 0 0 0\nv 1 0 inf\nv 0 1 0\nf 1 2 3\n", "line 2: non-finite"),
    ("v 0 0 0\nv 1 0 x\nv 0 1 0\nf 1 2 3\n", "line 2: a vertex needs three numbers"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", "line 4: face vertex index 0 is out of range"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n", "line 4: face vertex index -4"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 q\n", "line 4: bad face corner 'q'"),
])
def test_obj_errors_still_name_the_line(tmp_path, text, match):
    (tmp_path / "e.obj").write_text(text)
    with pytest.raises(FileFormatError, match=match):
        read_obj(tmp_path / "e.obj")
