"""The Blender API the add-on relies on, checked in the lane's bpy (4.2 LTS and 5.3) instead of
assumed: where it changed between 4.2 and 5.3 the test says how, and the add-on's code takes the
matching path (blender/animation.py, blender/pointcache.py)."""
import pytest

bpy = pytest.importorskip("bpy")

VERSION = tuple(bpy.app.version[:2])


def _rna(type_name):
    return getattr(bpy.types, type_name).bl_rna


def _params(type_name, func):
    return {p.identifier: p for p in _rna(type_name).functions[func].parameters}


def test_shape_key_api():
    params = _params("Object", "shape_key_add")
    assert {"name", "from_mix"} <= set(params)
    assert "shape_key_remove" in _rna("Object").functions
    props = _rna("ShapeKey").properties
    # the RNA default of ShapeKey.value is 0.0 in 4.2 and 5.3 but was 1.0 in 5.0: the add-on never
    # relies on it and sets every new key's value explicitly (blender/shapekeys.py)
    assert props["value"].default in (0.0, 1.0)
    for name in ("slider_min", "slider_max", "relative_key", "interpolation", "mute", "vertex_group",
                 "data", "name"):
        assert name in props, name
    assert "use_relative" in _rna("Key").properties and "key_blocks" in _rna("Key").properties


def test_actions_slotted_since_4_4_and_fcurves_gone_in_5_0():
    action = _rna("Action").properties
    assert ("fcurves" in action) == (VERSION < (5, 0))
    assert ("slots" in action) == (VERSION >= (4, 4))
    if VERSION >= (4, 4):
        assert "action_slot" in _rna("AnimData").properties
        assert hasattr(bpy.types, "ActionChannelbag")
        assert "fcurves" in _rna("ActionChannelbag").properties
        assert "channelbag" in _rna("ActionKeyframeStrip").functions
    from deformation_transfer.blender import animation
    assert animation.SLOTTED == (VERSION >= (4, 4))


def test_mesh_cache_modifier_api():
    props = _rna("MeshCacheModifier").properties
    for name in ("cache_format", "filepath", "time_mode", "play_mode", "frame_start", "frame_scale",
                 "forward_axis", "up_axis", "flip_axis", "deform_mode", "interpolation"):
        assert name in props, name
    assert "PC2" in [e.identifier for e in props["cache_format"].enum_items]
    # flip_axis: an enum flag set up to 4.x, a boolean vector in 5.x (pointcache.py handles both)
    flip = props["flip_axis"]
    assert flip.type == ("BOOLEAN" if VERSION >= (5, 0) else "ENUM")


def test_application_hooks_the_add_on_uses():
    for name in ("depsgraph_update_post", "undo_post", "redo_post", "load_post", "frame_change_post",
                 "persistent"):
        assert hasattr(bpy.app.handlers, name), name
    assert callable(bpy.utils.register_cli_command) and callable(bpy.utils.unregister_cli_command)
    wm = _rna("WindowManager").functions
    for name in ("progress_begin", "progress_update", "progress_end", "modal_handler_add",
                 "event_timer_add", "event_timer_remove"):
        assert name in wm, name
    assert hasattr(bpy.types.SpaceView3D, "draw_handler_add")
    assert "evaluated_depsgraph_get" in _rna("Context").functions
    assert {"to_mesh", "to_mesh_clear", "evaluated_get"} <= set(_rna("Object").functions.keys())
    assert "foreach_get" in dir(bpy.types.bpy_prop_collection)
