"""The vectorised OBJ reader (issue 14, input at disk speed): its numbers are ``float()``'s to the
bit, its faces the per-line reader's, across block boundaries and every layout writers produce;
``read_obj_pose`` (what the front ends read poses with) agrees with ``read_obj``."""
import random

import numpy as np
import pytest

from deformation_transfer.fileio import (FileFormatError, read_obj, read_obj_pose, write_obj)
from deformation_transfer.fileio import _numbers   # the package's own helper, tested directly

@pytest.fixture(autouse=True)
def small_blocks(monkeypatch):
    """Blocks of 64 KiB (numbers) and 32 KiB (faces) instead of the reader's few MiB: the texts
    here span many blocks, so every block boundary case is met."""
    monkeypatch.setattr(_numbers, "_CHUNK", 1 << 16)
    monkeypatch.setattr(_numbers, "_FACE_CHUNK", 1 << 15)


EDGE_TOKENS = [
    "0", "-0", "0.0", "-0.0", "+0", ".5", "5.", "-.5", "+1", "1e5", "1E-5", "1e+05", "-1e-05",
    "9007199254740992", "9007199254740993", "9007199254740993.0", "9007199254740992.5",
    "9007199254740993.5", "18014398509481985", "0.1", "0.30000000000000004", "1e22", "1e23",
    "12345678901234567e5", "1e-320", "5e-324", "4.9406564584124654e-324",
    "2.2250738585072014e-308", "2.2250738585072011e-308", "1.7976931348623157e308", "1e308",
    "123456789012345678901234567890", "0.000000000000000000000000001",
    "1.00000000000000011102230246251565404236316680908203125",   # a tie: rounds to even
    "1.00000000000000011102230246251565404236316680908203124",
    "1.00000000000000011102230246251565404236316680908203126",
    "0.00012345678901234567", "-0.00012345678901234567", "99999999999999999999",
    "9999999999999999999", "1844674407370955161", "18446744073709551615", "0.5e-3",
    "-12345678.5", "1234567.125", "12345678", "123456789", "00000000000000000001.5",
    "7.2057594037927933e16", "1e-300", "1e-301", "8.98846567431158e307",
]


def _tokens(n, seed):
    """n decimal strings in the forms writers produce (and a few they do not)."""
    rng = np.random.default_rng(seed)
    pick = random.Random(seed)
    X = rng.standard_normal(n) * np.exp(rng.uniform(-40, 40, n))
    forms = ["%.17g", "%.6f", "%.4f", "%.16g", "%r", "%.3e", "%.20f", "%.18e", "%.9g", "%.1f"]
    out = []
    for x in X.tolist():
        t = pick.choice(forms) % x
        if pick.random() < 0.02:
            t = "+" + t.lstrip("-")
        out.append(t)
    return out + EDGE_TOKENS


def _parse(tokens, per_line=3):
    tokens = tokens[:len(tokens) - len(tokens) % per_line]
    lines = [" ".join(tokens[i:i + per_line]) for i in range(0, len(tokens), per_line)]
    text = "".join(f" {ln}\n" for ln in lines).encode()
    return tokens, _numbers.parse_decimals(np.frombuffer(text, np.uint8), per_line)


@pytest.mark.parametrize("seed", [0, 1])
def test_decimals_are_float_to_the_bit(seed, monkeypatch):
    if seed:
        monkeypatch.setattr(_numbers, "_CHUNK", 1 << 21)        # the reader's own block size
    tokens, x = _parse(_tokens(60000, seed))   # > 1 MiB: several blocks (seed 0)
    ref = np.array([float(t) for t in tokens])
    assert x is not None and x.shape == ref.shape
    assert x.view(np.uint64).tolist() == ref.view(np.uint64).tolist()   # signed zeros too


def test_short_decimals_as_blender_writes_them():
    rng = np.random.default_rng(3)
    X = rng.standard_normal(30000) * 3
    tokens = ["%.6f" % x for x in X] + ["%.4f" % x for x in X[:999]] + ["-0.000000", "0.000000"]
    tokens, x = _parse(tokens)
    ref = np.array([float(t) for t in tokens])
    assert x.view(np.uint64).tolist() == ref.view(np.uint64).tolist()


