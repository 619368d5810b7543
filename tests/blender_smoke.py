"""Smoke test of the built extension zip inside a real Blender (not collected by pytest).

    blender -b --factory-startup --python-exit-code 1 --python tests/blender_smoke.py -- ZIP

Run it with a throw-away user folder (``BLENDER_USER_RESOURCES=$(mktemp -d)``) so nothing is
installed into your own Blender configuration; ``./dev blender-smoke`` does all of that, with
``BLENDER=/path/to/blender`` for any installed Blender.

Steps: validate the zip with Blender's own validator, install it with Blender's own extension
installer into the ``user_default`` repository, enable it, check the add-on module
``bl_ext.user_default.deformation_transfer`` is imported and registered and that the bundled
scipy imports, run the operator checks (``run_operator_checks``), then disable it and check it
is gone.  Any failure raises, so ``--python-exit-code 1`` makes Blender exit 1; success prints
``BLENDER SMOKE OK`` as the last line.

With ``DT_SMOKE_HIDE_ENV_PACKAGES=1`` (the pytest lanes set it: their environment has its own
scipy) the environment's scipy, cholespy and threadpoolctl are hidden before Blender starts, as
in an installed Blender that has none of its own, and the script checks that the add-on ran on
the bundled wheels that Blender's installer put into the extensions' site-packages.

The functions are importable too (e.g. from a pytest test using the ``bpy`` module).
"""

import importlib.machinery
import os
import site
import subprocess
import sys
import time

BUNDLED = ("scipy", "cholespy", "threadpoolctl")


class _HideEnvironmentPackages:
    """Meta-path finder: the bundled packages are looked up everywhere but the environment's own
    site-packages, so only the copies Blender installs from the zip can be imported."""

    def __init__(self, names):
        self.names = set(names)
        self.hidden = {os.path.realpath(p) for p in site.getsitepackages()}

    def find_spec(self, name, path=None, target=None):
        if path is not None or name.partition(".")[0] not in self.names:
            return None
        visible = [p for p in sys.path if os.path.realpath(p or ".") not in self.hidden]
        spec = importlib.machinery.PathFinder.find_spec(name, visible)
        if spec is None:
            raise ModuleNotFoundError(f"No module named {name!r} (environment copy hidden)", name=name)
        return spec


HIDE_ENV = os.environ.get("DT_SMOKE_HIDE_ENV_PACKAGES") == "1"
if HIDE_ENV:
    sys.meta_path.insert(0, _HideEnvironmentPackages(BUNDLED))

import bpy  # noqa: E402  first: under the bpy module, addon_utils is importable only after bpy
import addon_utils  # noqa: E402

EXT_ID = "deformation_transfer"
REPO_ID = "user_default"
MODULE = f"bl_ext.{REPO_ID}.{EXT_ID}"


def log(msg):
    print(f"[blender_smoke] {msg}", flush=True)


def validate_zip(zip_path):
    """Run Blender's extension validator on the zip; raise on failure."""
    if bpy.app.binary_path and not bpy.app.binary_path.endswith(("python", "python3")):
        cmd = [bpy.app.binary_path, "-b", "--factory-startup",
               "--command", "extension", "validate", zip_path]
    else:  # bpy as a Python module: call the validator script it ships
        scripts = bpy.utils.system_resource('SCRIPTS')
        cmd = [sys.executable,
               os.path.join(scripts, "addons_core", "bl_pkg", "cli", "blender_ext.py"),
               "validate", zip_path]
    res = subprocess.run(cmd, capture_output=True, text=True)
    out = (res.stdout + res.stderr).strip()
    if res.returncode != 0:
        raise RuntimeError(f"extension validate failed ({res.returncode}): {out[-2000:]}")
    log(f"validate: {out.splitlines()[-1] if out else 'ok'}")


