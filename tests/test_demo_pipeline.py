"""The demo at reduced size: numbers (edit reproduced, coverage), the PNG decoded by hand with
zlib and not blank, and demo.blend reopened through bpy with the expected objects, keys,
markers and a valid stored correspondence; the CLI plug-in's bad input."""
import io
import json
import struct
import zlib

import numpy as np
import pytest

import deformation_transfer
from deformation_transfer.frontends import cli
from deformation_transfer.frontends.demo.pipeline import run_demo, world_to_target

K = 6


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return run_demo(out, frames=K, size="small"), out


def _decode_png_by_hand(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, w, h = 8, b"", None, None
    while pos < len(data):
        n, tag = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if tag == b"IHDR":
            w, h, depth, ctype = struct.unpack(">IIBB", body[:10])
            assert (depth, ctype) == (8, 2)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    assert np.all(raw[:, 0] == 0)  # the writer uses filter 0 on every row
    return raw[:, 1:].reshape(h, w, 3)


def test_demo_numbers(demo):
    r, _ = demo
    st = r.stats
    assert st["frames"] == K and st["markers"] >= 40
    assert st["target_vertices"] != st["source_vertices"]
    assert st["coverage"]["target_paired_fraction"] > 0.95
    assert r.transferred.shape == (K, st["target_vertices"], 3)
    assert np.isfinite(r.transferred).all() and np.isfinite(r.edited).all()
    # posed-mode edit: the sculpted frame comes back, the bump is in every frame (4 % of diag)
    assert st["edit_frame_error_relative"] < 1e-6
    apex = np.array(st["edit_apex_offset_relative"])
    assert np.all(np.abs(apex - 0.04) < 0.004), apex
    assert set(r.timings) >= {"build", "correspondence", "transfer", "edit", "render", "blend"}


def test_demo_png_not_blank(demo):
    r, _ = demo
    img = _decode_png_by_hand(r.paths["png"]).astype(np.float64)
    assert img.shape[0] > 200 and img.shape[1] > 300
    assert img.var() > 100.0
    # the three animation rows all hold coloured (non-grey) pixels: the creatures
    sat = img.max(-1) - img.min(-1)
    rows = np.array_split(sat, 4, axis=0)
    assert all((row > 30).mean() > 0.02 for row in rows)


def test_demo_blend_reopens(demo):
    import bpy

    from deformation_transfer.blender import pipeline
    r, _ = demo
    bpy.ops.wm.open_mainfile(filepath=r.paths["blend"])
    ob = bpy.data.objects
    assert {"Horse", "Horse Rig", "Camel", "Camel Edited"} <= set(ob.keys())
    assert ob["Horse Rig"].type == 'ARMATURE' and ob["Horse Rig"].animation_data.action is not None
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, K)
    for name, frames in (("Camel", r.transferred), ("Camel Edited", r.edited)):
        keys = [kb.name for kb in ob[name].data.shape_keys.key_blocks]
        assert keys == ["Basis"] + [f"DT {i:04d}" for i in range(1, K + 1)]
        # playback shows the right frame (evaluated mesh, local space)
        for f in (1, K):
            scene.frame_set(f)
            dg = bpy.context.evaluated_depsgraph_get()
            me = ob[name].evaluated_get(dg).to_mesh()
            co = np.empty(len(me.vertices) * 3, np.float32)
            me.vertices.foreach_get("co", co)
            ob[name].evaluated_get(dg).to_mesh_clear()
            assert np.abs(co.reshape(-1, 3) - world_to_target(frames[f - 1])).max() < 1e-4
    # the source plays its walk through the armature: frame K differs from frame 1
    def horse(f):
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        me = ob["Horse"].evaluated_get(dg).to_mesh()
        co = np.array([v.co[:] for v in me.vertices])
        ob["Horse"].evaluated_get(dg).to_mesh_clear()
        return co
    assert np.abs(horse(K) - horse(1)).max() > 0.05
    deformation_transfer.register()
    try:
        st = scene.deformation_transfer
        assert st.source == ob["Horse"] and st.target == ob["Camel"]
        assert len(st.markers) == r.stats["markers"]
        state, why = pipeline.correspondence_status(scene)
        assert state == 'OK', why
    finally:
        deformation_transfer.unregister()


def test_demo_cli_bad_input(tmp_path):
    for argv in (["demo", "--frames", "1", "--out", str(tmp_path / "x")],
                 ["demo", "--size", "huge"],
                 ["demo", "--out", __file__]):
        err = io.StringIO()
        assert cli.main(argv, stdout=io.StringIO(), stderr=err) == 2
        lines = err.getvalue().strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("deformation-transfer: error:"), lines
    assert not (tmp_path / "x").exists()


def test_demo_cli_json_no_blend(tmp_path):
    out = io.StringIO()
    code = cli.main(["demo", "--size", "small", "--frames", "3", "--no-blend", "--json", "-q",
                     "--out", str(tmp_path)], stdout=out, stderr=io.StringIO())
    assert code == 0
    res = json.loads(out.getvalue())
    assert res["command"] == "demo" and list(res["paths"]) == ["png"]
    assert (tmp_path / "demo.png").is_file() and not (tmp_path / "demo.blend").exists()
    assert res["timings"]["correspondence"] > 0
