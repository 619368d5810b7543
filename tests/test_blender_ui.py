"""Panels and overlay, without a window: panel draw() runs against a recording layout (every
prop/operator it names must exist), the overlay collects the right marker points."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import _blender_scene as S  # noqa: E402
from _panel_draw import draw_panel  # noqa: E402

import deformation_transfer  # noqa: E402


pytestmark = pytest.mark.usefixtures("registered")  # the add-on, for the whole module (conftest)


def test_panels_draw_and_name_real_properties_and_operators():
    from deformation_transfer import panels
    S.reset()
    V, faces = S.tube()
    src = S.mesh_object("Src", V, faces)
    tgt = S.mesh_object("Tgt", V, faces, location=(3, 0, 0))
    s = bpy.context.scene.deformation_transfer
    for state in ("empty", "objects", "fitted"):
        if state == "objects":
            s.source, s.target = src, tgt
            s.source_reference, s.output = 'FRAME', 'POINT_CACHE'
        if state == "fitted":
            bpy.ops.deformation_transfer.identity_correspondence()
        seen_props, seen_ops = set(), set()
        for cls in panels.classes:
            if not issubclass(cls, bpy.types.Panel):
                continue
            for kind, args, kw in draw_panel(cls, bpy.context):
                if kind == "prop":
                    seen_props.add(args[1])
                elif kind == "operator":
                    seen_ops.add(args[0])
        assert {"source", "target", "w_smooth", "pair_threshold", "output"} <= seen_props
        assert {"deformation_transfer.fit", "deformation_transfer.transfer",
                "deformation_transfer.marker_add_pair"} <= seen_ops
    assert "deformation_transfer.color_correspondence" in seen_ops
    S.reset()


def test_overlay_collects_numbered_points_in_world_space():
    from deformation_transfer.blender import overlay
    S.reset()
    V, faces = S.tube()
    src = S.mesh_object("Src", V, faces, location=(1, 0, 0))
    tgt = S.mesh_object("Tgt", V, faces, location=(0, 5, 0), scale=(2, 2, 2))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in ((0, 3), (10, 12)):
        bpy.ops.deformation_transfer.marker_add_pair(source_vertex=a, target_vertex=b)
    s.active_marker = 1
    data = overlay._collect(bpy.context)
    assert [(i, act) for i, _, _, act in data] == [(0, False), (1, True)]
    np.testing.assert_allclose(data[1][1][:], V[10] + [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(data[1][2][:], V[12] * 2 + [0, 5, 0], atol=1e-6)
    # drawing does not force a depsgraph evaluation: it shows the last evaluated state
    bpy.context.view_layer.update()
    src.location = (7, 0, 0)
    np.testing.assert_allclose(overlay._collect(bpy.context)[1][1][:], V[10] + [1, 0, 0], atol=1e-6)
    bpy.context.view_layer.update()
    np.testing.assert_allclose(overlay._collect(bpy.context)[1][1][:], V[10] + [7, 0, 0], atol=1e-6)
    s.show_overlay = False
    assert overlay._collect(bpy.context) is None
    assert not overlay.is_registered()  # background mode
    S.reset()


def test_cache_paths_accept_blend_relative_prefix():
    """Blender 4.5+ warns on a '//' path in a path property without PATH_SUPPORTS_BLEND_RELATIVE;
    both cache-path properties declare it where this Blender knows the option."""
    known = "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties
    scene = bpy.context.scene
    for owner in (scene.deformation_transfer, scene.deformation_editing):
        prop = owner.bl_rna.properties["cache_path"]
        assert prop.subtype == 'FILE_PATH'
        if known:
            assert prop.is_path_supports_blend_relative
        owner.cache_path = "//cache/x.pc2"
        assert owner.cache_path == "//cache/x.pc2"
        owner.cache_path = ""


def test_transfer_panel_warns_about_deforming_modifiers_on_the_target():
    from deformation_transfer import panels
    S.reset()
    V, faces = S.tube()
    src = S.mesh_object("Src", V, faces)
    tgt = S.mesh_object("Tgt", V, faces, location=(3, 0, 0))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt

    def labels():
        log = draw_panel(panels.DT_PT_transfer, bpy.context)
        return " | ".join(kw.get("text", "") for kind, _, kw in log if kind == "label")

    assert "deforming" not in labels()
    tgt.modifiers.new("Arm", 'ARMATURE')
    assert "Target has deforming modifiers: Arm" in labels()
    S.reset()