def install_and_enable(zip_path, repo=REPO_ID):
    """Install the zip with Blender's installer into `repo` and enable it; return the module."""
    repos = {r.module: r for r in bpy.context.preferences.extensions.repos}
    if repo not in repos:
        raise RuntimeError(f"no extension repository {repo!r} (have {sorted(repos)})")
    directory = repos[repo].directory
    log(f"installing into repository {repo!r} at {directory}")
    result = bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo=repo, enable_on_install=True)
    if result != {'FINISHED'}:
        raise RuntimeError(f"package_install_files returned {result}")
    if not os.path.isfile(os.path.join(directory, EXT_ID, "blender_manifest.toml")):
        raise RuntimeError(f"extension files not found under {directory}/{EXT_ID}")
    module_name = f"bl_ext.{repo}.{EXT_ID}"
    default, loaded = addon_utils.check(module_name)
    if not loaded:
        # Some versions install without enabling in background mode; enable explicitly.
        mod = addon_utils.enable(module_name, default_set=True, handle_error=_raise)
        if mod is None:
            raise RuntimeError(f"enabling {module_name} failed")
    return check_registered(module_name)


def _raise(exc):
    raise exc


def check_bundled_imports(local):
    """Every bundled package that is imported came from Blender's extension site-packages."""
    import warnings  # noqa: F401
    root = os.path.realpath(local)
    for name in BUNDLED:
        mod = sys.modules.get(name)
        if mod is None:
            __import__(name)
            mod = sys.modules[name]
        where = os.path.realpath(mod.__file__)
        if not where.startswith(root + os.sep):
            raise RuntimeError(f"{name} was imported from {where}, not from the bundled wheel in {root}")
    log(f"bundled {', '.join(BUNDLED)} imported from {root}")


def check_registered(module_name=MODULE):
    """The add-on module is imported, listed as enabled and its bundled scipy imports."""
    if module_name not in sys.modules:
        raise RuntimeError(f"{module_name} is not imported")
    if module_name not in bpy.context.preferences.addons:
        raise RuntimeError(f"{module_name} is not among the enabled add-ons")
    default, loaded = addon_utils.check(module_name)
    if not loaded:
        raise RuntimeError(f"addon_utils reports {module_name} as not loaded")
    mod = sys.modules[module_name]
    for name in ("register", "unregister"):
        if not callable(getattr(mod, name, None)):
            raise RuntimeError(f"{module_name}.{name} is missing")
    local = os.path.join(bpy.utils.user_resource('EXTENSIONS'), ".local", "lib",
                         "python{:d}.{:d}".format(*sys.version_info[:2]), "site-packages")
    if not os.path.isdir(os.path.join(local, "scipy")):
        raise RuntimeError(f"Blender did not install the bundled scipy wheel into {local}")
    import numpy
    import scipy
    import scipy.sparse.linalg  # noqa: F401  (the solver's factorisation)
    if HIDE_ENV:
        check_bundled_imports(local)
    log(f"registered {module_name} from {os.path.dirname(mod.__file__)}")
    log(f"Blender {bpy.app.version_string}, Python {sys.version.split()[0]}, "
        f"numpy {numpy.__version__}, scipy {scipy.__version__} from "
        f"{os.path.dirname(scipy.__file__)}")
    return mod


