"""The real ``blender`` binary for the tests that run the installed zip in it (not a test module).

$BLENDER, else ../shared/real-blender/blender (Debian's Blender 4.3.2 in a chroot; see its README).
Run in the current lane only (the binary does not depend on the bpy lane). Where no real Blender
is there the test is skipped with the reason; under CI (``CI=true``) a real Blender that is there
but does not start fails the test instead, so a broken set-up can never pass as skipped.
"""
import os
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CANDIDATES = [os.environ.get("BLENDER", ""),
              os.path.join(REPO, "..", "shared", "real-blender", "blender"),
              os.path.join(REPO, "..", "..", "shared", "real-blender", "blender")]


#: set by the bpy module inside the test process (its OCIO config, MaterialX/USD paths); a real
#: Blender started from the tests must not inherit them (its OpenColorIO 2.1 aborts on bpy 5.3's
#: config version 2.5)
_BPY_ENVIRONMENT = ("OCIO", "MATERIALX_SEARCH_PATH", "PXR_MTLX_STDLIB_SEARCH_PATHS", "KMP_DUPLICATE_LIB_OK")


def clean_env(**extra):
    """os.environ without what the in-process bpy module set, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in _BPY_ENVIRONMENT}
    env.update(extra)
    return env


def _not_running(message):
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI: {message}")
    pytest.skip(message)


def find():
    """``(path, "X.Y" Python version)`` of a real Blender that runs, or skip/fail as above."""
    if os.environ.get("DT_TEST_LANE") == "4.2":
        pytest.skip("the real Blender binary does not depend on the bpy lane: run once, in the current lane")
    present = [exe for exe in CANDIDATES if exe and os.path.isfile(exe) and os.access(exe, os.X_OK)]
    if not present:
        pytest.skip("no real Blender (set BLENDER=/path/to/blender, or ../shared/real-blender/setup.sh)")
    exe = os.path.abspath(present[0])
    try:
        r = subprocess.run([exe, "-b", "--factory-startup", "--python-expr",
                            "import sys; print('DT_PYVER=%d.%d' % sys.version_info[:2])"],
                           capture_output=True, text=True, timeout=180, env=clean_env())
    except (OSError, subprocess.TimeoutExpired) as exc:
        _not_running(f"real Blender {exe} does not run: {exc}")
    ver = [line.split("=", 1)[1] for line in r.stdout.splitlines() if line.startswith("DT_PYVER=")]
    if r.returncode != 0 or not ver:
        _not_running(f"real Blender {exe} does not run (exit {r.returncode}; its set-up: "
                     f"../shared/real-blender/setup.sh): {(r.stderr or r.stdout)[-300:]}")
    return exe, ver[0]
