"""Run inside a real ``blender -b`` (tests/test_blender_shapekey_undo_real.py): Transfer All over
three setups, the third invalid (its correspondence was cleared), then Undo; prints one line
``DT_RESULT=<json>``.  Arguments after ``--``: the folder holding the package
``deformation_transfer`` and the tests folder (scene builders)."""
import hashlib
import json
import sys

sys.path.insert(0, sys.argv[sys.argv.index("--") + 1])
sys.path.insert(0, sys.argv[sys.argv.index("--") + 2])
import bpy  # noqa: E402
import numpy as np  # noqa: E402

import _blender_scene as S  # noqa: E402
import deformation_transfer  # noqa: E402

deformation_transfer.register()
from deformation_transfer.blender import setups, storage  # noqa: E402


def state(name):
    """Key names and a digest of every key's coordinates of object ``name``."""
    key = bpy.data.objects[name].data.shape_keys
    if key is None:
        return []
    out = []
    for kb in key.key_blocks:
        co = np.empty(len(kb.data) * 3, np.float32)
        kb.data.foreach_get("co", co)
        out.append([kb.name, hashlib.sha1(co.tobytes()).hexdigest()])
    return out


bpy.ops.wm.read_factory_settings(use_empty=True)
V, faces = S.tube(8, 10)
src = S.mesh_object("Src", V, faces)
src.shape_key_add(name="Basis", from_mix=False)
for name, f in (("Smile", [1.3, 1.3, 1.0]), ("Wide", [1.5, 1.0, 1.0])):
    kb = src.shape_key_add(name=name, from_mix=False)
    kb.data.foreach_set("co", (V * f).astype(np.float32).ravel())
scene = bpy.context.scene
s = scene.deformation_transfer
names = []
for i in range(3):
    t = S.mesh_object(f"Tgt{i}", V, faces, location=(0, 3 * (i + 1), 0))
    names.append(t.name)
    if i:
        bpy.ops.deformation_transfer.setup_add(duplicate=True)
    s.source, s.target, s.source_kind = src, t, 'SHAPE_KEYS'
    assert bpy.ops.deformation_transfer.identity_correspondence() == {'FINISHED'}
    setups.ensure_list(scene)
    setups.items(scene)[i].name = f"Setup {i}"
own = bpy.data.objects["Tgt0"]
own.shape_key_add(name="Basis", from_mix=False)
own.shape_key_add(name="Mine", from_mix=False)          # a key of the user's
storage.clear(scene)                                      # the third setup: no correspondence
setups.activate(scene, 0)
before = {n: state(n) for n in names}
bpy.ops.ed.undo_push(message="before Transfer All")
r = bpy.ops.deformation_transfer.transfer_all()
after = {n: state(n) for n in names}
bpy.ops.ed.undo_push(message="Transfer All")   # what the UI does after an operator with UNDO
bpy.ops.ed.undo()
undone = {n: state(n) for n in names}
sc = bpy.context.scene
print("DT_RESULT=" + json.dumps({
    "op": sorted(r), "before": before, "after": after, "undone": undone,
    "setups": [it.name for it in setups.items(sc)], "active_target": sc.deformation_transfer.target.name}))
