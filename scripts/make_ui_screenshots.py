#!/usr/bin/env python3
"""Screenshots of the add-on's sidebar in a real Blender UI for the README (no display, no GPU).

    .venv/bin/python scripts/make_ui_screenshots.py [--out docs/images]

Writes ``ui_transfer.png`` (Source & Target, Markers, Correspondence and Transfer panels after a
real Fit and Transfer, source and target painted by Color Correspondence) and ``ui_editing.png``
(the Animation Editing panel after Make Editable Copy + Propagate of the demo's sculpted bump).

Prerequisites (root, Linux x86-64):
  * the real Blender 4.3.2 chroot: ``../shared/real-blender/setup.sh`` (the wrapper
    ``../shared/real-blender/blender``; ``--blender`` or $BLENDER to use another one);
  * Xvfb and xwd on the host: ``apt-get install -y xvfb x11-apps``.
Mesa's llvmpipe (LIBGL_ALWAYS_SOFTWARE=1) draws Blender's UI inside the virtual X screen.

How: the add-on zip is built with scripts/build_extension.py; Xvfb is started on a free display;
Blender runs (no ``-b``) with ``--factory-startup --python`` this same file, which installs and
enables the zip into a throw-away user folder, builds the demo scene with the add-on's own
``demo.pipeline.run_demo`` (procedural horse with armature walk, camel target, markers), runs the
add-on's operators (Fit Correspondence, Transfer, Color Correspondence, Make Editable Copy,
Propagate) and opens the sidebar on the "Deformation Transfer" tab. For each picture it writes
``ready_NAME.json`` (the 3D View's rectangle on screen) and waits; this side grabs the X screen
with ``xwd`` (Blender's own screen.screenshot reads back black under Xvfb + llvmpipe), crops the
3D View (viewport + sidebar) and writes the PNG with the project's PNG writer, then answers with
``done_NAME``. Xvfb and Blender are stopped at the end, whatever happens.
"""
import argparse
import json
import os
import sys
import time

SHOTS = ("ui_transfer", "ui_editing")
CATEGORY = "Deformation Transfer"


# --------------------------------------------------------------------------------------------
# Host side: build the zip, run Xvfb + Blender, grab and crop the screen
# --------------------------------------------------------------------------------------------

def _read_xwd(path):
    """The X screen dump ``path`` (xwd, 24/32-bit TrueColor ZPixmap) as uint8 ``(h, w, 3)``."""
    import numpy as np
    data = open(path, "rb").read()
    head = np.frombuffer(data[:100], ">u4")
    header_size, width, height = int(head[0]), int(head[4]), int(head[5])
    byte_order, bits_per_pixel, bytes_per_line, ncolors = int(head[7]), int(head[11]), int(head[12]), int(head[19])
    if bits_per_pixel != 32:
        raise ValueError(f"xwd dump with {bits_per_pixel} bits per pixel; expected 32")
    off = header_size + 12 * ncolors
    px = np.frombuffer(data[off:off + bytes_per_line * height], np.uint8)
    px = px.reshape(height, bytes_per_line)[:, :4 * width].reshape(height, width, 4)
    rgb = px[..., [2, 1, 0]] if byte_order == 0 else px[..., [1, 2, 3]]   # LSBFirst: B G R x
    return np.ascontiguousarray(rgb)


def _free_display():
    for n in range(90, 200):
        if not os.path.exists(f"/tmp/.X11-unix/X{n}") and not os.path.exists(f"/tmp/.X{n}-lock"):
            return n
    raise RuntimeError("no free X display number in :90..:199")


