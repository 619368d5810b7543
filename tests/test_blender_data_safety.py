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


def test_frame_reader_scene_is_temporary_and_simulations_read_in_place(registered):
    """The temporary reader scene is gone after a read, after an error and after an early close;
    objects with a simulation or a driver reading a scene are read in the user's scene."""
    from deformation_transfer.blender import geometry, reading
    from deformation_transfer.blender.errors import BlenderInputError
    C.S.reset()
    scene = bpy.context.scene
    V, faces = C.S.tube()
    obj = C.S.mesh_object("Src", V, faces)
    C.S.bend_rig(obj, frames=(1, 5))
    assert reading.can_isolate(obj)
    want = [C.S.evaluated_world(obj, f) for f in (1, 5)]
    scene.frame_set(3)
    got = geometry.read_frames(scene, obj, [1, 5])
    for a, b in zip(got, want):
        assert abs(a - b).max() < 1e-6
    assert [s.name for s in bpy.data.scenes] == [scene.name] and scene.frame_current == 3
    gen = geometry.iter_frames(scene, bpy.context.view_layer, obj, [1, 2, 3])
    next(gen)
    assert reading.READER_SCENE in bpy.data.scenes
    gen.close()
    assert [s.name for s in bpy.data.scenes] == [scene.name]
    sub = obj.modifiers.new("Sub", 'SUBSURF')
    try:
        geometry.read_frames(scene, obj, [1, 2])
        raise AssertionError("no error")
    except BlenderInputError as exc:
        assert "vertex count" in str(exc)
    assert [s.name for s in bpy.data.scenes] == [scene.name]
    obj.modifiers.remove(sub)
    obj.modifiers.new("Cloth", 'CLOTH')
    assert not reading.can_isolate(obj)
    obj.modifiers.remove(obj.modifiers["Cloth"])
    fc = obj.driver_add("location", 0)
    var = fc.driver.variables.new()
    var.targets[0].id_type = 'SCENE'
    var.targets[0].id = scene
    var.targets[0].data_path = "frame_current"
    assert not reading.can_isolate(obj)
    C.S.reset()


REAL = os.environ.get("BLENDER") or os.path.join(REPO, "..", "shared", "real-blender", "blender")


def test_cases_in_the_real_blender(tmp_path, default_zip):
    """The same cases in a real ``blender`` executable ($BLENDER or ../shared/real-blender/blender,
    Debian's Blender 4.3.2 with Python 3.13); skipped when there is none."""
    if os.environ.get("DT_TEST_LANE") == "4.2":
        pytest.skip("the real Blender binary does not depend on the bpy lane: run once, in the current lane")
    if not (os.path.isfile(REAL) and os.access(REAL, os.X_OK)):
        pytest.skip(f"no real Blender: {REAL} not found (set BLENDER=/path/to/blender)")
    user = tmp_path / "user"
    user.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    env.pop("DT_SMOKE_HIDE_ENV_PACKAGES", None)
    try:
        res = subprocess.run([REAL, "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                              os.path.join(REPO, "tests", "blender_cases.py"), "--", default_zip],
                             capture_output=True, text=True, env=env, timeout=900, cwd=REPO)  # (the
        # chroot of ../shared/real-blender shows the current folder's checkout, /tmp and a few more)
    except OSError as exc:
        pytest.skip(f"real Blender {REAL} does not run: {exc}")
    if "BLENDER CASES" not in res.stdout and "Blender" not in res.stdout + res.stderr:
        pytest.skip(f"real Blender {REAL} does not start (exit {res.returncode})")
    out = res.stdout + res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith(("CASE ", "BLENDER CASES"))]
    print("\n".join(lines))
    assert f"BLENDER CASES {len(C.CASES)}/{len(C.CASES)}" in res.stdout, "\n".join(lines) + out[-4000:]
    assert res.returncode == 0, out[-4000:]
