"""Issue 10, Blender side: the cases of tests/blender_cases.py, each in-process through the operators
(source tree registered), and all of them together against the installed zip in a child process."""
import os
import subprocess
import sys

import pytest

bpy = pytest.importorskip("bpy")
sys.path.insert(0, os.path.dirname(__file__))
import blender_cases as C  # noqa: E402

import deformation_transfer  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def registered():
    deformation_transfer.register()
    yield
    C.S.reset()
    deformation_transfer.unregister()


@pytest.mark.parametrize("name,case", C.CASES, ids=[n for n, _ in C.CASES])
def test_case_in_process(registered, tmp_path, name, case):
    try:
        case(C.Env("deformation_transfer", tmp_path))
    finally:
        C.S.reset()


def test_cases_on_the_installed_zip(tmp_path, default_zip):
    """Every case against the zip installed by Blender's own installer (temporary user folder)."""
    user = tmp_path / "user"
    user.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    env.pop("DT_SMOKE_HIDE_ENV_PACKAGES", None)
    res = subprocess.run([sys.executable, "-P", os.path.join(REPO, "tests", "blender_cases.py"), "--",
                          default_zip], capture_output=True, text=True, env=env, timeout=900, cwd=str(tmp_path))
    out = res.stdout + res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith(("CASE ", "BLENDER CASES", "[blender_cases]"))]
    print("\n".join(lines))
    assert f"BLENDER CASES {len(C.CASES)}/{len(C.CASES)}" in res.stdout, "\n".join(lines) + out[-4000:]
    assert res.returncode == 0, out[-4000:]