@pytest.mark.parametrize("bad", ["1.2.3", "1e", "e5", "-", ".", "1-2", "nan", "inf", "0x10",
                                 "1_0", "1,5", "--1", "1e5.0", "1ee5", "+-1", "1e+", "\x01"])
def test_anything_else_is_left_to_the_slow_reader(bad):
    assert _parse(["1.5", bad, "2"])[1] is None


def test_a_line_with_another_count_is_left_to_the_slow_reader():
    text = b" 1 2\n 3 4 5 6\n"
    assert _numbers.parse_decimals(np.frombuffer(text, np.uint8), 3) is None


def _write(path, text):
    path.write_bytes(text.encode())
    return path


def _reference_faces(text):
    """(loop_total, corner_verts) by a plain per-line reading (heads of the corners, 1-based)."""
    counts, corners = [], []
    for ln in text.splitlines():
        if ln.startswith("f "):
            toks = ln.split()[1:]
            counts.append(len(toks))
            corners += [int(t.split("/")[0]) - 1 for t in toks]
    return counts, corners


def _grid(n):
    side = int(np.sqrt(n))
    i, j = np.meshgrid(np.arange(side - 1), np.arange(side - 1), indexing="ij")
    a = (i * side + j).ravel()
    quads = np.stack([a, a + side, a + side + 1, a + 1], axis=1)
    rng = np.random.default_rng(0)
    return rng.standard_normal((side * side, 3)), quads


@pytest.mark.parametrize("corner", ["{v}", "{v}/{v}", "{v}//{v}", "{v}/{v}/{v}"])
@pytest.mark.parametrize("shape", ["tris", "quads", "ngons"])
def test_blender_layouts_read_as_the_per_line_reader_does(tmp_path, corner, shape):
    V, quads = _grid(40000)                  # ~2 MiB: several blocks
    if shape == "tris":
        polys = [q[[0, 1, 2]].tolist() for q in quads] + [q[[0, 2, 3]].tolist() for q in quads]
    elif shape == "quads":
        polys = quads.tolist()
    else:
        polys = [list(q) + [int(q[0]) + 2 * 200] for q in quads[:5000]] + quads[5000:].tolist()
    lines = ["# Blender 4.2.0", "mtllib m.mtl", "o Thing"]
    lines += ["v %.6f %.6f %.6f" % tuple(v) for v in V]
    lines += ["vn %.4f %.4f %.4f" % tuple(v / np.linalg.norm(v)) for v in V[:1000]]
    lines += ["vt %.6f %.6f" % tuple(v[:2]) for v in V[:1000]]
    lines += ["s 1", "usemtl Material"]
    lines += ["f " + " ".join(corner.format(v=c + 1) for c in p) for p in polys]
    text = "\n".join(lines) + "\n"
    m = read_obj(_write(tmp_path / "b.obj", text))
    counts, corners = _reference_faces(text)
    assert m.loop_total.tolist() == counts and m.corner_verts.tolist() == corners
    assert m.vertices.tolist() == [[float("%.6f" % x) for x in v] for v in V]
    assert m.triangles.shape[0] == sum(c - 2 for c in counts)


def test_own_files_round_trip_across_blocks(tmp_path):
    V, quads = _grid(30000)
    V[::7] *= 1e-7                           # exponents in %.17g
    V[::11] = np.round(V[::11])              # integers ('1', '-0')
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    p = tmp_path / "own.obj"
    write_obj(p, V, tris)
    m = read_obj(p)
    assert m.vertices.tobytes() == V.tobytes()
    assert np.array_equal(m.triangles, tris) and np.array_equal(m.tri_to_poly, np.arange(len(tris)))


