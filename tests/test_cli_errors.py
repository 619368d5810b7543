"""`deformation-transfer`: every bad input exits 2 with one error line and writes nothing."""
import os
import shutil

import numpy as np
import pytest

from deformation_transfer.frontends import cli
from deformation_transfer.fileio import write_markers, write_obj, write_pc2


def _grid(nx, ny, z=0.0):
    """A wavy open grid (quads): (V (n,3), quads list)."""
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), z + 0.1 * np.sin(3 * x.ravel()) * y.ravel()], 1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
    return V, quads.reshape(-1, 4)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """Valid inputs in base/in plus a valid correspondence base/in/corr.npz."""
    d = tmp_path_factory.mktemp("clierr") / "in"
    d.mkdir()
    Vs, Qs = _grid(6, 5)
    Vt, Qt = _grid(8, 7)
    Vt = 1.5 * Vt + 0.2
    write_obj(d / "src.obj", Vs, Qs)
    write_obj(d / "tgt.obj", Vt, Qt)
    corners_s = [0, 4, 25, 29, 12]
    corners_t = [0, 6, 49, 55, 24]
    write_markers(d / "markers.txt", np.stack([corners_s, corners_t], 1))
    for k in range(2):
        X = Vs.copy()
        X[:, 2] += 0.2 * k * X[:, 0]
        write_obj(d / f"p{k}.obj", X, Qs)
    code = cli.main(["correspond", "--source", str(d / "src.obj"), "--target",
                     str(d / "tgt.obj"), "--markers", str(d / "markers.txt"),
                     "--out", str(d / "corr.npz"), "-q"])
    assert code == 0
    return d


def _snapshot(root):
    return sorted(os.path.relpath(os.path.join(r, f), root)
                  for r, ds, fs in os.walk(root) for f in fs + ds)


def _expect_error(root, argv, capsys, match):
    before = _snapshot(root)
    code = cli.main([str(a) for a in argv] + ["--quiet"])
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert out == ""
    assert err.startswith("deformation-transfer: error: ") and err.count("\n") == 1, err
    assert match in err, err
    assert _snapshot(root) == before, "a failed run must write nothing"
    return err


def _case(base, tmp_path):
    """Fresh copy of the inputs under tmp_path/in; outputs go to tmp_path/out*."""
    shutil.copytree(base, tmp_path / "in")
    return tmp_path, tmp_path / "in"


def _transfer(d, *poses, corr=None, out=None, extra=()):
    return (["transfer", "--source", d / "src.obj", "--target", d / "tgt.obj",
             "--correspondence", corr or (d / "corr.npz"), "--out", out or (d.parent / "out"),
             *extra] + list(poses or [d / "p0.obj", d / "p1.obj"]))


def test_valid_inputs_work(base, tmp_path, capsys):
    root, d = _case(base, tmp_path)
    assert cli.main([str(a) for a in _transfer(d)] + ["-q"]) == 0
    assert sorted(os.listdir(root / "out")) == ["p0.obj", "p1.obj"]
    capsys.readouterr()


def test_missing_files(base, tmp_path, capsys):
    root, d = _case(base, tmp_path)
    argv = _transfer(d)
    argv[2] = d / "nope.obj"
    _expect_error(root, argv, capsys, "does not exist")
    _expect_error(root, _transfer(d, d / "p0.obj", d / "gone.obj"), capsys, "gone.obj")
    _expect_error(root, _transfer(d, corr=d / "nocorr.npz"), capsys, "nocorr.npz")
    _expect_error(root, ["correspond", "--source", d / "src.obj", "--target", d / "tgt.obj",
                         "--markers", d / "missing.txt", "--out", root / "c.npz"], capsys,
                  "does not exist")


