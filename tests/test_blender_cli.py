"""``blender --command deformation_transfer ...`` through its handler in the bpy module:
registration, demo, farm chunks to PC2 joined == the core's transfer, --save into the file,
edit on objects of a .blend == the core's propagated edit, bad input (exit 2, one line)."""
import io
import shutil

import numpy as np
import pytest

import deformation_transfer
from deformation_transfer.frontends.headless import commands as blender_cli
from deformation_transfer.frontends.demo.pipeline import run_demo
from deformation_transfer.frontends.demo.placement import world_to_target
from deformation_transfer.fileio import read_pc2

K = 6


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli_demo")
    return run_demo(out, frames=K, size="small", png=False)


@pytest.fixture
def blend(demo, tmp_path):
    p = tmp_path / "scene.blend"
    shutil.copy(demo.paths["blend"], p)
    return str(p)


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    code = blender_cli.main(argv, stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def _pc2_frames(path):
    h = read_pc2(path)
    return getattr(h, "frames", h[0] if isinstance(h, tuple) else None), h


def test_register_adds_and_removes_the_command():
    assert not blender_cli.is_registered()
    deformation_transfer.register()
    try:
        assert blender_cli.is_registered()
    finally:
        deformation_transfer.unregister()
    assert not blender_cli.is_registered()


def test_demo_through_the_handler(tmp_path):
    code = blender_cli.execute(["demo", "--out", str(tmp_path), "--size", "small",
                                "--frames", "3", "-q"])
    assert code == 0
    assert (tmp_path / "demo.png").stat().st_size > 1000
    assert (tmp_path / "demo.blend").stat().st_size > 10000


def test_farm_chunks_join_to_the_core_transfer(demo, blend, tmp_path):
    c1, c2, joined = (str(tmp_path / n) for n in ("a.pc2", "b.pc2", "all.pc2"))
    for s, e, p in ((1, 2, c1), (3, K, c2)):
        code, _, err = _run(["transfer", "--blend", blend, "--source", "Horse", "--target", "Camel",
                             "--frame-start", str(s), "--frame-end", str(e), "--pc2", p, "-q"])
        assert code == 0, err
    code, _, err = _run(["join-pc2", "--out", joined, c2, c1, "-q"])
    assert code == 0, err
    from deformation_transfer.fileio import read_pc2
    res = read_pc2(joined)
    X = np.asarray(res.frames if hasattr(res, "frames") else res[0])
    assert X.shape == (K, demo.transferred.shape[1], 3)
    assert np.abs(X - world_to_target(demo.transferred)).max() < 1e-4


def test_transfer_save_writes_keys(demo, blend):
    import bpy
    code, _, err = _run(["transfer", "--blend", blend, "--source", "Horse", "--target", "Camel",
                         "--frame-start", "2", "--frame-end", "4", "--save", "-q"])
    assert code == 0, err
    bpy.ops.wm.open_mainfile(filepath=blend)
    keys = [kb.name for kb in bpy.data.objects["Camel"].data.shape_keys.key_blocks]
    assert keys == ["Basis", "DT 0002", "DT 0003", "DT 0004"]  # named by scene frame
    kb = bpy.data.objects["Camel"].data.shape_keys.key_blocks["DT 0003"]
    co = np.empty(len(kb.data) * 3, np.float32)
    kb.data.foreach_get("co", co)
    assert np.abs(co.reshape(-1, 3) - world_to_target(demo.transferred[2])).max() < 1e-4


def test_edit_on_blend_objects_matches_the_core(demo, blend, tmp_path):
    pc2 = str(tmp_path / "edit.pc2")
    x = demo.edit_frame + 1
    code, _, err = _run(["edit", "--blend", blend, "--source", "Camel", "--target", "Camel Edit 2",
                         "--edit", f"{x}=Camel Sculpt (frame {x})", "--pc2", pc2, "--save", "-q"])
    assert code == 0, err
    res = read_pc2(pc2)
    X = np.asarray(res.frames if hasattr(res, "frames") else res[0])
    assert np.abs(X - world_to_target(demo.edited)).max() < 1e-4
    import bpy
    bpy.ops.wm.open_mainfile(filepath=blend)
    new = bpy.data.objects["Camel Edit 2"]
    assert new.data.shape_keys is None and not new.modifiers   # plain mesh, never deformed twice


@pytest.mark.parametrize("argv", [
    ["transfer", "--blend", "/nonexistent.blend", "--source", "Horse", "--target", "Camel", "--save"],
    ["transfer", "--blend", "{blend}", "--source", "Horse", "--target", "Nope", "--save"],
    ["transfer", "--blend", "{blend}", "--source", "Horse", "--target", "Camel"],
    ["transfer", "--blend", "{blend}", "--source", "Horse", "--target", "Camel", "--save",
     "--frame-start", "5", "--frame-end", "2"],
    ["transfer", "--blend", "{blend}", "--source", "Horse Rig", "--target", "Camel", "--save"],
    ["transfer", "--blend", "{blend}", "--source", "Horse", "--target", "Camel", "--pc2", "{tmp}"],
    ["edit", "--blend", "{blend}", "--source", "Camel", "--target", "E", "--edit", "3", "--save"],
    ["edit", "--blend", "{blend}", "--source", "Camel", "--target", "E", "--edit", "3=Horse", "--save"],
    ["demo", "--blend", "{blend}", "--source", "Horse", "--target", "Camel"],
    ["correspond", "--blend", "{blend}", "--source", "Horse", "--target", "Camel",
     "--markers", "/nonexistent.txt", "--save"],
    ["transfer", "--source", "missing.obj", "--target", "missing.obj", "--correspondence",
     "identity", "--out", "{tmp}", "p.obj"],
])
def test_bad_input_exits_2_with_one_line(argv, blend, tmp_path):
    before = open(blend, "rb").read()
    argv = [a.format(blend=blend, tmp=tmp_path) for a in argv] + ["-q"]
    code, _, err = _run(argv)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "error:" in lines[0], (code, err)
    assert open(blend, "rb").read() == before


def test_edit_streams_in_batches(demo, blend, tmp_path, monkeypatch, frame_readers):
    """Headless edit reads, propagates and writes the point cache batch by batch (issue 10 case 5):
    batches of 3 frames give the same cache as one batch, and shape-key output above the frame
    limit is refused before any frame is read."""
    from deformation_transfer.blender import editing as bed
    from deformation_transfer.blender import safety
    x = demo.edit_frame + 1
    args = ["edit", "--blend", blend, "--source", "Camel", "--target", "Camel Edit B",
            "--edit", f"{x}=Camel Sculpt (frame {x})", "-q"]
    whole, small = str(tmp_path / "whole.pc2"), str(tmp_path / "small.pc2")
    readers = frame_readers
    code, _, err = _run(args + ["--pc2", whole])
    assert code == 0, err
    n_whole, readers[:] = len(readers), []
    monkeypatch.setattr(bed, "BATCH_FRAMES", 3)
    code, _, err = _run(args + ["--pc2", small])
    assert code == 0, err
    # one reader for all the batches (a large skinned source would redo its weights read and
    # check per reader): as many as with one batch
    assert n_whole >= 1 and len(readers) == n_whole, (n_whole, readers)
    a, b = np.asarray(read_pc2(whole)[0]), np.asarray(read_pc2(small)[0])
    assert a.shape == b.shape and a.shape[0] > 3
    assert np.abs(a - b).max() <= 1e-6 * float(np.ptp(a, axis=(0, 1)).max())
    monkeypatch.setattr(safety, "MAX_SHAPE_KEY_FRAMES", 2)
    code, _, err = _run(args + ["--save"])
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "point cache" in lines[0].lower(), err