def test_quads_triangulate_like_the_fan():
    from deformation_transfer.fileio import triangulate_fan
    rng = np.random.default_rng(1)
    cv = rng.integers(0, 100, 4 * 50)
    F, t2p = triangulate_fan(np.arange(0, 200, 4), np.full(50, 4), cv)
    q = cv.reshape(50, 4)
    expect = np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
    assert np.array_equal(F, expect) and np.array_equal(t2p, np.repeat(np.arange(50), 2))


def test_read_obj_pose_matches_read_obj(tmp_path):
    V, quads = _grid(2500)
    ref_path = tmp_path / "ref.obj"
    write_obj(ref_path, V, quads)
    ref = read_obj(ref_path)
    assert ref.face_digest is not None
    # the same faces, other vertices: recognised without parsing the faces
    pose = tmp_path / "pose.obj"
    write_obj(pose, V + 1.0, quads)
    X, same = read_obj_pose(pose, ref)
    assert same is True and X.tobytes() == (V + 1.0).tobytes()
    # the same faces written another way (v/vt corners): parsed, still the same
    text = "".join("v %r %r %r\n" % tuple(v.tolist()) for v in V) + "".join(
        "f " + " ".join(f"{c + 1}/{c + 1}" for c in q) + "\n" for q in quads)
    X, same = read_obj_pose(_write(tmp_path / "other.obj", text), ref)
    assert same is True and X.tobytes() == V.tobytes()
    # other faces
    flipped = quads[:, ::-1]
    write_obj(tmp_path / "flip.obj", V, flipped)
    assert read_obj_pose(tmp_path / "flip.obj", ref)[1] is False
    # no faces
    write_obj(tmp_path / "bare.obj", V)
    X, same = read_obj_pose(tmp_path / "bare.obj", ref)
    assert same is None and X.tobytes() == V.tobytes()
    # the reference's faces but fewer vertices: faces checked (an index out of range)
    write_obj(tmp_path / "few.obj", V, quads)
    few = (tmp_path / "few.obj").read_text().split("\n")
    del few[0]
    (tmp_path / "few.obj").write_text("\n".join(few))
    with pytest.raises(FileFormatError, match="out of range"):
        read_obj_pose(tmp_path / "few.obj", ref)
    # the slow reader's layouts (indented lines) give the same answers
    (tmp_path / "indent.obj").write_text("".join("  " + ln + "\n" for ln in
                                                 (tmp_path / "pose.obj").read_text().split("\n")))
    X, same = read_obj_pose(tmp_path / "indent.obj", ref)
    assert same is True and X.tobytes() == (V + 1.0).tobytes()


def test_negative_indices_get_no_digest(tmp_path):
    p = _write(tmp_path / "n.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n")
    m = read_obj(p)
    assert m.face_digest is None and m.corner_verts.tolist() == [0, 1, 2]
    # a pose whose v lines sit elsewhere resolves its relative indices itself
    q = _write(tmp_path / "q.obj", "v 0 0 0\nv 1 0 0\nf -2 -1 1\nv 0 1 0\n")
    assert read_obj_pose(q, m)[1] is False


@pytest.mark.parametrize("text", [
    "v 1 2 3\nv 4 5 6\nf 1 2 1\n", "\ufeffv 1 2 3\r\nv\t4 5 6\r\nvn 0 0 1\r\n",
    "  v 1 2 3\n\tv 4 5 6\nv 7 8 9", "v 1 2 \\\n3\nv 4 5 6\n", "# c\nvt 0 0\nv 1 2 3\nv", "",
    "v 1 2 3\n\n\nv 4 5 6\n\n"])
def test_count_obj_vertices_is_the_readers_count(tmp_path, text):
    from deformation_transfer.fileio.scan import count_obj_vertices
    p = tmp_path / "c.obj"
    p.write_bytes(text.encode())
    expect = sum(1 for ln in text.replace("\\\n", " ").replace("\r\n", "\n").lstrip("\ufeff")
                 .split("\n") if ln.lstrip()[:2] in ("v ", "v\t"))
    assert count_obj_vertices(p) == expect


