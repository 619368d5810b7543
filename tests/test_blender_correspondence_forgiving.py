"""Issue 12 on the Blender side: orientation from the markers at transfer time, staleness when
the marker list changes, the Mirror Markers operator, and the gap map written after Fit."""
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
import _blender_scene as S  # noqa: E402

import deformation_transfer  # noqa: E402
from deformation_transfer.blender import colors, pipeline, shapekeys  # noqa: E402


pytestmark = pytest.mark.usefixtures("registered")  # the add-on, for the whole module (conftest)


# one side (x >= 0) of the tubes, and points on the plane x = 0
POINTS = [(0.5, 0, 0), (0.5, 0, 4), (0.5, 0, 2), (0.35, 0.35, 1), (0.35, -0.35, 3),
          (0, 0.5, 0), (0, -0.5, 4), (0, 0, 0), (0, 0, 4)]


@pytest.fixture
def scene():
    S.reset()
    V, faces = S.tube(8, 10)
    src = S.mesh_object("Src", V, faces, location=(1, 0, 0))
    S.bend_rig(src, frames=(1, 5), angle=1.0)
    V2, f2 = S.tube(8, 15)
    tgt = S.mesh_object("Tgt", V2, f2, location=(4, 0, 0))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    for p in POINTS:
        assert bpy.ops.deformation_transfer.marker_add_pair(
            source_vertex=S.near(V, p), target_vertex=S.near(V2, p)) == {'FINISHED'}
    yield bpy.context.scene, src, tgt, V, V2
    S.reset()


def _result(scene, tgt):
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    return np.stack([S.evaluated_world(tgt, f) for f in frames])


def test_turning_and_scaling_the_target_after_the_fit(scene):
    """Transfer, then turn the target 90° about Z and scale it 2x (object transform): the new
    transfer is the old result turned and scaled about the object's origin."""
    scene, src, tgt, _, V2 = scene
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    before = _result(scene, tgt)
    origin = np.array(tgt.location)
    tgt.rotation_euler = (0.0, 0.0, np.pi / 2)
    tgt.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    assert pipeline.correspondence_status(scene) == ('OK', "")
    assert bpy.ops.deformation_transfer.transfer() == {'FINISHED'}
    after = _result(scene, tgt)
    Q = 2.0 * np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    diag = np.linalg.norm(after[0].max(0) - after[0].min(0))
    assert np.abs(after - ((before - origin) @ Q.T + origin)).max() <= 1e-5 * diag
    assert np.abs(before[-1] - before[0]).max() > 0.1 * diag / 2      # the bend came across


def test_changing_the_markers_makes_the_fit_stale(scene):
    scene, src, tgt, V, V2 = scene
    s = scene.deformation_transfer
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert pipeline.correspondence_status(scene) == ('OK', "")
    assert bpy.ops.deformation_transfer.marker_add_pair(source_vertex=3, target_vertex=5) == {'FINISHED'}
    state, why = pipeline.correspondence_status(scene)
    assert state == 'STALE' and "markers changed" in why and "1 added" in why
    with pytest.raises(RuntimeError, match="markers changed"):
        bpy.ops.deformation_transfer.transfer()
    assert shapekeys.transfer_keys(tgt) == []
    assert bpy.ops.deformation_transfer.marker_remove() == {'FINISHED'}
    assert pipeline.correspondence_status(scene) == ('OK', "")       # the same list again
    s.markers[0].target_vertex = s.markers[0].target_vertex + 1
    state, why = pipeline.correspondence_status(scene)
    assert state == 'STALE' and "1 added, 1 removed" in why
    assert bpy.ops.deformation_transfer.marker_clear() == {'FINISHED'}
    assert "cleared" in pipeline.correspondence_status(scene)[1]


def test_mirror_markers(scene):
    scene, src, tgt, V, V2 = scene
    s = scene.deformation_transfer
    n0 = len(s.markers)
    before = [(m.source_vertex, m.target_vertex) for m in s.markers]
    assert bpy.ops.deformation_transfer.markers_mirror() == {'FINISHED'}
    pairs = [(m.source_vertex, m.target_vertex) for m in s.markers]
    assert pairs[:n0] == before
    added = pairs[n0:]
    assert len(added) == 5                          # 4 on the plane x = 0 skipped
    for (a, b), (a2, b2) in zip(before[:5], added):
        np.testing.assert_allclose(V[a2], V[a] * [-1, 1, 1], atol=1e-5)
        np.testing.assert_allclose(V2[b2], V2[b] * [-1, 1, 1], atol=1e-5)
    # a second press adds nothing (all mirrored already) and says why
    assert bpy.ops.deformation_transfer.markers_mirror() == {'FINISHED'}
    assert len(s.markers) == n0 + 5
    # about z = 0 the tubes (z in 0..4) have no mirrors: nothing added
    s.mirror_axis = 'Z'
    s.mirror_tolerance = 0.001
    assert bpy.ops.deformation_transfer.markers_mirror() == {'FINISHED'}
    assert len(s.markers) == n0 + 5


