"""Import Markers takes a path, never marker text (issue 10 case 4), headless through bpy."""
import os

import pytest

bpy = pytest.importorskip("bpy")
import _blender_scene as S  # noqa: E402

import deformation_transfer  # noqa: E402


pytestmark = pytest.mark.usefixtures("registered")  # the add-on, for the whole module (conftest)


@pytest.fixture
def two_tubes():
    S.reset()
    V, faces = S.tube(8, 10)
    src = S.mesh_object("Src", V, faces)
    V2, f2 = S.tube(12, 15)
    tgt = S.mesh_object("Tgt", V2, f2, location=(3, 0, 0))
    s = bpy.context.scene.deformation_transfer
    s.source, s.target = src, tgt
    for a, b in ((0, 0), (5, 17), (30, 60)):
        assert bpy.ops.deformation_transfer.marker_add_pair(source_vertex=a, target_vertex=b) == {'FINISHED'}
    yield s
    S.reset()


def _pairs(s):
    return [(m.source_vertex, m.target_vertex) for m in s.markers]


@pytest.mark.parametrize("name", ["12 40", "3, 4"])
def test_import_of_a_missing_path_that_looks_like_numbers_changes_nothing(two_tubes, tmp_path,
                                                                         monkeypatch, name):
    s = two_tubes
    before = _pairs(s), s.active_marker
    monkeypatch.chdir(tmp_path)                      # the relative name resolves to nothing here
    assert not os.path.exists(name)
    for append in (False, True):
        with pytest.raises(RuntimeError, match="does not exist"):
            bpy.ops.deformation_transfer.markers_import(filepath=name, append=append)
        assert (_pairs(s), s.active_marker) == before
    (tmp_path / name).write_text("7 8\n")            # the same name as a real file is read
    assert bpy.ops.deformation_transfer.markers_import(filepath=str(tmp_path / name)) == {'FINISHED'}
    assert _pairs(s) == [(7, 8)]
