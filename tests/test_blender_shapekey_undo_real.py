"""Undo of Transfer All in a real ``blender -b`` (the bpy module has no undo): three setups, the
third invalid; the two valid targets get their keys, the third is untouched, and one Undo
restores all three targets exactly.  Loads the add-on from this checkout (no zip needed).

Uses $BLENDER or the project's real Blender (../shared/real-blender/blender, see its README);
skipped with the reason when none runs.
"""
import json
import os
import subprocess

import pytest

import _real_blender

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _blender():
    return _real_blender.find()[0]


def test_transfer_all_is_one_undo_step_restoring_every_target(tmp_path):
    exe = _blender()
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    os.symlink(REPO, pkg / "deformation_transfer")
    env = _real_blender.clean_env(BLENDER_USER_RESOURCES=str(tmp_path / "user"), BLENDER_CHROOT_BINDS=REPO)
    r = subprocess.run([exe, "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                        os.path.join(REPO, "tests", "real_blender_shapekey_undo.py"), "--",
                        str(pkg), os.path.join(REPO, "tests")],
                       capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
    lines = [line for line in r.stdout.splitlines() if line.startswith("DT_RESULT=")]
    assert r.returncode == 0 and lines, (r.stdout + r.stderr)[-3000:]
    res = json.loads(lines[0].split("=", 1)[1])
    assert res["op"] == ["FINISHED"]
    before, after, undone = res["before"], res["after"], res["undone"]
    assert [k[0] for k in after["Tgt0"]] == ["Basis", "Mine", "Smile", "Wide"]
    assert [k[0] for k in after["Tgt1"]] == ["Basis", "Smile", "Wide"]
    assert after["Tgt2"] == before["Tgt2"] == []                # the invalid setup: untouched
    assert "Setup 'Setup 2' not done" in r.stdout + r.stderr     # reported by name
    assert undone == before                                     # one undo restores all three
    assert res["setups"] == ["Setup 0", "Setup 1", "Setup 2"] and res["active_target"] == "Tgt0"