def test_pose_problems(base, tmp_path, capsys):
    root, d = _case(base, tmp_path)
    lines = (d / "p1.obj").read_text().splitlines()
    # vertex-count mismatch
    (d / "short.obj").write_text("\n".join(ln for ln in lines if ln.startswith("v "))
                                 .rsplit("\n", 1)[0] + "\n")
    _expect_error(root, _transfer(d, d / "p0.obj", d / "short.obj"), capsys,
                  "has 29 vertices but its reference")
    # non-finite coordinate
    bad = [ln if i != 3 else "v 0 nan 0" for i, ln in enumerate(lines)]
    (d / "nan.obj").write_text("\n".join(bad) + "\n")
    _expect_error(root, _transfer(d, d / "p0.obj", d / "nan.obj"), capsys,
                  "line 4: non-finite")
    # face index out of range
    (d / "range.obj").write_text("\n".join(lines + ["f 1 2 99"]) + "\n")
    _expect_error(root, _transfer(d, d / "range.obj"), capsys,
                  "face vertex index 99 is out of range")
    # different faces
    other = [ln for ln in lines if ln.startswith("v ")] + ["f 1 2 3"]
    (d / "faces.obj").write_text("\n".join(other) + "\n")
    _expect_error(root, _transfer(d, d / "faces.obj"), capsys, "different faces")
    # duplicate output names
    (d / "sub").mkdir()
    shutil.copy(d / "p0.obj", d / "sub" / "p0.obj")
    _expect_error(root, _transfer(d, d / "p0.obj", d / "sub" / "p0.obj"), capsys,
                  "same name")
    # output would overwrite the input poses
    _expect_error(root, _transfer(d, out=d), capsys, "would overwrite")


def test_correspondence_problems(base, tmp_path, capsys):
    root, d = _case(base, tmp_path)
    # a correspondence made for other meshes: same counts, different target shape
    Vt, Qt = _grid(8, 7)
    write_obj(d / "tgt2.obj", 3.0 * Vt[:, [1, 0, 2]], Qt)
    argv = _transfer(d)
    argv[4] = d / "tgt2.obj"
    _expect_error(root, argv, capsys, "does not fit")
    (d / "junk.npz").write_bytes(b"not a zip file at all")
    _expect_error(root, _transfer(d, corr=d / "junk.npz"), capsys, "junk.npz")
    _expect_error(root, _transfer(d, corr="identity"), capsys, "identity needs")


def test_output_and_usage_problems(base, tmp_path, capsys):
    root, d = _case(base, tmp_path)
    (root / "afile").write_text("x")
    _expect_error(root, _transfer(d, out=root / "afile"), capsys, "not a directory")
    _expect_error(root, ["transfer", "--source", d / "src.obj"], capsys, "required")
    _expect_error(root, ["transfer", "--source", d / "src.obj", "--target", d / "tgt.obj",
                         "--correspondence", "identity", d / "p0.obj"], capsys,
                  "--out OUT_DIR and/or --pc2")
    _expect_error(root, ["no-such-command"], capsys, "invalid choice")
    _expect_error(root, _transfer(d, extra=["--backend", "fast"]), capsys, "invalid choice")


def test_correspond_problems(base, tmp_path, capsys):
    root, d = _case(base, tmp_path)

    def correspond(markers, target="tgt.obj"):
        return ["correspond", "--source", d / "src.obj", "--target", d / target,
                "--markers", markers, "--out", root / "c.npz"]

    (d / "m_range.txt").write_text("0 0\n4 6\n25 999\n")
    _expect_error(root, correspond(d / "m_range.txt"), capsys,
                  "line 3: target vertex 999 is out of range")
    (d / "m_bad.txt").write_text("0 0\n4 six\n")
    _expect_error(root, correspond(d / "m_bad.txt"), capsys, "line 2:")
    (d / "m_count.txt").write_text("3\n0 0\n4 6\n")
    _expect_error(root, correspond(d / "m_count.txt"), capsys, "declares 3 pair(s)")
    text = (d / "tgt.obj").read_text().replace("v 0.20000000000000001", "v inf", 1)
    (d / "tgt_inf.obj").write_text(text)
    _expect_error(root, correspond(d / "markers.txt", "tgt_inf.obj"), capsys, "non-finite")
    _expect_error(root, correspond(d / "markers.txt") + ["--w-closest", "1,x"], capsys,
                  "--w-closest")


def test_join_pc2_problems(tmp_path, capsys):
    F = np.zeros((4, 5, 3))
    write_pc2(tmp_path / "a.pc2", F[:2], start=1.0)
    write_pc2(tmp_path / "b.pc2", F[2:], start=4.0)
    _expect_error(tmp_path, ["join-pc2", "--out", tmp_path / "all.pc2", tmp_path / "a.pc2",
                             tmp_path / "b.pc2"], capsys, "gap")
    _expect_error(tmp_path, ["join-pc2", "--out", tmp_path / "all.pc2", tmp_path / "a.pc2",
                             tmp_path / "x.pc2"], capsys, "does not exist")
