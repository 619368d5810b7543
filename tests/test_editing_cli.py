"""`deformation-transfer edit` and `transfer --edit`: outputs equal the library's, bad input exits 2."""
import json
import os

import numpy as np
import pytest

from deformation_transfer.frontends import cli
from deformation_transfer.editing import EditPropagator, transfer_with_edit
from deformation_transfer.fileio import read_obj, write_obj
from deformation_transfer.tooling.procedural import bump, make_creature
from deformation_transfer.tooling.procedural.animation import skin, walk_cycle
from deformation_transfer.solver import TransferSolver


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("editcli")
    c = make_creature("horse", 1500)
    X = skin(c, walk_cycle(c, 5))
    write_obj(d / "ref.obj", c.vertices, c.quads)
    poses = []
    for i, x in enumerate(X):
        p = d / f"pose_{i}.obj"
        write_obj(p, x, c.quads)
        poses.append(str(p))
    Xe = bump(X[2], c.triangles, c.landmarks["back"], 0.03 * c.diagonal, 0.08 * c.diagonal)
    write_obj(d / "edited_2.obj", Xe, c.quads)
    Xe4 = bump(X[4], c.triangles, c.landmarks["back"], 0.05 * c.diagonal, 0.08 * c.diagonal)
    write_obj(d / "edited_4.obj", Xe4)  # vertices only: accepted
    write_obj(d / "short.obj", Xe[:-1])
    write_obj(d / "same_2.obj", X[2], c.quads)
    cam = make_creature("camel", 1500)
    write_obj(d / "camel.obj", cam.vertices, cam.quads)
    return d, c, X, Xe, Xe4, poses


def _snapshot(root):
    return sorted(os.path.relpath(os.path.join(r, f), root) for r, ds, fs in os.walk(root) for f in fs + ds)


def _error(root, argv, capsys, match):
    capsys.readouterr()
    before = _snapshot(root)
    code = cli.main([str(a) for a in argv] + ["-q"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("deformation-transfer: error: ") and err.count("\n") == 1, err
    assert match in err, err
    assert _snapshot(root) == before


def test_edit_command_matches_library(files, tmp_path, capsys):
    d, c, X, Xe, Xe4, poses = files
    out = tmp_path / "out"
    code = cli.main(["edit", "--reference", str(d / "ref.obj"), "--edit", f"{poses[2]}={d / 'edited_2.obj'}",
                     "--out", str(out), "--json", *poses])
    assert code == 0
    info = json.loads(capsys.readouterr().out)
    assert info["formulation"] == "frames" and info["poses"] == 5
    assert {"gradients", "build", "factor", "solve_per_frame"} <= set(info["timings"])
    F = read_obj(d / "ref.obj").triangles  # the OBJ's own (fan) triangulation of the quads
    want = EditPropagator(c.vertices, F, X, {2: Xe}).propagate()
    for i, p in enumerate(poses):
        m = read_obj(out / os.path.basename(p))
        assert np.array_equal(m.vertices, want[i])
        assert m.n_polygons == len(c.quads)
    # two keyframes, reference mode
    out2 = tmp_path / "out2"
    assert cli.main(["edit", "--reference", str(d / "ref.obj"), "--edit", f"{poses[2]}={d / 'edited_2.obj'}",
                     "--edit", f"{poses[4]}={d / 'edited_4.obj'}", "--mode", "reference", "--out", str(out2),
                     "-q", *poses]) == 0
    want = EditPropagator(c.vertices, F, X, {2: Xe, 4: Xe4}, mode="reference").propagate()
    assert np.array_equal(read_obj(out2 / "pose_3.obj").vertices, want[3])


def test_edit_command_bad_input(files, tmp_path, capsys):
    d, c, X, Xe, Xe4, poses = files
    base = ["edit", "--reference", d / "ref.obj", "--out", tmp_path / "o"]
    _error(tmp_path, base + ["--edit", f"{poses[2]}={d / 'short.obj'}", *poses], capsys, "vertices")
    _error(tmp_path, base + ["--edit", f"{d / 'nowhere.obj'}={d / 'edited_2.obj'}", *poses], capsys,
           "not in the list")
    _error(tmp_path, base + ["--edit", f"{poses[2]}", *poses], capsys, "POSE.obj=EDITED.obj")
    _error(tmp_path, base + ["--edit", f"{poses[2]}={d / 'edited_2.obj'}",
                             "--edit", f"{poses[2]}={d / 'edited_2.obj'}", *poses], capsys, "edited twice")
    assert not (tmp_path / "o").exists()


def test_transfer_with_edit_option(files, tmp_path, capsys):
    d, c, X, Xe, Xe4, poses = files
    cam = read_obj(d / "camel.obj")
    F = read_obj(d / "ref.obj").triangles
    common = ["transfer", "--source", str(d / "ref.obj"), "--target", str(d / "camel.obj"),
              "--correspondence", "identity", "-q"]
    assert cli.main(common + ["--out", str(tmp_path / "plain"), *poses]) == 0
    assert cli.main(common + ["--out", str(tmp_path / "same"), "--edit", f"{poses[2]}={d / 'same_2.obj'}",
                              *poses]) == 0
    assert cli.main(common + ["--out", str(tmp_path / "edited"), "--edit", f"{poses[2]}={d / 'edited_2.obj'}",
                              *poses]) == 0
    want = transfer_with_edit(c.vertices, F, cam.vertices, cam.triangles, None, X, 2, Xe)
    plain = TransferSolver(cam.vertices, cam.triangles, None, source_vertices=c.vertices,
                           source_triangles=F).transfer(X)
    for i, p in enumerate(poses):
        name = os.path.basename(p)
        assert np.array_equal(read_obj(tmp_path / "edited" / name).vertices, want[i])
        assert np.array_equal(read_obj(tmp_path / "same" / name).vertices, plain[i])
        assert np.array_equal(read_obj(tmp_path / "plain" / name).vertices, plain[i])
    assert not np.array_equal(want, plain)
    _error(tmp_path, common + ["--out", str(tmp_path / "bad"), "--edit", f"{poses[2]}={d / 'short.obj'}", *poses],
           capsys, "vertices")
    _error(tmp_path, common + ["--out", str(tmp_path / "bad"), "--edit", f"{d / 'x.obj'}={d / 'edited_2.obj'}",
                               *poses], capsys, "not in the list")