# ----------------------------------------------------------------------------------------------
# HOOK FOR THE ADD-ON ENGINEER (issue 4): build a scene by code, set markers through the
# operators, run Fit and Transfer from the installed add-on and check the shape keys.
# `mod` is the installed add-on module (bl_ext.user_default.deformation_transfer).
# Raise (or assert) on any failure; return a short summary string.
# ----------------------------------------------------------------------------------------------
def run_operator_checks(mod):
    """Fit + Transfer from the installed add-on on a scene made by code (issue 4).

    A procedural horse skinned to an armature (automatic weights) with a keyframed walk, a
    camel of another resolution with another object transform; markers set through
    ``deformation_transfer.marker_add_pair``; Fit; Transfer to shape keys (one per frame, the
    evaluated target equals an independent solve to 1e-5 of the diagonal, a second run keeps
    the count); Transfer to a point cache (the Mesh Cache modifier plays the same positions).
    """
    import importlib
    import tempfile

    import numpy as np

    procedural = importlib.import_module(mod.__name__ + ".tooling.procedural")
    build = importlib.import_module(mod.__name__ + ".blender.build")
    solver_mod = importlib.import_module(mod.__name__ + ".solver")
    cholmod = importlib.import_module(mod.__name__ + ".solver.cholmod")  # the "cholespy" backend's CHOLMOD
    log("CHOLMOD through ctypes: " + ("yes" if cholmod.library() is not None else "no (cholespy's own API)"))
    Correspondence = importlib.import_module(mod.__name__ + ".correspondence").Correspondence
    storage = importlib.import_module(mod.__name__ + ".blender.storage")
    ops = bpy.ops.deformation_transfer
    scene = bpy.context.scene
    for ob in list(scene.objects):
        bpy.data.objects.remove(ob)

    cs = procedural.make_creature("horse", target_triangles=1400)
    ct = procedural.make_creature("camel", target_triangles=2400, seed=1, triangulation="random")
    n_frames = 6
    anim = procedural.walk_cycle(cs, n_frames=n_frames)
    src = build.creature_object(cs, "Smoke Horse", location=(1, 2, 0), rotation=(0, 0, 0.5))
    tgt = build.creature_object(ct, "Smoke Camel", polygons="triangles", location=(-3, 0, 1), rotation=(0.1, 0, -0.8),
                                scale=(2, 2, 2))
    bpy.context.view_layer.update()
    _arm, weights = build.rig_creature(src, cs, anim, frame_start=1, weights='AUTO')
    scene.frame_start, scene.frame_end = 1, n_frames
    s = scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in procedural.marker_pairs(cs, ct, 30):
        if ops.marker_add_pair(source_vertex=int(a), target_vertex=int(b)) != {'FINISHED'}:
            raise RuntimeError("marker_add_pair failed")
    if ops.fit() != {'FINISHED'}:
        raise RuntimeError("fit failed")
    if ops.transfer() != {'FINISHED'}:
        raise RuntimeError("transfer (shape keys) failed")

    def world(ob, frame):
        scene.frame_set(frame)
        ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
        me = ev.to_mesh()
        co = np.empty(len(me.vertices) * 3, dtype=np.float32)
        me.vertices.foreach_get("co", co)
        M = np.array(ev.matrix_world)
        ev.to_mesh_clear()
        return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]

    def rest(ob):
        co = np.empty(len(ob.data.vertices) * 3, dtype=np.float32)
        ob.data.vertices.foreach_get("co", co)
        M = np.array(ob.matrix_world)
        return co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]

    def triangles(ob):
        ob.data.calc_loop_triangles()
        tris = np.empty(len(ob.data.loop_triangles) * 3, dtype=np.int32)
        ob.data.loop_triangles.foreach_get("vertices", tris)
        return tris.reshape(-1, 3).astype(np.int64)
    frames = list(range(1, n_frames + 1))
    corr = Correspondence.from_dict(storage.load(scene)[0])
    Vt = rest(tgt)
    if not np.array_equal(triangles(tgt), ct.triangles):
        raise RuntimeError("the camel's loop triangles are not its own triangulation")
    # issue 12: the source is turned and scaled into the target's frame by the markers
    orient = ({"source_map": corr.source_map(rest(src), Vt)} if hasattr(corr, "source_map")
              else {"motion_scale": getattr(corr, "motion_scale", 1.0)})
    expected = solver_mod.TransferSolver(Vt, triangles(tgt), corr.pairs, source_vertices=rest(src),
                                         source_triangles=triangles(src), **orient).transfer(
        np.stack([world(src, f) for f in frames]))
    diag = float(np.linalg.norm(Vt.max(0) - Vt.min(0)))

    def check_playback(kind):
        err = max(float(np.abs(world(tgt, f) - expected[i]).max()) for i, f in enumerate(frames))
        if not err <= 1e-5 * diag:
            raise RuntimeError(f"{kind}: evaluated target differs from the solver by {err:.3g}")
        return err
    keys = [kb.name for kb in tgt.data.shape_keys.key_blocks if kb.name.startswith("DT ")]
    if keys != [f"DT {f:04d}" for f in frames]:  # named by scene frame
        raise RuntimeError(f"unexpected shape keys {keys}")
    err_keys = check_playback("shape keys")
    ops.transfer()
    if len(tgt.data.shape_keys.key_blocks) != n_frames + 1:
        raise RuntimeError("a second transfer changed the number of shape keys")
    s.output = 'POINT_CACHE'
    s.cache_path = os.path.join(tempfile.mkdtemp(prefix="dt_smoke_"), "camel.pc2")
    if ops.transfer() != {'FINISHED'} or not os.path.isfile(s.cache_path):
        raise RuntimeError("transfer (point cache) failed")
    if any(kb.name.startswith("DT ") for kb in tgt.data.shape_keys.key_blocks):
        raise RuntimeError("point-cache output left DT shape keys behind")
    err_pc2 = check_playback("point cache")
    log(f"operator checks: weights {weights}, {len(corr.pairs)} pairs, {n_frames} frames; "
        f"max error shape keys {err_keys:.2g}, point cache {err_pc2:.2g} (diag {diag:.3g}); "
        f"{s.transfer_timings}")
    n_edit = check_propagate(src, frames, world, rest, triangles, n_frames)
    for ob in list(scene.objects):
        bpy.data.objects.remove(ob)
    return f"Fit + Transfer OK ({n_frames} keys, PC2 playback); Propagate OK ({n_edit} keys)"


