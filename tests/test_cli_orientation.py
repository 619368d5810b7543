"""Issue 12 on the command line: --no-orient, --no-settle, the coverage in words, and the
clear error for markers that cannot fix an orientation."""
import json

import numpy as np

from deformation_transfer.frontends import cli
from deformation_transfer.correspondence import Correspondence
from deformation_transfer.fileio import read_obj, write_markers, write_obj
from deformation_transfer.tooling.procedural import make_creature, marker_pairs


def _inputs(tmp_path, n_markers=None, turn=False):
    a = make_creature("horse", target_triangles=1200, seed=1)
    b = make_creature("horse", target_triangles=2000, seed=2, triangulation="random")
    Vt = b.vertices
    if turn:  # 90° about Z and 2x
        Vt = 2.0 * Vt @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]).T
    write_obj(tmp_path / "src.obj", a.vertices, a.quads)
    write_obj(tmp_path / "tgt.obj", Vt, b.quads)
    M = marker_pairs(a, b)
    write_markers(tmp_path / "m.txt", M if n_markers is None else M[:n_markers])
    return a, b


def _correspond(tmp_path, *extra):
    return cli.main(["correspond", "--source", str(tmp_path / "src.obj"), "--target",
                     str(tmp_path / "tgt.obj"), "--markers", str(tmp_path / "m.txt"), "--out",
                     str(tmp_path / "c.npz"), "--w-closest", "0,1,50", "-q", *extra])


def test_two_markers_need_no_orient(tmp_path, capsys):
    _inputs(tmp_path, n_markers=2)
    assert _correspond(tmp_path) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1
    assert err.startswith("deformation-transfer: error: 2 marker pair(s) cannot fix")
    assert "(--no-orient)" in err
    assert not (tmp_path / "c.npz").exists()
    assert _correspond(tmp_path, "--no-orient") == 0
    assert Correspondence.load(tmp_path / "c.npz").orient is False


def test_json_and_summary_speak_plainly(tmp_path, capsys):
    _inputs(tmp_path, turn=True)
    assert _correspond(tmp_path, "--json", "--no-settle") == 0
    info = json.loads(capsys.readouterr().out)
    assert info["coverage"]["settle_passes"] == 0 and info["coverage"]["oriented"] is True
    assert info["coverage"]["marker_residual_relative"] < 0.01      # same creature
    assert _correspond(tmp_path) == 0
    line = capsys.readouterr().out
    assert "target covered" in line and "gaps: mean" in line and "of the size" in line
    c = Correspondence.load(tmp_path / "c.npz")
    assert c.orient and c.settings["settle"] is True


def test_transfer_onto_a_turned_target(tmp_path, capsys):
    """The target OBJ faces another way and is twice as big: the transferred pose is the
    pose transferred onto the unturned target, turned and scaled."""
    a, b = _inputs(tmp_path, turn=True)
    assert _correspond(tmp_path) == 0
    pose = a.vertices.copy()
    pose[:, 2] += 0.3 * (pose[:, 0] - pose[:, 0].min())        # a shear along +x
    write_obj(tmp_path / "p.obj", pose, a.quads)
    assert cli.main(["transfer", "--source", str(tmp_path / "src.obj"), "--target",
                     str(tmp_path / "tgt.obj"), "--correspondence", str(tmp_path / "c.npz"),
                     "--out", str(tmp_path / "out"), "-q", str(tmp_path / "p.obj")]) == 0
    got = read_obj(tmp_path / "out" / "p.obj").vertices
    # independently: the same on the unturned target (own fit), then turned
    write_obj(tmp_path / "tgt0.obj", b.vertices, b.quads)
    assert cli.main(["correspond", "--source", str(tmp_path / "src.obj"), "--target",
                     str(tmp_path / "tgt0.obj"), "--markers", str(tmp_path / "m.txt"), "--out",
                     str(tmp_path / "c0.npz"), "--w-closest", "0,1,50", "-q"]) == 0
    assert cli.main(["transfer", "--source", str(tmp_path / "src.obj"), "--target",
                     str(tmp_path / "tgt0.obj"), "--correspondence", str(tmp_path / "c0.npz"),
                     "--out", str(tmp_path / "out0"), "-q", str(tmp_path / "p.obj")]) == 0
    ref = read_obj(tmp_path / "out0" / "p.obj").vertices
    Q = 2.0 * np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    diag = np.linalg.norm(got.max(0) - got.min(0))
    # two fits through printed OBJs (rounding may flip a pair or two): exact invariance is
    # tested in test_correspondence_orientation; unturned motion would be off by ~10 %
    assert np.abs(got - ref @ Q.T).max() <= 1e-3 * diag
    assert np.median(np.abs(got - ref @ Q.T)) <= 1e-6 * diag
    assert np.abs(got - read_obj(tmp_path / "tgt.obj").vertices).max() > 0.02 * diag
