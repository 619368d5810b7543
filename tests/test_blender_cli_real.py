"""The command inside a real ``blender`` executable, as farms run it: build the zip, install
it with Blender's own extension installer into a throw-away user folder, then
``blender -b --command deformation_transfer demo ...``, a farm chunk to PC2 on the demo's
.blend, and bad input (exit 2, one line on stderr).

Uses $BLENDER or ../shared/real-blender/blender (Debian's Blender 4.3.2, see its README);
skipped with the reason when neither runs.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

from deformation_transfer.fileio import read_pc2
from deformation_transfer.render import read_png

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CANDIDATE = os.environ.get("BLENDER") or os.path.join(REPO, "..", "shared", "real-blender", "blender")


def _blender():
    if not (os.path.isfile(CANDIDATE) and os.access(CANDIDATE, os.X_OK)):
        pytest.skip(f"no real Blender: {CANDIDATE} not found (set BLENDER=/path/to/blender)")
    try:
        r = subprocess.run([CANDIDATE, "-b", "--factory-startup", "--python-expr",
                            "import sys; print('DT_PYVER=%d.%d' % sys.version_info[:2])"],
                           capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"real Blender {CANDIDATE} does not run: {exc}")
    ver = [l.split("=", 1)[1] for l in r.stdout.splitlines() if l.startswith("DT_PYVER=")]
    if r.returncode != 0 or not ver:
        pytest.skip(f"real Blender {CANDIDATE} does not run (exit {r.returncode}; its set-up: "
                    "../shared/real-blender/setup.sh)")
    return os.path.abspath(CANDIDATE), ver[0]


@pytest.fixture(scope="module")
def installed(tmp_path_factory, default_zip):
    if os.environ.get("DT_TEST_LANE") == "4.2":
        pytest.skip("the real Blender binary does not depend on the bpy lane: run once, in the current lane")
    blender, pyver = _blender()
    base = tmp_path_factory.mktemp("real_blender")
    zip_path = default_zip
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(base / "user"))
    os.makedirs(env["BLENDER_USER_RESOURCES"])
    inst = subprocess.run([blender, "--command", "extension", "install-file", "-r",
                           "user_default", "--enable", zip_path],
                          capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
    assert inst.returncode == 0, (inst.stdout + inst.stderr)[-2000:]
    return blender, env, base


def _cmd(installed, *args, timeout=300):
    blender, env, _ = installed
    return subprocess.run([blender, "-b", "--command", "deformation_transfer", *args],
                          capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)


@pytest.fixture(scope="module")
def demo_out(installed):
    out = installed[2] / "demo"
    r = _cmd(installed, "demo", "--out", str(out), "--size", "small", "--frames", "8")
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    return out, r


def test_real_blender_demo(demo_out):
    out, r = demo_out
    assert f"wrote {out / 'demo.blend'}" in r.stdout and "correspondence" in r.stdout
    assert "deformation-transfer: fitting the correspondence" in r.stderr   # progress on stderr
    img = read_png(out / "demo.png").astype(float)
    assert img.var() > 100.0
    assert (out / "demo.blend").stat().st_size > 10000


def test_real_blender_farm_chunk(installed, demo_out):
    out, _ = demo_out
    pc2 = installed[2] / "chunk.pc2"
    r = _cmd(installed, "transfer", "--blend", str(out / "demo.blend"), "--source", "Horse",
             "--target", "Camel", "--frame-start", "3", "--frame-end", "6", "--pc2", str(pc2), "-q")
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    frames, start, rate = read_pc2(str(pc2))[:3]
    assert np.asarray(frames).shape[0] == 4 and float(start) == 3.0
    assert np.isfinite(np.asarray(frames)).all()


@pytest.mark.parametrize("args", [
    ("demo", "--frames", "0"),
    ("transfer", "--blend", "/nonexistent.blend", "--source", "A", "--target", "B", "--save"),
    ("frobnicate",),
])
def test_real_blender_bad_input(installed, args):
    r = _cmd(installed, *args, "-q") if args[0] != "frobnicate" else _cmd(installed, *args)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("blender --command deformation_transfer: error:"), lines


_LIVE_SCENE = r'''
import os, sys
import numpy as np
import bpy
sys.path.insert(0, os.path.join(os.getcwd(), "tests"))
import _blender_scene as S
out = sys.argv[sys.argv.index("--") + 1]
for ob in list(bpy.data.objects):
    bpy.data.objects.remove(ob)
V, faces = S.tube(8, 10)
src = S.mesh_object("Src", V, faces, location=(1, 0, 0), rotation=(0.2, 0, 0))
S.bend_rig(src, frames=(1, 8), angle=1.2)
src.visible_camera = False
V2, f2 = S.tube(12, 15)
tgt = S.mesh_object("Tgt", V2, f2, location=(4, 0, 0), rotation=(0, 0, 0.7), scale=(1.5, 1.5, 1.5))
sc = bpy.context.scene
s = sc.deformation_transfer
s.source, s.target = src, tgt
for p in [(0.5, 0, 0), (0, 0.5, 0), (-0.5, 0, 0), (0, -0.5, 0), (0.5, 0, 4), (0, 0.5, 4), (-0.5, 0, 4),
          (0, -0.5, 4), (0.5, 0, 2), (-0.5, 0, 2), (0, 0, 0), (0, 0, 4)]:
    m = s.markers.add()
    m.source_vertex = int(np.argmin(((V - p) ** 2).sum(1)))
    m.target_vertex = int(np.argmin(((V2 - p) ** 2).sum(1)))
assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
sc.collection.objects.link(cam)
cam.location, cam.rotation_euler = (16, 0, 2.5), (np.pi / 2, 0, np.pi / 2)
cam.data.type, cam.data.ortho_scale = 'ORTHO', 12
sc.camera = cam
sc.render.engine = 'CYCLES'
sc.cycles.samples, sc.cycles.device, sc.cycles.use_denoising = 1, 'CPU', False
sc.render.resolution_x = sc.render.resolution_y = 48
sc.render.resolution_percentage = 100
sc.render.film_transparent = True
sc.render.image_settings.file_format = 'PNG'
sc.frame_start, sc.frame_end, sc.frame_step = 1, 8, 7
assert bpy.ops.deformation_transfer.live(enable=True) == {'FINISHED'}
sc.render.filepath = os.path.join(out, "live_")
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "live.blend"))
assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}   # Bake: Live off, shape keys
sc.render.filepath = os.path.join(out, "baked_")
bpy.ops.wm.save_as_mainfile(filepath=os.path.join(out, "baked.blend"))
'''


def test_real_blender_renders_the_live_pose_of_every_frame(installed):
    """`blender -b shot.blend -a` with Live on (issue 15): the file re-arms Live on load and the
    animation render shows the live pose on every frame, pixel for pixel the baked render."""
    blender, env, base = installed
    out = base / "live"
    out.mkdir()
    script = out / "scene.py"
    script.write_text(_LIVE_SCENE)
    r = subprocess.run([blender, "-b", "--python-exit-code", "1", "--python", str(script), "--", str(out)],
                       capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    for name in ("live", "baked"):
        r = subprocess.run([blender, "-b", str(out / f"{name}.blend"), "-a"], capture_output=True, text=True,
                           timeout=300, env=env, cwd=REPO)
        assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
        if name == "live":
            assert "Live preview of 'Tgt' ready" in r.stderr, r.stderr[-2000:]
    px = {n: {f: read_png(out / f"{n}_{f:04d}.png").astype(float) for f in (1, 8)} for n in ("live", "baked")}
    assert np.abs(px["live"][1] - px["live"][8]).max() > 100      # the pose changes between the frames
    for f in (1, 8):
        assert np.abs(px["live"][f] - px["baked"][f]).max() <= 1