@pytest.mark.parametrize("corner", ["-{r}", "{v}/-{r}", "+{v}", "{v},{v}", "{v}/{v}x"])
def test_face_corners_beyond_the_fast_grammar(tmp_path, corner):
    """Relative (negative) indices and stray characters go to the general readers: the same
    faces as a per-line reading, or its error."""
    V, quads = _grid(100)
    n = len(V)
    lines = ["v %r %r %r" % tuple(v.tolist()) for v in V]
    lines += ["f " + " ".join(corner.format(v=c + 1, r=n - c) for c in q) for q in quads]
    text = "\n".join(lines) + "\n"
    p = _write(tmp_path / "c.obj", text)
    if corner in ("-{r}",):
        m = read_obj(p)
        assert m.corner_verts.tolist() == quads.ravel().tolist()
    elif corner in ("{v}/-{r}", "+{v}", "{v}/{v}x"):
        m = read_obj(p)                     # the per-line reader reads the heads
        assert m.corner_verts.tolist() == quads.ravel().tolist()
    else:
        with pytest.raises(FileFormatError):
            read_obj(p)


# full-precision tokens: the quotient path every block takes when its exponents lie in -22..0
PRECISE_TOKENS = [
    "0", "-0", "+0", "-0.0", "0e0", "-0e-5", "1", "-1", "0.5", "-0.25", "1.5", "2", "4.0",
    "0.30000000000000004", "0.1", "-0.1", "0.050000000000000003", "1.3", "-1.2999831032372735",
    "9007199254740993", "9007199254740995", "-9007199254740993.0", "1.7976931348623157",
    "0.99999999999999994", "0.99999999999999995", "0.999999999999999944", "1.0000000000000002",
    "1.0000000000000001", "1.00000000000000011", "0.0000000000000000000012345678",
    "1234567890123456789", "9999999999999999999", "123456789012.34567", "4.4501477170144023e-6",
    "2.2250738585072014e-6", "-6.1232339957367660e-5", "1.2246467991473532e-6", "1e-22",
    "9.8813129168249309e-5", "7.2057594037927933e-1", "0.12345678901234567e2",
]


def test_full_precision_decimals_are_float_to_the_bit(monkeypatch):
    """Values that need 17 significant digits (what write_obj prints), 18 and 19 digit
    mantissas, signs, zeros, powers of two (where the neighbour below is half as far), near
    ties: float()'s bits, through the one-quotient path (no exponent outside -22..0)."""
    rng = np.random.default_rng(7)
    X = rng.standard_normal(40000) * np.exp(rng.uniform(-8, 8, 40000))
    X = X[(np.abs(X) >= 1e-4) & (np.abs(X) < 1e5)]          # no exponent in %.17g .. %.19g
    tokens = ["%.17g" % x for x in X.tolist()] + ["%.18g" % x for x in X[:3000].tolist()]
    tokens += ["%.19g" % x for x in X[:3000].tolist()] + PRECISE_TOKENS * 30
    tokens, x = _parse(tokens)
    ref = np.array([float(t) for t in tokens])
    assert x is not None
    assert x.view(np.uint64).tolist() == ref.view(np.uint64).tolist()
    quotients = []                      # every block took the one-quotient path
    real = _numbers._dd_quotient
    monkeypatch.setattr(_numbers, "_dd_quotient", lambda *a: quotients.append(1) or real(*a))
    monkeypatch.setattr(_numbers, "_to_float_general", None)
    assert _parse(tokens)[1].tobytes() == x.tobytes() and quotients


@pytest.mark.parametrize("token", PRECISE_TOKENS + ["-1e-30", "1e+30", "5e-324", "1e400",
                                                   "0.0000000000000000000012345678901234567",
                                                   "-6.1232339957367660e-17", "-0e5"])
def test_each_precise_token_alone(token):
    """One token a block (no other token decides the block's path)."""
    tokens, x = _parse([token, "-" + token.lstrip("+-"), "0"])
    assert x is not None
    ref = np.array([float(t) for t in tokens])
    assert x.view(np.uint64).tolist() == ref.view(np.uint64).tolist()


def _per_line(path):
    """The per-line reader's mesh of ``path`` (the reference for the vectorised one)."""
    from deformation_transfer.fileio import obj
    data = path.read_bytes()
    return obj._read_obj_lines(data, str(path), "OBJ file")


