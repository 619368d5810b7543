"""One error family (issue 11): every error the project raises on bad input derives from
``solver.errors.DeformationTransferError``; each kind is defined once; the front ends catch the
root (never class names); ``Cancelled`` stays apart (a job stopped on request, not bad input)."""
from __future__ import annotations

import ast
import importlib
import inspect
import os
import sys
import types

import pytest

from deformation_transfer.solver.errors import Cancelled, DeformationTransferError

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_architecture import MODULES, PACKAGE  # noqa: E402  (the package's module list)

# The kinds the issue names, with their homes (the independent truth of this test).
KINDS = {
    "MeshError": "solver.errors", "CorrespondenceError": "solver.errors",
    "MarkerError": "solver.errors", "CorrespondenceFileError": "solver.errors",
    "StaleCorrespondenceError": "solver.errors", "ShapeKeyError": "solver.blendshapes",
    "EditError": "editing.propagate", "FileFormatError": "fileio._common",
    "MissingFileError": "fileio._common", "ProceduralError": "tooling.procedural.errors",
    "RenderError": "tooling.render.raster", "PNGError": "tooling.render.png",
    "BlenderInputError": "blender.errors", "UsageError": "frontends.common",
}


def _exception_classes():
    """Every exception class defined in the package: {(module, name): class}."""
    out = {}
    for module in MODULES:
        mod = importlib.import_module(f"{PACKAGE}.{module}" if module else PACKAGE)
        for name, obj in vars(mod).items():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == mod.__name__:
                out[(module, name)] = obj
    return out


CLASSES = _exception_classes()


def test_every_error_derives_from_the_root():
    assert DeformationTransferError.__mro__[1] is ValueError
    strays = sorted(f"{m}.{n}" for (m, n), cls in CLASSES.items()
                    if not issubclass(cls, DeformationTransferError) and cls is not Cancelled)
    assert strays == []
    assert not issubclass(Cancelled, DeformationTransferError) and not issubclass(Cancelled, ValueError)


def test_each_kind_is_defined_once_in_its_home():
    found = {}
    for (module, name) in CLASSES:
        found.setdefault(name, []).append(module)
    assert {n: ms for n, ms in found.items() if len(ms) > 1} == {}
    assert {n: found.get(n, [None])[0] for n in KINDS} == KINDS
    assert found["DeformationTransferError"] == ["solver.errors"]
    assert found["Cancelled"] == ["solver.errors"]
    # the packages re-export, they do not redefine
    from deformation_transfer import correspondence, fileio, solver
    from deformation_transfer.blender import errors as blender_errors
    assert correspondence.CorrespondenceError is solver.CorrespondenceError
    assert correspondence.MarkerError.__mro__[1] is solver.CorrespondenceError
    assert blender_errors.Cancelled is Cancelled
    assert issubclass(fileio.MissingFileError, FileNotFoundError)


def _trees():
    for module, path in MODULES.items():
        with open(path, encoding="utf-8") as fh:
            yield os.path.relpath(path), ast.parse(fh.read(), path)


def test_no_bare_value_error_is_raised_on_input():
    # a message-carrying ValueError would escape the family (and the front ends' handlers)
    bad = []
    for where, tree in _trees():
        for node in ast.walk(tree):
            if (isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call)
                    and isinstance(node.exc.func, ast.Name) and node.exc.func.id == "ValueError"):
                bad.append(f"{where}:{node.lineno}")
    assert bad == []


def test_no_error_is_matched_by_class_name():
    bad = []
    for where, tree in _trees():
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare):
                for side in [node.left, *node.comparators]:
                    if isinstance(side, ast.Attribute) and side.attr == "__name__":
                        bad.append(f"{where}:{node.lineno}")
    assert bad == []


# --------------------------------------------------------------- the command line catches the root
def _plugin(exc):
    mod = types.ModuleType("dt_test_error_plugin")
    mod.add_arguments = lambda parser: None

    def run(args):
        raise exc
    mod.run = run
    return mod


@pytest.mark.parametrize("exc", [DeformationTransferError("bad  input\nsecond line"),
                                 CLASSES[("fileio._common", "FileFormatError")]("bad file"),
                                 CLASSES[("frontends.common", "UsageError")]("bad usage"),
                                 CLASSES[("solver.errors", "MarkerError")]("bad markers")])
def test_cli_reports_every_family_error_in_one_line(exc, monkeypatch, capsys):
    from deformation_transfer.frontends import cli
    monkeypatch.setitem(sys.modules, "dt_test_error_plugin", _plugin(exc))
    code = cli.main(["boom"], subcommands={"boom": ("dt_test_error_plugin", "raises")})
    err = capsys.readouterr().err
    assert code == cli.EXIT_BAD_INPUT
    assert err.count("\n") == 1 and err.startswith(f"{cli.PROG}: error: ")
    assert " ".join(str(exc).split()) in err


def test_cli_cancelled_and_bugs(monkeypatch, capsys):
    from deformation_transfer.frontends import cli
    registry = {"boom": ("dt_test_error_plugin", "raises")}
    monkeypatch.setitem(sys.modules, "dt_test_error_plugin", _plugin(Cancelled()))
    assert cli.main(["boom"], subcommands=registry) == cli.EXIT_INTERRUPTED
    assert "cancelled" in capsys.readouterr().err
    # a plain ValueError is a bug, not an input error: it is not turned into an error line
    monkeypatch.setitem(sys.modules, "dt_test_error_plugin", _plugin(ValueError("a bug")))
    with pytest.raises(ValueError, match="a bug"):
        cli.main(["boom"], subcommands=registry)