def test_fewer_than_three_markers_need_orientation_off(scene):
    scene, src, tgt, V, V2 = scene
    s = scene.deformation_transfer
    while len(s.markers) > 2:
        s.markers.remove(len(s.markers) - 1)
    with pytest.raises(RuntimeError, match="automatic orientation off"):
        bpy.ops.deformation_transfer.fit()
    s.auto_orient = False
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}


def test_fit_writes_the_gap_map_on_both_objects(scene):
    scene, src, tgt, V, V2 = scene
    s = scene.deformation_transfer
    # an attribute of that name the artist made on the source is left alone
    own = src.data.color_attributes.new(colors.GAP_ATTRIBUTE, 'BYTE_COLOR', 'POINT')
    own.data[0].color = (0.1, 0.2, 0.3, 1.0)
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    assert "target covered" in s.fit_stats and "gaps: mean" in s.fit_stats
    kept = src.data.color_attributes[colors.GAP_ATTRIBUTE]
    assert kept.domain == 'POINT' and abs(kept.data[0].color[0] - 0.1) < 0.01
    attr = tgt.data.color_attributes.get(colors.GAP_ATTRIBUTE)
    assert attr is not None and attr.domain == 'CORNER' and len(attr.data) == len(tgt.data.loops)
    rgba = np.array([d.color[:] for d in attr.data])
    assert np.all((rgba >= 0) & (rgba <= 1))
    # same shape, other resolution: nearly every corner is close to green
    from deformation_transfer.correspondence.quality import GAP_COLORS
    assert np.mean(np.linalg.norm(rgba[:, :3] - GAP_COLORS[0], axis=1) < 0.3) > 0.9
    # clearing the correspondence removes the add-on's gap map only
    assert bpy.ops.deformation_transfer.clear_correspondence() == {'FINISHED'}
    assert colors.GAP_ATTRIBUTE not in tgt.data.color_attributes and s.fit_regions == ""
    assert colors.GAP_ATTRIBUTE in src.data.color_attributes                # the artist's own
    assert not colors.remove_gap_colors(src)


def test_mirror_refuses_edit_mode_and_changes_nothing(scene):
    scene, src, tgt, V, V2 = scene
    s = scene.deformation_transfer
    before = [(m.source_vertex, m.target_vertex) for m in s.markers]
    bpy.context.view_layer.objects.active = src
    bpy.ops.object.mode_set(mode='EDIT')
    try:
        with pytest.raises(RuntimeError, match="Edit Mode"):
            bpy.ops.deformation_transfer.markers_mirror()
    finally:
        bpy.ops.object.mode_set(mode='OBJECT')
    assert [(m.source_vertex, m.target_vertex) for m in s.markers] == before


def test_panel_shows_the_legend_and_the_worst_regions(scene):
    from deformation_transfer import panels
    from _panel_draw import draw_panel
    scene, src, tgt, V, V2 = scene
    s = scene.deformation_transfer
    assert bpy.ops.deformation_transfer.fit() == {'FINISHED'}
    s.fit_regions = "gap 0.65 % on the target near marker 3 (vertex 7)"   # as the Fit writes it
    log = draw_panel(panels.DT_PT_correspondence, bpy.context)
    texts = [kw.get("text", "") for kind, args, kw in log if kind == "label"]
    assert any("magenta" in t for t in texts) and any("red 1 %" in t for t in texts)
    assert "gap 0.65 % on the target near marker 3 (vertex 7)" in texts
    assert any(t.startswith("target covered") for t in texts)
    ops = [args[0] for kind, args, kw in log if kind == "operator"]
    props = [args[1] for kind, args, kw in log if kind == "prop"]
    assert "auto_orient" in props and "fit_settle" in props
    log = draw_panel(panels.DT_PT_markers, bpy.context)
    assert "deformation_transfer.markers_mirror" in [a[0] for k, a, kw in log if k == "operator"]
    assert ops
