"""``--json-out FILE`` on every subcommand (issue 10 case 10): the JSON object written to its own
file, atomically, identical to what ``--json`` prints; checked before the work; and the
Blender-command hint for ``transfer`` without ``--blend``.  (The real Blender 4.3 binary:
tests/test_blender_cli_real.py.)"""
import io
import json
import os

import numpy as np
import pytest

from deformation_transfer.frontends import cli
from deformation_transfer.frontends.headless import commands as blender_cli
from deformation_transfer.fileio import write_markers, write_obj, write_pc2


def _grid(nx, ny):
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), 0.1 * np.sin(3 * x.ravel()) * y.ravel()], 1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    return V, np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)


@pytest.fixture
def inputs(tmp_path):
    V, Q = _grid(6, 5)
    write_obj(tmp_path / "src.obj", V, Q)
    write_obj(tmp_path / "tgt.obj", 2.0 * V, Q)
    write_obj(tmp_path / "p0.obj", V + [0, 0, 0.1], Q)
    write_markers(tmp_path / "m.txt", [[0, 0], [4, 4], [25, 25], [29, 29], [12, 12]])
    write_pc2(tmp_path / "a.pc2", np.zeros((2, 5, 3)), start=1.0)
    write_pc2(tmp_path / "b.pc2", np.ones((3, 5, 3)), start=3.0)
    return tmp_path


def _run(main, argv):
    out, err = io.StringIO(), io.StringIO()
    code = main([str(a) for a in argv], stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def _commands(d):
    return {
        "correspond": ["correspond", "--source", d / "src.obj", "--target", d / "tgt.obj",
                       "--markers", d / "m.txt", "--out", d / "c.npz"],
        "transfer": ["transfer", "--source", d / "src.obj", "--target", d / "tgt.obj",
                     "--correspondence", "identity", "--pc2", d / "t.pc2", d / "p0.obj"],
        "join-pc2": ["join-pc2", "--out", d / "all.pc2", d / "a.pc2", d / "b.pc2"],
    }


@pytest.mark.parametrize("main", [cli.main, blender_cli.main], ids=["cli", "blender_cli"])
@pytest.mark.parametrize("command", ["correspond", "transfer", "join-pc2"])
def test_json_out_holds_the_same_object_as_json(inputs, main, command):
    argv = _commands(inputs)[command]
    code, out, err = _run(main, argv + ["--json", "--json-out", inputs / "r.json", "-q"])
    assert code == 0, err
    stdout_obj = json.loads(out.strip().splitlines()[-1])
    file_obj = json.loads((inputs / "r.json").read_text())
    assert file_obj["command"] == command
    for key in ("command", "output", "outputs", "pc2", "pairs", "samples"):
        assert file_obj.get(key) == stdout_obj.get(key)
    assert set(file_obj) == set(stdout_obj)
    assert [f for f in os.listdir(inputs) if f.startswith(".")] == []     # no temporaries left
    # without --json, stdout keeps the one-line summary and the file still gets the object
    code, out, err = _run(main, argv + ["--json-out", inputs / "r2.json", "-q"])
    assert code == 0, err
    assert len(out.strip().splitlines()) == 1 and not out.startswith("{")
    assert json.loads((inputs / "r2.json").read_text())["command"] == command


def test_unwritable_json_out_is_refused_before_the_work(inputs, monkeypatch):
    from deformation_transfer import solver

    def forbidden(*a, **k):
        raise AssertionError("solved before checking --json-out")
    monkeypatch.setattr(solver, "TransferSolver", forbidden)
    (inputs / "afile").write_text("x")
    argv = _commands(inputs)["transfer"] + ["--json-out", inputs / "afile" / "r.json"]
    code, out, err = _run(cli.main, argv)
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.startswith("deformation-transfer: error: ") and "not a directory" in err
    assert not (inputs / "t.pc2").exists()


@pytest.mark.parametrize("argv, needs", [
    (["transfer", "--source", "Horse", "--target", "Camel", "--frame-start", "1"],
     "a correspondence file (--correspondence CORR.npz|identity)"),
    (["correspond", "--source", "Horse", "--target", "Camel"], "--markers and --out"),
    (["edit", "--source", "Camel", "--target", "E", "--edit", "3=S"], "--reference and --out"),
])
def test_blend_commands_without_blend_say_what_is_needed(argv, needs):
    code, out, err = _run(blender_cli.main, argv + ["-q"])
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert err.startswith("blender --command deformation_transfer: error: ")
    assert "needs --blend FILE" in err and needs in err, err
    assert "the following arguments are required" not in err
