"""Live preview (issue 15) inside a real ``blender`` executable, as artists and farms run it:
the extension zip installed and enabled, a .blend saved with Live on, then ``blender -b shot.blend
-a``. Uses $BLENDER or ../shared/real-blender/blender (see tests/test_blender_cli_real.py); skipped
when there is none, and run in the current lane only."""
import os
import subprocess
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from test_blender_cli_real import REPO, installed  # noqa: E402,F401  (the installed-zip fixture)

from deformation_transfer.tooling.render import read_png  # noqa: E402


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
