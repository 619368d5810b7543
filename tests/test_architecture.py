"""Dependencies point one way (issue 11): read every module of the package with ``ast``.

Layers (docs/ARCHITECTURE.md, "Packages"):

* core: ``solver``, ``correspondence``, ``editing``, ``fileio`` -- never ``bpy`` (nor Blender's
  other modules), and only the core;
* tooling: ``tooling`` (procedural data, the renderer) -- no ``bpy``, itself and the core;
* Blender layer: ``blender``, ``operators``, ``panels`` -- the core and itself;
* front ends: ``frontends`` -- anything but the add-on entry;
* the add-on entry: the package's ``__init__.py`` (registration only).

Every ``import`` counts, wherever it stands: at module level, inside functions (the lazy imports
of the Blender layer and the front ends) and inside ``if TYPE_CHECKING`` blocks alike, because a
lazy import is still a dependency a maintainer has to know about.  Relative imports are resolved
against the importing module's package.  The plug-in subcommands the command line imports by
name (``frontends.cli.SUBCOMMANDS``) count as imports of ``frontends.cli`` too.

Checked: the layer rule above, no import of a private name (``from .m import _x``, or ``m._x`` on a
module of the project imported as ``m``) from another module (a private module ``pkg._m`` may be
imported inside ``pkg`` only), no absolute import of the package itself (imports inside the
package are relative), and no import cycle in the module graph (an edge per import; ``from .pkg
import name`` is an edge to ``pkg/__init__.py``, ``from .pkg import submodule`` to the submodule).
"""
from __future__ import annotations

import ast
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "deformation_transfer"
NOT_PACKAGE = {"tests", "bench", "scripts", "docs", "build", "dist", "wheels", "out", "demo_out"}
BLENDER_MODULES = {"bpy", "bmesh", "mathutils", "gpu", "gpu_extras", "bgl", "blf", "bpy_extras",
                   "aud", "idprop", "imbuf", "freestyle", "bl_math", "bl_ui", "bl_operators"}

CORE = ("solver", "correspondence", "editing", "fileio")
TOOLING = ("tooling",)
BLENDER_LAYER = ("blender", "operators", "panels")
FRONTENDS = ("frontends",)
ENTRY = ""  # the package's own __init__.py


def _layer(module: str) -> str:
    top = module.split(".")[0]
    if module == ENTRY:
        return "entry"
    for name, tops in (("core", CORE), ("tooling", TOOLING), ("Blender layer", BLENDER_LAYER),
                       ("front end", FRONTENDS)):
        if top in tops:
            return name
    return "unknown"


#: layer -> the layers it may import (its own included)
ALLOWED = {
    "core": {"core"},
    "tooling": {"tooling", "core"},  # the core's error root and primitives
    "Blender layer": {"Blender layer", "core"},
    "front end": {"front end", "Blender layer", "core", "tooling"},
    "entry": {"entry", "front end", "Blender layer", "core", "tooling"},
}
NO_BPY = {"core", "tooling"}


def _modules() -> dict[str, str]:
    """Dotted module name (relative to the package; '' = its __init__) -> file path."""
    out = {}
    for root, dirs, files in os.walk(REPO):
        rel = os.path.relpath(root, REPO)
        parts = [] if rel == "." else rel.split(os.sep)
        if parts and (parts[0] in NOT_PACKAGE or parts[0].startswith(".")):
            dirs[:] = []
            continue
        dirs[:] = sorted(d for d in dirs if not d.startswith((".", "__")))
        if parts and "__init__.py" not in files:
            dirs[:] = []  # not a package (e.g. a stray folder)
            continue
        for f in sorted(files):
            if not f.endswith(".py"):
                continue
            name = parts + ([] if f == "__init__.py" else [f[:-3]])
            out[".".join(name)] = os.path.join(root, f)
    return out


MODULES = _modules()


def _is_package(module: str) -> bool:
    return os.path.basename(MODULES[module]) == "__init__.py"


def _package_of(module: str) -> str:
    if _is_package(module):
        return module
    return module.rpartition(".")[0]


def _join(*parts: str) -> str:
    return ".".join(p for p in parts if p)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


class Import:
    """One dependency: ``target`` module (package-relative), the imported ``name`` or None, line."""

    def __init__(self, target, name, line, bound=None):
        self.target, self.name, self.line, self.bound = target, name, line, bound


