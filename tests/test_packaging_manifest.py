"""The committed manifest, the pinned requirements and the pytest/package layout."""

import os
import re
import subprocess
import sys
import tomllib

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(REPO, "blender_manifest.toml")


def _manifest():
    with open(MANIFEST, "rb") as fh:
        return tomllib.load(fh)


def test_manifest_required_fields():
    m = _manifest()
    assert m["schema_version"] == "1.0.0"
    assert m["id"] == "deformation_transfer"
    assert re.fullmatch(r"\d+\.\d+\.\d+", m["version"])
    assert m["name"] == "Deformation Transfer"
    assert m["type"] == "add-on"
    assert m["blender_version_min"] == "4.2.0"
    assert m["maintainer"].strip()
    tagline = m["tagline"]
    assert 0 < len(tagline) <= 64 and tagline[-1] not in ".!?,;:"
    assert m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(m["tags"]) == {"Animation", "Mesh"}
    files = m["permissions"]["files"]
    assert 0 < len(files) <= 64 and files[-1] not in ".!?,;:"


def test_committed_manifest_has_no_wheels_or_platforms():
    m = _manifest()
    assert "wheels" not in m and "platforms" not in m


def test_build_excludes_development_files():
    patterns = set(_manifest()["build"]["paths_exclude_pattern"])
    for p in ("/tests/", "/bench/", "/scripts/", "/docs/", "/.ci/", "/dev",
              "/requirements-dev.txt", "/pytest.ini", "/.venv/", "/wheels/", "/build/",
              "/dist/", "__pycache__/", "*.blend1", ".git*"):
        assert p in patterns, p


def test_blender_validator_accepts_source_tree():
    sys.path.insert(0, os.path.join(REPO, "scripts"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    res = subprocess.run([sys.executable, build_extension.find_blender_ext(), "validate", REPO],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout


def _pins(name):
    pins = {}
    with open(os.path.join(REPO, name)) as fh:
        for line in fh:
            line = line.split("#", 1)[0].strip()
            if line:
                pkg, sep, ver = line.partition("==")
                assert sep and re.fullmatch(r"[\w.]+", ver), f"not pinned exactly: {line}"
                pins[pkg.lower()] = ver
    return pins


@pytest.mark.parametrize("name, python, bpy_line, numpy_major", [
    ("requirements-dev.txt", "3.13", "5.3.", "2."),       # current: Blender 5.1+ (Python 3.13)
    ("requirements-dev-4.2.txt", "3.11", "4.2.", "1."),   # oldest: Blender 4.2 LTS (Python 3.11)
])
def test_requirements_pinned_exactly(name, python, bpy_line, numpy_major, build_extension):
    pins = _pins(name)
    assert pins["bpy"].startswith(bpy_line)
    assert pins["numpy"].startswith(numpy_major)
    assert {"scipy", "pytest", "cholespy", "threadpoolctl"} <= set(pins)
    # the zip bundles, per Python, the scipy the tests run against
    assert build_extension.SCIPY_VERSIONS[python] == pins["scipy"]
    assert build_extension.CHOLESPY_VERSION == pins["cholespy"]
    assert build_extension.THREADPOOLCTL_VERSION == pins["threadpoolctl"]


def test_this_lane_runs_the_pinned_versions():
    """The running interpreter is the lane's (./dev sets DT_TEST_LANE) with its pinned packages."""
    import numpy
    import scipy
    lane = os.environ.get("DT_TEST_LANE")
    if not lane:
        pytest.skip("not run through ./dev (DT_TEST_LANE unset)")
    name, python = {"current": ("requirements-dev.txt", (3, 13)),
                    "4.2": ("requirements-dev-4.2.txt", (3, 11))}[lane]
    pins = _pins(name)
    import bpy
    assert sys.version_info[:2] == python
    assert bpy.app.version_string.split()[0] == pins["bpy"]
    assert numpy.__version__ == pins["numpy"] and scipy.__version__ == pins["scipy"]


def test_package_under_test_is_this_checkout():
    import deformation_transfer
    assert os.path.realpath(deformation_transfer.__file__) == \
        os.path.realpath(os.path.join(REPO, "__init__.py"))
    # the test module is not imported as a sub-module of the root package
    assert not __name__.startswith("deformation_transfer")
    assert os.path.basename(REPO) not in sys.modules or \
        getattr(sys.modules[os.path.basename(REPO)], "__file__", None) != \
        deformation_transfer.__file__
    assert not os.path.exists(os.path.join(REPO, "tests", "__init__.py"))
    assert not os.path.exists(os.path.join(REPO, "conftest.py"))


@pytest.mark.skipif(sys.platform == "win32", reason="bash script")
def test_dev_script_is_executable_bash():
    path = os.path.join(REPO, "dev")
    assert os.access(path, os.X_OK)
    res = subprocess.run(["bash", "-n", path], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    res = subprocess.run(["bash", "-n", os.path.join(REPO, ".ci", "run")],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_core_uses_no_private_numpy_and_warns_nothing():
    """A fresh import of the core and a small transfer and edit, with every warning an error
    (numpy 2 deprecates numpy.core and private helpers such as _set_madvise_hugepage)."""
    code = (
        "import warnings; warnings.simplefilter('error')\n"
        "import numpy as np\n"
        "from deformation_transfer.solver import TransferSolver\n"
        "from deformation_transfer.editing import propagate_edits\n"
        "V = np.array([[0,0,0],[1,0,0],[0,1,0],[0,0,1]], float)\n"
        "F = np.array([[0,1,2],[0,1,3],[0,2,3],[1,2,3]])\n"
        "X = np.stack([V * (1 + 0.1 * i) for i in range(20)])\n"
        "Y = TransferSolver(V, F, None, source_vertices=V, source_triangles=F).transfer(X)\n"
        "assert np.isfinite(Y).all()\n"
        "E = propagate_edits(V, F, X, {3: X[3] + [0, 0, 0.1]})\n"
        "assert np.isfinite(E).all()\n")
    res = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stderr == "", res.stderr
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if not d.startswith(".") and d not in ("build", "dist", "wheels")]
        for f in files:
            if f.endswith(".py") and f != "test_packaging_manifest.py":
                text = open(os.path.join(root, f), encoding="utf-8").read()
                for private in ("numpy.core", "numpy._core", "_set_madvise_hugepage"):
                    assert private not in text, (f, private)