def host_main(argv=None):
    import shutil
    import subprocess
    import tempfile

    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(here)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(root, "docs", "images"))
    ap.add_argument("--blender", default=os.environ.get("BLENDER",
                                                        os.path.join(os.path.dirname(root), "shared", "real-blender", "blender")))
    ap.add_argument("--size", default="1500x1340", help="X screen size WxH (default 1500x1340)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds for the whole Blender run")
    args = ap.parse_args(argv)
    for tool in ("Xvfb", "xwd"):
        if shutil.which(tool) is None:
            sys.exit(f"{tool} not found: apt-get install -y xvfb x11-apps")
    if not os.path.exists(args.blender):
        sys.exit(f"Blender not found at {args.blender} (run ../shared/real-blender/setup.sh or pass --blender)")

    from deformation_transfer.tooling.render import write_png

    # /tmp is visible inside the chroot at the same path
    work = tempfile.mkdtemp(prefix="dt_ui_", dir="/tmp")
    procs = []
    try:
        out = subprocess.run([sys.executable, os.path.join(here, "build_extension.py"), "--platforms", "linux-x64",
                              "--python-versions", "3.11", "3.13", "--out", os.path.join(work, "zip")],
                             check=True, capture_output=True, text=True, cwd=root)
        zip_path = out.stdout.strip().splitlines()[-1]
        print(f"add-on zip: {zip_path}")

        disp = _free_display()
        xvfb = subprocess.Popen(["Xvfb", f":{disp}", "-screen", "0", f"{args.size}x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=open(os.path.join(work, "xvfb.log"), "w"))
        procs.append(xvfb)
        for _ in range(100):
            if os.path.exists(f"/tmp/.X11-unix/X{disp}"):
                break
            time.sleep(0.1)
        env = dict(os.environ, DISPLAY=f":{disp}", LIBGL_ALWAYS_SOFTWARE="1",
                   BLENDER_USER_RESOURCES=os.path.join(work, "user"))
        env.pop("PYTHONPATH", None)
        log = open(os.path.join(work, "blender.log"), "w")
        blender = subprocess.Popen([args.blender, "--factory-startup", "--python-exit-code", "1",
                                    "--python", os.path.abspath(__file__), "--", "--blender-side", work, zip_path],
                                   env=env, stdout=log, stderr=subprocess.STDOUT, cwd=root)
        procs.append(blender)
        t_end = time.time() + args.timeout
        pending = list(SHOTS)
        while pending:
            if blender.poll() is not None:
                raise RuntimeError(f"Blender ended (rc {blender.returncode}) before '{pending[0]}'; "
                                   f"log:\n{open(log.name).read()[-3000:]}")
            if time.time() > t_end:
                raise RuntimeError(f"timed out waiting for '{pending[0]}'; log:\n{open(log.name).read()[-3000:]}")
            name = pending[0]
            ready = os.path.join(work, f"ready_{name}.json")
            if not os.path.exists(ready):
                time.sleep(0.2)
                continue
            box = json.load(open(ready))
            dump = os.path.join(work, f"{name}.xwd")
            subprocess.run(["xwd", "-root", "-silent", "-display", f":{disp}", "-out", dump], check=True)
            img = _read_xwd(dump)
            x0, y0, w, h = box["x"], box["y"], box["width"], box["height"]
            crop = img[y0:y0 + h, x0:x0 + w]
            os.makedirs(args.out, exist_ok=True)
            path = os.path.join(args.out, f"{name}.png")
            write_png(path, crop, level=9)
            print(f"wrote {path} ({crop.shape[1]}x{crop.shape[0]}, {os.path.getsize(path) / 1024:.0f} KiB)")
            open(os.path.join(work, f"done_{name}"), "w").close()
            pending.pop(0)
        blender.wait(timeout=60)
        if blender.returncode != 0:
            raise RuntimeError(f"Blender exited {blender.returncode}; log:\n{open(log.name).read()[-3000:]}")
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        shutil.rmtree(work, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# Blender side (runs inside the real Blender UI)
# --------------------------------------------------------------------------------------------

def _view3d(screen):
    area = max((a for a in screen.areas if a.type == 'VIEW_3D'), key=lambda a: a.width * a.height)
    region = next(r for r in area.regions if r.type == 'WINDOW')
    return area, region


def _frame_view(area, objects, eye=(0.78, -0.55, 0.32), margin=1.0, raise_=0.0):
    """Point the 3D View at ``objects`` from direction ``eye`` (three-quarter, from the heads'
    side, a little above), leaving room on the right for the sidebar."""
    from mathutils import Vector
    pts = [ob.matrix_world @ Vector(c) for ob in objects for c in ob.bound_box]
    lo = Vector([min(p[i] for p in pts) for i in range(3)])
    hi = Vector([max(p[i] for p in pts) for i in range(3)])
    centre, size = (lo + hi) / 2, (hi - lo).length
    space = area.spaces.active
    r3d = space.region_3d
    r3d.view_perspective = 'PERSP'
    r3d.view_rotation = (-Vector(eye)).normalized().to_track_quat('-Z', 'Y')
    # move the centre right in view space so the sidebar (right) does not cover the meshes
    right = r3d.view_rotation @ Vector((1.0, 0.0, 0.0))
    up = r3d.view_rotation @ Vector((0.0, 1.0, 0.0))
    r3d.view_location = centre + right * (0.16 * size) - up * (raise_ * size)
    r3d.view_distance = margin * size * 1.35
    space.lens = 50.0


def _select(view_layer, active, others=()):
    for ob in view_layer.objects:
        ob.select_set(False)
    for ob in (active, *others):
        ob.select_set(True)
    view_layer.objects.active = active


def blender_main(work, zip_path):
    import bpy

    prefs = bpy.context.preferences
    prefs.view.show_splash = False
    prefs.filepaths.temporary_directory = work
    prefs.view.show_tooltips = False
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    import importlib
    dt = importlib.import_module("bl_ext.user_default.deformation_transfer")
    from bl_ext.user_default.deformation_transfer.frontends.demo import blendfile, pipeline as demo_pipeline

    demo_dir = os.path.join(work, "demo")
    demo_pipeline.run_demo(demo_dir, png=False, blend=True)   # builds the scene in this very file
    scene = bpy.context.scene
    vl = bpy.context.view_layer
    src, tgt = bpy.data.objects[blendfile.OBJ_SOURCE], bpy.data.objects[blendfile.OBJ_TARGET]
    edited_demo = bpy.data.objects[blendfile.OBJ_EDITED]
    sculpt = next(ob for ob in bpy.data.objects if ob.name.startswith(blendfile.OBJ_SCULPT))
    edit_frame = int(sculpt.name.rsplit(" ", 1)[-1].rstrip(")"))
    edited_demo.hide_set(True)
    edited_demo.hide_render = True

    win = bpy.context.window_manager.windows[0]
    state = {"step": 0, "t": time.time()}

    def override(screen):
        area, region = _view3d(screen)
        return bpy.context.temp_override(window=win, screen=screen, area=area, region=region,
                                         scene=scene, view_layer=vl)

    def report(msg):
        print(f"[ui-shots] {msg}", flush=True)

    # the add-on's own operators, as the artist would press them
    scene.frame_set(1)
    with override(win.screen):
        assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
        assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
        assert bpy.ops.deformation_transfer.color_correspondence() == {'FINISHED'}
    report(f"fit: {scene.deformation_transfer.fit_stats}; transfer: {scene.deformation_transfer.transfer_timings}")

    def setup_transfer():
        screen = win.screen
        area, _ = _view3d(screen)
        space = area.spaces.active
        space.show_region_ui = True
        space.shading.type = 'SOLID'
        space.shading.color_type = 'VERTEX'
        space.overlay.show_floor = True
        scene.deformation_transfer.show_overlay = False   # the marker lines would hide the colours
        scene.frame_set(7)
        _select(vl, src, (tgt,))
        _frame_view(area, (src, tgt), margin=0.8)

    def setup_editing():
        # Animation Editing open, the others closed, in a 3D View that has not been drawn yet
        panels = dt.panels
        for cls in reversed(panels.classes):
            if issubclass(cls, bpy.types.Panel):
                bpy.utils.unregister_class(cls)
        for cls in panels.classes:
            if issubclass(cls, bpy.types.Panel):
                cls.bl_options = set() if cls.__name__ == "DT_PT_editing" else {'DEFAULT_CLOSED'}
                bpy.utils.register_class(cls)
        scene.frame_set(edit_frame)
        s = scene.deformation_editing
        s.obj = tgt
        with override(win.screen):
            assert bpy.ops.deformation_transfer.edit_make_copy() == {'FINISHED'}
        copy = vl.objects.active
        co = [0.0] * (3 * len(sculpt.data.vertices))
        sculpt.data.vertices.foreach_get("co", co)
        copy.data.vertices.foreach_set("co", co)
        copy.data.update()
        with override(win.screen):
            assert bpy.ops.deformation_transfer.edit_propagate() == {'FINISHED'}
        # side by side along x: animated camel | sculpted copy | propagated result
        copy.location.x += 3.3
        s.result.location.x += 6.6
        for ob in vl.objects:   # the horse and its armature
            if ob == src or ob.type == 'ARMATURE':
                ob.hide_set(True)
        tgt.color, copy.color, s.result.color = (0.62, 0.70, 0.80, 1.0), (0.93, 0.55, 0.40, 1.0), (0.55, 0.80, 0.55, 1.0)
        report(f"propagate: {s.timings}")
        win.workspace = bpy.data.workspaces["Modeling"]

    def setup_editing_view():
        screen = win.screen
        area, _ = _view3d(screen)
        space = area.spaces.active
        space.show_region_ui = True
        space.shading.type = 'SOLID'
        space.shading.color_type = 'OBJECT'
        scene.frame_set(edit_frame)
        s = scene.deformation_editing
        copy = s.edits[s.active_edit].edited
        _select(vl, s.result, (copy,))
        _frame_view(area, (tgt, copy, s.result), eye=(0.25, -1.0, 0.3), margin=0.85, raise_=0.3)

    def open_tab():
        area, _ = _view3d(win.screen)
        for r in area.regions:
            if r.type == 'UI':
                r.active_panel_category = CATEGORY
        area.tag_redraw()

    def signal(name, max_height=None):
        area, _ = _view3d(win.screen)
        box = {"x": area.x, "y": win.height - (area.y + area.height), "width": area.width,
               "height": min(area.height, max_height or area.height)}
        with open(os.path.join(work, f"ready_{name}.json.tmp"), "w") as f:
            json.dump(box, f)
        os.replace(os.path.join(work, f"ready_{name}.json.tmp"), os.path.join(work, f"ready_{name}.json"))
        report(f"ready {name} {box}")

    plan = [(setup_transfer, 1.0), (open_tab, 2.5), (lambda: signal("ui_transfer"), None),
            (setup_editing, 1.0), (setup_editing_view, 1.0), (open_tab, 2.5),
            (lambda: signal("ui_editing", max_height=760), None)]

    def tick():
        try:
            i = state["step"]
            if i >= len(plan):
                bpy.ops.wm.quit_blender()
                return None
            fn, wait = plan[i]
            fn()
            state["step"] += 1
            if wait is None:   # a screenshot was requested: wait for the host's answer
                name = SHOTS[sum(1 for f, w in plan[:i + 1] if w is None) - 1]
                state["waiting"] = os.path.join(work, f"done_{name}")
                return 0.2
            return wait
        except Exception:
            import traceback
            traceback.print_exc()
            sys.stdout.flush()
            os._exit(1)

    def waiter():
        done = state.get("waiting")
        if done and not os.path.exists(done):
            return 0.2
        state["waiting"] = None
        return tick()

    bpy.app.timers.register(waiter, first_interval=2.0)


if __name__ == "__main__":
    if "--blender-side" in sys.argv:
        a = sys.argv[sys.argv.index("--blender-side") + 1:]
        try:
            blender_main(a[0], a[1])
        except Exception:
            import traceback
            traceback.print_exc()
            sys.stdout.flush()
            os._exit(1)
    else:
        host_main()