def _imports(module: str, tree: ast.AST):
    """Yield (kind, value, line): ("project", Import) or ("external", top-level name)."""
    pkg = _package_of(module)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                top = alias.name.split(".")[0]
                if top == PACKAGE:
                    yield "absolute", alias.name, node.lineno
                else:
                    yield "external", top, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                top = (node.module or "").split(".")[0]
                if top == PACKAGE:
                    yield "absolute", node.module, node.lineno
                else:
                    yield "external", top, node.lineno
                continue
            base = pkg.split(".") if pkg else []
            up = node.level - 1
            assert up <= len(base), f"{module}: relative import beyond the package (line {node.lineno})"
            base = base[:len(base) - up]
            target = _join(".".join(base), node.module or "")
            assert target in MODULES, f"{module}: line {node.lineno} imports a missing module {target!r}"
            for alias in node.names:
                sub = _join(target, alias.name)
                if sub in MODULES:  # from .pkg import submodule
                    yield "project", Import(sub, None, node.lineno, alias.asname or alias.name), None
                else:
                    yield "project", Import(target, alias.name, node.lineno), None


def _plugin_subcommands() -> list[str]:
    """Modules ``frontends.cli`` imports by name (its SUBCOMMANDS registry), package-relative."""
    from deformation_transfer.frontends import cli
    out = []
    for module, _help in cli.SUBCOMMANDS.values():
        if module is None:
            continue
        assert module.startswith("."), f"SUBCOMMANDS entry {module!r} is not relative"
        out.append(_join("frontends", module[1:]))
    return out


def _graph():
    """module -> {imported modules}, and the problems found on the way: a list of
    ``(key, message)``; ``key`` = (importing module, what) names the problem without line numbers."""
    graph: dict[str, set[str]] = {}
    problems: list[tuple[tuple[str, str], str]] = []
    for module, path in MODULES.items():
        with open(path, encoding="utf-8") as fh:
            tree = ast.parse(fh.read(), path)
        graph[module], found = _analyse(module, tree, os.path.relpath(path, REPO))
        problems += found
    for target in _plugin_subcommands():
        assert target in MODULES, f"frontends.cli.SUBCOMMANDS names a missing module {target}"
        graph["frontends.cli"].add(target)
    return graph, problems


def _analyse(module: str, tree: ast.AST, where: str):
    """One module's imported modules and problems (see :func:`_graph`)."""
    edges, problems = set(), []
    layer = _layer(module)
    bound_modules = {}

    def problem(what, line, message):
        problems.append(((module, what), f"{where}:{line}: {message}"))

    for kind, value, line in _imports(module, tree):
        if kind == "absolute":
            problem(f"absolute {value}", line, f"absolute import of the package ({value}); "
                    "imports inside the package are relative")
        elif kind == "external":
            if value in BLENDER_MODULES and layer in NO_BPY:
                problem(f"imports {value}", line, f"the {layer} imports {value}")
        else:
            imp = value
            edges.add(imp.target)
            target_layer = _layer(imp.target)
            if target_layer not in ALLOWED[layer]:
                problem(f"imports {imp.target}", imp.line,
                        f"the {layer} ({module or 'the package root'}) imports the "
                        f"{target_layer} ({imp.target or 'the package root'})")
            if imp.name is not None and _private(imp.name):
                problem(f"private {imp.target}.{imp.name}", imp.line,
                        f"imports the private name {imp.name} from "
                        f"{imp.target or 'the package root'}")
            if _private(imp.target.rpartition(".")[2]):
                owner = imp.target.rpartition(".")[0]
                if not (module == owner or module.startswith(owner + ".")):
                    problem(f"private {imp.target}", imp.line, f"imports the private module "
                            f"{imp.target} from outside its package")
            if imp.bound is not None:
                bound_modules[imp.bound] = imp.target
    # m._x on a project module imported as m
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in bound_modules and _private(node.attr)):
            target = bound_modules[node.value.id]
            problem(f"private {target}.{node.attr}", node.lineno,
                    f"uses the private name {node.value.id}.{node.attr} of {target}")
    return edges, problems


GRAPH, PROBLEMS = _graph()


# --------------------------------------------------------------------------- known exceptions
# What this test found on the first run in code that issue 11's other parts own (part B:
# arch-core, the core; part C: arch-blender, the Blender layer) and were reworking at the same
# time, so part A (this test's author) left them alone.  Each entry is a debt, not a permission:
# ``test_the_known_exceptions_still_exist`` fails once an entry no longer matches, so the lists
# can only shrink.  Key: (importing module, what).
KNOWN_PROBLEMS = {
}
#: (importing module, imported module): imports (all inside functions) that close a cycle;
#: the cycle check leaves them out.
KNOWN_BACK_EDGES = {
}


