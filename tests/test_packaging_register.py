"""The extension registers from the source tree through bpy, twice, and leaves nothing behind."""

import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

if not os.path.isfile(os.path.join(REPO, "blender", "addon.py")):
    pytest.skip("blender/addon.py (the add-on module called by __init__.register) does not "
                "exist yet", allow_module_level=True)

bpy = pytest.importorskip("bpy")


def _snapshot():
    """Everything register() may add: RNA types, their properties, app handlers, timers."""
    types = {}
    for name in dir(bpy.types):
        cls = getattr(bpy.types, name, None)
        rna = getattr(cls, "bl_rna", None)
        if rna is None:
            continue
        try:
            types[name] = frozenset(rna.properties.keys())
        except (AttributeError, ReferenceError):
            types[name] = frozenset()
    handlers = {}
    for name in dir(bpy.app.handlers):
        lst = getattr(bpy.app.handlers, name)
        if isinstance(lst, list):
            handlers[name] = tuple(id(f) for f in lst)
    ops = frozenset(dir(bpy.ops))
    keymaps = None
    kc = bpy.context.window_manager.keyconfigs.addon
    if kc is not None:
        keymaps = tuple((km.name, len(km.keymap_items)) for km in kc.keymaps)
    return {"types": types, "handlers": handlers, "ops": ops, "keymaps": keymaps}


def _diff(a, b):
    out = []
    for name in sorted(set(a["types"]) ^ set(b["types"])):
        out.append(f"type {name}")
    for name in sorted(set(a["types"]) & set(b["types"])):
        if a["types"][name] != b["types"][name]:
            out.append(f"{name} properties {sorted(a['types'][name] ^ b['types'][name])}")
    for name in sorted(set(a["handlers"]) | set(b["handlers"])):
        if a["handlers"].get(name) != b["handlers"].get(name):
            out.append(f"handler list {name}")
    if a["keymaps"] != b["keymaps"]:
        out.append("add-on keymaps")
    return out


def test_register_unregister_twice_leaves_nothing_behind():
    import deformation_transfer as ext
    before = _snapshot()
    for round_ in range(2):
        ext.register()
        try:
            during = _snapshot()
            added = _diff(before, during)
            assert added, "register() registered nothing (no class, property or handler)"
        finally:
            ext.unregister()
        after = _snapshot()
        left = _diff(before, after)
        assert not left, f"round {round_ + 1}: unregister() left behind: {left}"
