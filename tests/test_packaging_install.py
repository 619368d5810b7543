"""The built zip installs with Blender's own extension installer (bpy module, temporary user
folder) and its add-on enables, registers and disables: tests/blender_smoke.py run in a child
process (the same script .ci/run runs in a real Blender), including its operator checks."""

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "scripts"))
try:
    import build_extension as be
finally:
    sys.path.pop(0)

if not os.path.isfile(os.path.join(REPO, "blender", "addon.py")):
    pytest.skip("blender/addon.py (the add-on module called by __init__.register) does not "
                "exist yet", allow_module_level=True)
pytest.importorskip("bpy")


def test_zip_installs_enables_and_disables_in_bpy(tmp_path, default_zip):
    """The default zip in this lane's bpy, with the environment's own scipy, cholespy and
    threadpoolctl hidden (as in a Blender that has none): the add-on must run on the bundled ones."""
    zip_path = default_zip
    user = tmp_path / "user"
    user.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user), DT_SMOKE_HIDE_ENV_PACKAGES="1")
    res = subprocess.run([sys.executable, "-P", os.path.join(REPO, "tests", "blender_smoke.py"),
                          "--", zip_path], capture_output=True, text=True, env=env,
                         timeout=600, cwd=str(tmp_path))
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-4000:]
    assert "BLENDER SMOKE OK" in res.stdout, out[-4000:]
    assert "bundled scipy, cholespy, threadpoolctl imported from" in res.stdout, out[-4000:]
    assert "Propagate OK" in res.stdout, out[-4000:]
    assert "A NumPy version" not in out, out[-4000:]
    installed = user / "extensions" / "user_default" / "deformation_transfer"
    assert (installed / "blender_manifest.toml").is_file()
    assert not (installed / "tests").exists() and not (installed / "dev").exists()


def test_blender_refuses_a_zip_without_wheels_for_its_python(tmp_path, build_extension, wheel_cache):
    """The wheel set decides which Blenders run the zip: a zip holding only the *other* Python's
    wheels gets Blender's own refusal at install ("This Python version (X) isn't compatible") and
    the add-on is not enabled, never half-working (this is what a Blender with a Python the
    default build does not cover, e.g. 3.14, gets)."""
    this = "%d.%d" % sys.version_info[:2]
    other = {"3.11": "3.13", "3.13": "3.11"}[this]
    zip_path = build_extension.build(["linux-x64"], [other], str(tmp_path / "dist"), validate=False,
                                     wheels_dir=wheel_cache,
                                     stage_root=str(tmp_path / "stage"))
    user = tmp_path / "user"
    user.mkdir()
    code = (
        "import bpy, os, sys\n"
        "repo = {r.module: r for r in bpy.context.preferences.extensions.repos}['user_default']\n"
        "try:\n"
        "    res = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo='user_default',"
        " enable_on_install=True)\n"
        "except RuntimeError as exc:\n"
        "    res = 'error: ' + str(exc).splitlines()[-1]\n"
        "mod = 'bl_ext.user_default.deformation_transfer'\n"
        "print('ENABLED', mod in bpy.context.preferences.addons or mod in sys.modules)\n")
    res = subprocess.run([sys.executable, "-P", "-c", code, zip_path], capture_output=True, text=True,
                         env=dict(os.environ, BLENDER_USER_RESOURCES=str(user)), timeout=300)
    out = res.stdout + res.stderr
    assert "ENABLED False" in res.stdout, out[-3000:]
    assert f"This Python version ({this}) isn't compatible with ({other})" in out, out[-3000:]