def _cycles(graph):
    """Strongly connected components with more than one module (or a self-import), Tarjan."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        # iterative depth-first search (the graph is small, but recursion limits are not ours)
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1 or node in graph[node]:
                        out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_package_is_found_whole():
    # independent truth: the layout of docs/ARCHITECTURE.md
    tops = {m.split(".")[0] for m in MODULES}
    assert tops == {"", "solver", "correspondence", "editing", "fileio", "blender", "operators",
                    "panels", "frontends", "tooling"}
    assert "frontends.cli" in MODULES and "frontends.headless.commands" in MODULES
    assert all(_layer(m) != "unknown" for m in MODULES)
    # top-level modules other than __init__.py are gone
    assert [m for m in MODULES if "." not in m and m and not _is_package(m)] == []


def test_dependencies_point_one_way():
    found = [msg for key, msg in PROBLEMS if key not in KNOWN_PROBLEMS]
    assert found == []


def test_no_import_cycle():
    graph = {m: GRAPH[m] - {b for a, b in KNOWN_BACK_EDGES if a == m} for m in GRAPH}
    assert _cycles(graph) == []


def test_the_known_exceptions_still_exist():
    # the lists below only shrink: an entry that no longer matches must be deleted
    keys = {key for key, _ in PROBLEMS}
    assert sorted(k for k in KNOWN_PROBLEMS if k not in keys) == []
    assert sorted(e for e in KNOWN_BACK_EDGES if e[1] not in GRAPH.get(e[0], ())) == []


# ------------------------------------------------------------------ the checker catches what it should
def _check_source(module: str, source: str):
    tree = ast.parse(source)
    return list(_imports(module, tree))


def test_relative_imports_resolve_against_the_package():
    got = _check_source("frontends.headless.commands", "from ...solver import TransferSolver\n"
                        "from .. import cli\nfrom . import shapekeys\n")
    assert [(k, v.target, v.name) for k, v, _ in got] == [
        ("project", "solver", "TransferSolver"), ("project", "frontends.cli", None),
        ("project", "frontends.headless.shapekeys", None)]
    got = _check_source("solver", "from .errors import MeshError\n")  # solver/__init__.py
    assert [(v.target, v.name) for _, v, _ in got] == [("solver.errors", "MeshError")]


def test_cycles_are_found():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"a"}}) == [["a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("module", ["solver.transfer", "frontends.cli"])
def test_imports_inside_functions_count(module):
    got = _check_source(module, "def f():\n    import bpy\n    from ..fileio import read_obj\n")
    assert ("external", "bpy") in [(k, v) for k, v, _ in got if k == "external"]
    assert [v.target for k, v, _ in got if k == "project"] == ["fileio"]


def test_each_rule_is_enforced():
    src = ("import bpy\n"
           "from ..blender import geometry\n"           # core -> Blender layer
           "from ..frontends import cli\n"              # core -> front end
           "from .gradients import _cross\n"            # a private name
           "from ..fileio import _common\n"             # a private module of another package
           "import deformation_transfer.fileio\n"       # absolute import of the package
           "def f():\n"
           "    from ..tooling.procedural import grid\n"  # core -> tooling, inside a function
           "    return cli._Parser\n")                    # m._x on a project module
    _, found = _analyse("solver.transfer", ast.parse(src), "solver/transfer.py")
    assert sorted(what for (_, what), _msg in found) == sorted([
        "imports bpy", "imports blender.geometry", "imports frontends.cli",
        "private solver.gradients._cross", "private fileio._common",
        "absolute deformation_transfer.fileio", "imports tooling.procedural",
        "private frontends.cli._Parser"])
    # the same imports are fine where the layers allow them (a private module inside its package)
    _, found = _analyse("fileio.obj", ast.parse("from ._common import read_bytes\n"), "fileio/obj.py")
    assert found == []
    _, found = _analyse("frontends.headless.commands", ast.parse(
        "import bpy\nfrom ...blender import geometry\nfrom .. import cli\n"), "x.py")
    assert found == []


def test_the_command_line_starts_without_numpy():
    # the error family is all `main()` needs before a subcommand is chosen (solver/__init__.py
    # loads its numerical modules lazily); --help and usage errors stay instant
    import subprocess
    import sys
    code = ("import sys; from deformation_transfer.frontends import cli; "
            "from deformation_transfer.solver.errors import DeformationTransferError; "
            "print(sorted(m for m in ('numpy', 'scipy', 'bpy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_architecture_document_lists_every_package():
    with open(os.path.join(REPO, "docs", "ARCHITECTURE.md"), encoding="utf-8") as fh:
        text = fh.read()
    table = text[text.index("## Packages"):text.index("## Dependencies point one way")]
    rows = [line for line in table.splitlines() if line.startswith("| `")]
    listed = " ".join(row.split("|")[1] for row in rows)
    packages = sorted(m.replace(".", "/") + "/" for m in MODULES if m and _is_package(m))
    assert [p for p in packages if f"`{p}`" not in listed] == []