def check_propagate(src, frames, world, rest, triangles, n_frames):
    """Animation editing from the installed add-on: copy a frame, sculpt it, Propagate; the result
    reproduces the sculpt on its frame, moves the other frames, and the source is untouched."""
    import numpy as np
    scene = bpy.context.scene
    e = scene.deformation_editing
    e.obj = src
    e.output = 'SHAPE_KEYS'
    before = [world(src, f) for f in frames]
    scene.frame_set(frames[-1])
    if bpy.ops.deformation_transfer.edit_make_copy() != {'FINISHED'}:
        raise RuntimeError("edit_make_copy failed")
    copy = bpy.context.view_layer.objects.active
    co = np.empty(len(copy.data.vertices) * 3, dtype=np.float32)
    copy.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    top = co[:, 2] > np.percentile(co[:, 2], 80)
    co[top, 2] += 0.05 * float(np.ptp(co[:, 2]))   # a bump on the back
    copy.data.vertices.foreach_set("co", co.ravel())
    copy.data.update()
    sculpt = rest(copy)
    if bpy.ops.deformation_transfer.edit_propagate() != {'FINISHED'}:
        raise RuntimeError("edit_propagate failed")
    res = e.result
    if res is None or res == src or res.data.shape_keys is None:
        raise RuntimeError("Propagate made no result object with shape keys")
    diag = float(np.linalg.norm(sculpt.max(0) - sculpt.min(0)))
    err = float(np.abs(world(res, frames[-1]) - sculpt).max())
    if not err <= 1e-4 * diag:
        raise RuntimeError(f"Propagate: the edited frame differs from the sculpt by {err:.3g}")
    if not float(np.abs(world(res, frames[0]) - before[0]).max()) > 1e-3 * diag:
        raise RuntimeError("Propagate: the first frame does not carry the edit")
    if any(float(np.abs(world(src, f) - b).max()) > 0 for f, b in zip(frames, before)):
        raise RuntimeError("Propagate changed the source's animation")
    n_keys = len(res.data.shape_keys.key_blocks) - 1
    if n_keys != n_frames:
        raise RuntimeError(f"Propagate wrote {n_keys} keys for {n_frames} frames")
    log(f"propagate: edited frame error {err:.2g} (diag {diag:.3g}), {n_keys} keys on '{res.name}'")
    return n_keys


def disable_and_check(module_name=MODULE):
    addon_utils.disable(module_name, default_set=True, handle_error=_raise)
    if module_name in bpy.context.preferences.addons:
        raise RuntimeError(f"{module_name} still enabled after disable")
    log(f"disabled {module_name}")


def main(argv):
    if len(argv) != 1 or not argv[0].endswith(".zip"):
        raise SystemExit("usage: blender -b --factory-startup --python-exit-code 1 "
                         "--python tests/blender_smoke.py -- EXTENSION.zip")
    zip_path = os.path.abspath(argv[0])
    if not os.path.isfile(zip_path):
        raise FileNotFoundError(f"no such zip: {zip_path}")
    t0 = time.perf_counter()
    validate_zip(zip_path)
    mod = install_and_enable(zip_path)
    summary = run_operator_checks(mod)
    disable_and_check()
    log(f"{summary}; {time.perf_counter() - t0:.1f} s")
    print("BLENDER SMOKE OK", flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else [])