@pytest.mark.parametrize("layout, runs", [
    ("ours", True), ("blender", True), ("comment_between", True), ("comment_inside_v", False),
    ("v_after_faces", False), ("tabs_in_v", True), ("no_final_newline", True),
    ("vertices_only", True), ("usemtl_between_faces", False), ("vt_inside_v", False),
    ("indented_outside", False)])
def test_runs_of_lines_read_what_the_per_line_reader_reads(tmp_path, layout, runs):
    """The v and f lines found as runs by byte searches: taken where the layout allows it (else
    the lines are classified one by one), the same mesh as the per-line reader either way."""
    from deformation_transfer.fileio import obj
    V, quads = _grid(3000)
    vl = ["v %.17g %.17g %.17g" % tuple(v) for v in V.tolist()]
    fl = ["f " + " ".join(str(c + 1) for c in q) for q in quads.tolist()]
    head = ["# test", "o thing"]
    if layout == "blender":
        lines = head + vl + ["vn 0 0 1"] * 50 + ["vt 0.5 0.5"] * 50 + ["s 1", "usemtl M"] + fl
    elif layout == "comment_between":
        lines = head + vl + ["# faces"] + fl
    elif layout == "comment_inside_v":
        lines = head + vl[:100] + ["# more"] + vl[100:] + fl
    elif layout == "v_after_faces":
        lines = head + vl[:-10] + fl + vl[-10:]
    elif layout == "tabs_in_v":
        lines = head + vl[:50] + [ln.replace(" ", "\t") for ln in vl[50:60]] + vl[60:] + fl
    elif layout == "vertices_only":
        lines = head + vl
    elif layout == "usemtl_between_faces":
        lines = head + vl + fl[:100] + ["usemtl B"] + fl[100:]
    elif layout == "vt_inside_v":
        lines = head + vl[:100] + ["vt 0 0"] + vl[100:] + fl
    elif layout == "indented_outside":
        lines = head + vl + fl + ["  # note"]
    else:
        lines = vl + fl
    text = "\n".join(lines) + ("" if layout == "no_final_newline" else "\n")
    p = _write(tmp_path / "r.obj", text)
    data = p.read_bytes()
    buf = np.frombuffer(data, np.uint8)
    found = obj._runs_of_lines(data, buf)
    got = None if found is None else obj._read_runs(buf, *found, None)
    assert isinstance(got, tuple) == runs
    if layout == "usemtl_between_faces":             # the vertices read as a run all the same
        assert got is not None and got.tobytes() == _per_line(p).vertices.tobytes()
    m, ref = read_obj(p), _per_line(p)
    assert m.vertices.tobytes() == ref.vertices.tobytes()
    assert m.loop_total.tolist() == ref.loop_total.tolist()
    assert m.corner_verts.tolist() == ref.corner_verts.tolist()
    if layout not in ("vertices_only", "indented_outside"):    # (indented: the per-line reader)
        assert m.face_digest is not None
        X, same = read_obj_pose(p, m)
        assert same is True and X.tobytes() == ref.vertices.tobytes()


def test_runs_with_lines_the_per_line_reader_skips(tmp_path):
    """'v1 2 3' and 'f' alone are not vertex or face lines: inside a run they send the file to
    the general readers, which skip them."""
    for extra in ("v1 2 3", "f", "v", "vx 1 2 3", "v 1 2 3 4"):
        text = "v 0 0 0\nv 1 0 0\n" + extra + "\nv 0 1 0\nf 1 2 3\n"
        p = _write(tmp_path / "s.obj", text)
        try:
            ref = _per_line(p)
        except FileFormatError as exc:
            with pytest.raises(FileFormatError, match=str(exc).split(": ", 1)[-1][:20]):
                read_obj(p)
            continue
        m = read_obj(p)
        assert m.vertices.tobytes() == ref.vertices.tobytes()
        assert m.corner_verts.tolist() == ref.corner_verts.tolist()
