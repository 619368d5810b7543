"""Blender I/O layer (blender/geometry, shapekeys, pointcache) through the bpy module."""
import os
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
sys.path.insert(0, os.path.dirname(__file__))
import _blender_scene as S  # noqa: E402

from deformation_transfer.blender import geometry, pointcache, shapekeys  # noqa: E402
from deformation_transfer.blender.errors import BlenderInputError  # noqa: E402


@pytest.fixture
def scene():
    S.reset()
    yield bpy.context.scene
    S.reset()


def test_read_frames_world_space_matches_independent_evaluation(scene):
    V, faces = S.tube()
    obj = S.mesh_object("Src", V, faces, location=(1, 2, 3), rotation=(0.3, 0.2, 0.1), scale=(1, 2, 1))
    S.bend_rig(obj, frames=(1, 5))
    frames = geometry.read_frames(scene, obj, range(1, 6))
    assert frames.shape == (5, len(V), 3)
    for i, f in enumerate(range(1, 6)):
        np.testing.assert_allclose(frames[i], S.evaluated_world(obj, f), atol=1e-5)
    # it really moves and the frame is restored
    assert np.abs(frames[-1] - frames[0]).max() > 0.5
    scene.frame_set(3)
    geometry.read_frames(scene, obj, [1, 5])
    assert scene.frame_current == 3
    # rest pose = the mesh through matrix_world
    Vr, F = geometry.read_rest(obj)
    M = np.array(obj.matrix_world)
    np.testing.assert_allclose(Vr, V @ M[:3, :3].T + M[:3, 3], atol=1e-5)
    assert F.shape == (2 * 9 * 8 + 16, 3) and F.max() == len(V) - 1


def test_vertex_count_change_is_a_clear_error(scene):
    V, faces = S.tube()
    obj = S.mesh_object("Src", V, faces)
    obj.modifiers.new("Sub", 'SUBSURF')
    with pytest.raises(BlenderInputError, match="vertex count"):
        geometry.read_frames(scene, obj, [1, 2])


def test_shape_keys_play_back_and_rerun_replaces_only_dt_keys(scene):
    V, faces = S.tube()
    obj = S.mesh_object("Tgt", V, faces, location=(0, 1, 0))
    # the artist's own shape key with its own animation
    obj.shape_key_add(name="Basis", from_mix=False)
    smile = obj.shape_key_add(name="Smile", from_mix=False)
    smile.data.foreach_set("co", (V + [0, 0, 0.1]).astype(np.float32).ravel())
    smile.value = 0.0
    smile.keyframe_insert("value", frame=100)
    rng = np.random.default_rng(0)
    k = 5
    data = V[None] + rng.normal(scale=0.1, size=(k, len(V), 3))
    fr = list(range(3, 3 + k))
    names = shapekeys.write_shape_keys(obj, data, fr)
    assert names == [f"DT {f:04d}" for f in fr]  # named by scene frame (issue 10, case 12)
    for i, f in enumerate(fr):
        np.testing.assert_allclose(S.evaluated_local(obj, f), data[i], atol=1e-5)
    key = obj.data.shape_keys
    # the other key and its animation are untouched
    assert "Smile" in key.key_blocks
    np.testing.assert_allclose(np.array([p.co[:] for p in key.key_blocks["Smile"].data]), V + [0, 0, 0.1], atol=1e-6)

    def fcurve_paths():
        return sorted(fc.data_path for fc in _fcurves(key))
    assert 'key_blocks["Smile"].value' in fcurve_paths()
    assert len(fcurve_paths()) == k + 1
    # re-run with fewer frames replaces the previous keys
    data2 = data[:3] * 1.5
    shapekeys.write_shape_keys(obj, data2, [10, 11, 12])
    assert len(shapekeys.transfer_keys(obj)) == 3
    assert len(key.key_blocks) == 2 + 3
    assert len(fcurve_paths()) == 3 + 1
    for i, f in enumerate([10, 11, 12]):
        np.testing.assert_allclose(S.evaluated_local(obj, f), data2[i], atol=1e-5)
    # constant interpolation keys: 0 on the neighbours, 1 on its own frame
    fc = [c for c in _fcurves(key) if c.data_path == 'key_blocks["DT 0011"].value'][0]
    assert [tuple(p.co) for p in fc.keyframe_points] == [(10, 0), (11, 1), (12, 0)]
    assert {p.interpolation for p in fc.keyframe_points} == {'CONSTANT'}
    # outside the range the nearest transferred pose is held (as the point cache does)
    np.testing.assert_allclose(S.evaluated_local(obj, 2), data2[0], atol=1e-5)
    np.testing.assert_allclose(S.evaluated_local(obj, 40), data2[-1], atol=1e-5)


def _fcurves(key):
    from deformation_transfer.blender import animation
    return list(animation.fcurve_collection(key, 'KEY', create=False).fcurves)


def test_shape_keys_on_mesh_without_keys_and_bad_data(scene):
    V, faces = S.tube()
    obj = S.mesh_object("Tgt", V, faces)
    with pytest.raises(BlenderInputError):
        shapekeys.write_shape_keys(obj, np.zeros((2, 3, 3)), [1, 2])
    with pytest.raises(BlenderInputError):
        shapekeys.write_shape_keys(obj, np.full((1, len(V), 3), np.nan), [1])
    assert obj.data.shape_keys is None
    shapekeys.write_shape_keys(obj, V[None] * 2, [4])
    assert [kb.name for kb in obj.data.shape_keys.key_blocks] == ["Basis", "DT 0004"]
    np.testing.assert_allclose(S.evaluated_local(obj, 4), V * 2, atol=1e-5)
    np.testing.assert_allclose(S.evaluated_local(obj, 6), V * 2, atol=1e-5)  # a single frame is held


def test_pc2_round_trip_and_mesh_cache_playback(scene, tmp_path):
    V, faces = S.tube()
    obj = S.mesh_object("Tgt", V, faces, rotation=(0.5, 0, 0))
    rng = np.random.default_rng(1)
    data = V[None] + rng.normal(scale=0.2, size=(4, len(V), 3))
    path = str(tmp_path / "out.pc2")
    pointcache.write_pc2(path, data, start_frame=7)
    back, start, rate = pointcache.read_pc2(path)
    np.testing.assert_allclose(back, data, atol=1e-6)
    assert (start, rate) == (7, 1)
    assert os.path.getsize(path) == 32 + data.size * 4
    pointcache.setup_mesh_cache(obj, path, 7)
    for i in range(4):
        np.testing.assert_allclose(S.evaluated_local(obj, 7 + i), data[i], atol=1e-5)
    assert obj.data.shape_keys is None


# ------------------------------------------------------------------ issue 14: reading and writing at scale
def test_affine_into_equals_the_whole_array_transform_in_every_case():
    """Block-wise transform (several blocks, a partial last one) = ``apply_matrix`` (float64 out, a
    shift subtracted) and = ``apply_matrix(...).astype(float32)`` bit for bit (float32 out)."""
    rng = np.random.default_rng(3)
    n = 2 * geometry.AFFINE_ROWS + 5
    P = rng.standard_normal((n, 3)).astype(np.float32)
    for linear in (True, False):
        for moved in (True, False):
            M = np.eye(4)
            if linear:
                M[:3, :3] = rng.standard_normal((3, 3))
            if moved:
                M[:3, 3] = rng.standard_normal(3)
            shift = rng.standard_normal(3)
            out = geometry.affine_into(M, P, np.empty((n, 3)), shift)
            ref = P.astype(np.float64) @ M[:3, :3].T + M[:3, 3] - shift
            assert np.abs(out - ref).max() <= 1e-13 * np.abs(ref).max()
            M[:3, 3] = 0.0
            o32 = geometry.affine_into(M, P, np.empty((n, 3), np.float32))
            assert np.array_equal(o32, geometry.apply_matrix(M, P).astype(np.float32))


def test_checksums_are_bit_identical_to_the_marks_written_before():
    """The workspace checksum gives exactly the float64 sums of the formula marks in saved files
    were made with, whatever the size (one workspace reused for keys of that size)."""
    from deformation_transfer.blender import safety
    rng = np.random.default_rng(4)
    for n in (0, 1, 7, 129, 8193, 66066):
        c = (rng.standard_normal(n) * 10 + 3).astype(np.float32)
        c64 = c.astype(np.float64)
        want = [float(c64.sum()), float((c64 * np.arange(1, n + 1, dtype=np.float64)).sum() / max(n, 1))]
        work = safety.ChecksumWork(n)
        assert safety.float32_checksum(c, work) == want
        assert safety.float32_checksum(c, work) == want  # reused
        assert safety.float32_checksum(c) == want


def test_digest_is_its_integer_sums_whatever_the_blocks(monkeypatch):
    """The shape-key mark's digest equals its definition computed from the bytes in Python
    integers, for even and odd counts, with blocks of 1, 3 or 5 words as with the default."""
    from deformation_transfer.blender import safety
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 7, 129, 8193, 66067):
        c = (rng.standard_normal(n) * 10 + 3).astype(np.float32)
        want = _reference_digest(c)
        got = safety.coordinate_digest(c)
        assert got == want and 0 <= got < 2 ** 53 and got == int(got)
        for words in (1, 3, 5):
            if n > 9000 and words < 5:
                continue
            monkeypatch.setattr(safety, "DIGEST_WORDS", words)
            assert safety.coordinate_digest(c) == want
        monkeypatch.undo()
        assert safety.coordinate_digest(c.reshape(-1, 1)) == want  # (any shape: the values in order)
        assert safety.coordinate_mark(c)[1] == want and np.isnan(safety.coordinate_mark(c)[0])
    assert safety.coordinate_digest(np.zeros(0, np.float32)) == _reference_digest(np.zeros(0, np.float32))


def _reference_digest(co):
    """The digest by its definition, in Python integers from the bytes (independent of numpy's
    arithmetic and of the blocks): 64-bit little-endian words (an odd last float padded with
    zeros), s1 = sum v_j, s2 = sum (j + 1) v_j mod 2**64, splitmix64-mixed with the count."""
    c = np.asarray(co, dtype="<f4").ravel()
    raw = c.tobytes() + b"\0" * (-(c.size * 4) % 8)
    words = [int.from_bytes(raw[i:i + 8], "little") for i in range(0, len(raw), 8)]
    m = (1 << 64) - 1
    s1 = sum(words) & m
    s2 = sum((j + 1) * v for j, v in enumerate(words)) & m

    def mix(z):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
        return z ^ (z >> 31)
    return float(mix(s1 ^ mix(s2 ^ mix(c.size))) >> 11)


def test_digest_notices_one_bit_one_ulp_and_a_swap():
    """Any change of one coordinate (one bit, one float32 step up or down) and any swap of two
    different coordinates gives another digest."""
    from deformation_transfer.blender import safety
    rng = np.random.default_rng(6)
    c = (rng.standard_normal(3 * 1001) * 5).astype(np.float32)
    d = safety.coordinate_digest(c)
    seen = {d}
    for _ in range(300):
        i, j = rng.integers(len(c), size=2)
        e = c.copy()
        e.view(np.uint32)[i] ^= np.uint32(1) << np.uint32(rng.integers(32))
        seen.add(safety.coordinate_digest(e))
        for step in (np.inf, -np.inf):
            e = c.copy()
            e[i] = np.nextafter(e[i], np.float32(step))
            seen.add(safety.coordinate_digest(e))
        if c[i] != c[j]:
            e = c.copy()
            e[i], e[j] = c[j], c[i]
            seen.add(safety.coordinate_digest(e))
    assert len(seen) >= 1 + 300 * 3 and d in seen  # (every change its own digest: no collision either)


def _key_co(kb):
    co = np.empty(len(kb.data) * 3, np.float32)
    kb.data.foreach_get("co", co)
    return co


def test_marks_of_earlier_releases_still_verify_and_are_renewed(scene):
    """A file saved by the previous release ([sum, weighted mean] marks): its unchanged keys are
    the add-on's and are replaced, a sculpted one stays the user's; the new marks are [nan, digest],
    which the previous release's own comparison never takes for its checksum."""
    from deformation_transfer.blender import safety
    V, faces = S.tube()
    obj = S.mesh_object("Tgt", V, faces)
    rng = np.random.default_rng(7)
    data = V[None] + rng.normal(scale=0.1, size=(4, len(V), 3))
    shapekeys.write_shape_keys(obj, data, [1, 2, 3, 4])
    key = obj.data.shape_keys
    old = {}
    for kb in key.key_blocks[1:]:  # the marks as the previous release wrote them
        c = _key_co(kb).astype(np.float64)
        old[kb.name] = [float(c.sum()), float((c * np.arange(1, len(c) + 1)).sum() / len(c))]
    key[safety.KEYS_PROP] = old
    assert [kb.name for kb in shapekeys.transfer_keys(obj)] == ["DT 0001", "DT 0002", "DT 0003", "DT 0004"]
    sculpted = key.key_blocks["DT 0003"]
    sculpted.data.foreach_set("co", _key_co(sculpted) + np.float32(1e-3))
    assert [kb.name for kb in shapekeys.transfer_keys(obj)] == ["DT 0001", "DT 0002", "DT 0004"]
    kept = _key_co(sculpted)
    data2 = data * 1.1
    names = shapekeys.write_shape_keys(obj, data2, [1, 2, 3, 4], warnings=(w := []))
    assert names[2] != "DT 0003" and w and "did not make" in w[0]
    assert np.array_equal(_key_co(key.key_blocks["DT 0003"]), kept)  # the user's now: untouched
    table = {k: [float(x) for x in v] for k, v in key[safety.KEYS_PROP].items()}
    assert set(names) <= set(table)  # ("DT 0003" keeps its stale old mark: it never verifies again)
    for i, name in enumerate(names):
        co = _key_co(key.key_blocks[name])
        np.testing.assert_array_equal(co, data2[i].astype(np.float32).ravel())
        assert np.isnan(table[name][0]) and table[name][1] == safety.coordinate_digest(co)
        # the previous release's comparison (np.allclose with its checksum) never matches a new mark
        assert not np.allclose(safety.float32_checksum(co), table[name], rtol=1e-12, atol=1e-12)
    assert sorted(kb.name for kb in shapekeys.transfer_keys(obj)) == sorted(names) and "DT 0003" not in names


def test_rerun_rewrites_its_keys_in_place_as_new_keys(scene):
    """A re-run over overlapping frames rewrites the add-on's keys of the frames it writes again in
    place (the same key blocks), with every setting of a new key (what a user changed on them
    without touching the coordinates is reset, as removing and adding them did), removes the
    others and adds the missing ones; playback shows the new frames."""
    V, faces = S.tube()
    obj = S.mesh_object("Tgt", V, faces)
    obj.vertex_groups.new(name="Grp")
    rng = np.random.default_rng(8)
    data = V[None] + rng.normal(scale=0.1, size=(4, len(V), 3))
    shapekeys.write_shape_keys(obj, data, [1, 2, 3, 4])
    key = obj.data.shape_keys
    fresh = obj.shape_key_add(name="Fresh", from_mix=False)  # what a new key has
    settings = ("relative_key", "vertex_group", "slider_min", "slider_max", "interpolation", "mute", "lock_shape")
    want = {p: getattr(fresh, p) for p in settings}
    ptr = {kb.name: kb.as_pointer() for kb in key.key_blocks}
    kb = key.key_blocks["DT 0003"]
    kb.slider_max, kb.slider_min = 5.0, 3.0
    kb.vertex_group, kb.interpolation, kb.mute, kb.lock_shape = "Grp", 'KEY_CARDINAL', True, True
    kb.relative_key = fresh
    assert len(shapekeys.transfer_keys(obj)) == 4  # (settings are not coordinates: still the add-on's)
    data2 = V[None] + rng.normal(scale=0.1, size=(4, len(V), 3))
    names = shapekeys.write_shape_keys(obj, data2, [2, 3, 4, 5])
    assert names == ["DT 0002", "DT 0003", "DT 0004", "DT 0005"]
    assert "DT 0001" not in key.key_blocks and "Fresh" in key.key_blocks
    for name in ("DT 0002", "DT 0003", "DT 0004"):
        assert key.key_blocks[name].as_pointer() == ptr[name]  # rewritten in place
    for name in names:
        kb = key.key_blocks[name]
        assert {p: getattr(kb, p) for p in settings} == {**want, "relative_key": key.reference_key}
        assert kb.value == 0.0
    for i, f in enumerate([2, 3, 4, 5]):
        np.testing.assert_allclose(S.evaluated_local(obj, f), data2[i], atol=1e-5)
    paths = sorted(fc.data_path for fc in _fcurves(key))
    assert paths == [f'key_blocks["{n}"].value' for n in names]


def test_writer_lets_each_frame_of_a_list_go_and_refuses_bad_lists_first(scene):
    """Frames given as a list (``FrameSink.take_frames``) are written like an array and the list is
    emptied; a list with a non-finite value or a wrong shape anywhere changes nothing."""
    V, faces = S.tube()
    obj = S.mesh_object("Tgt", V, faces)
    rng = np.random.default_rng(9)
    data = (V[None] + rng.normal(scale=0.1, size=(3, len(V), 3))).astype(np.float32)
    shapekeys.write_shape_keys(obj, data * 2, [1, 2, 3])
    key = obj.data.shape_keys
    before = {kb.name: _key_co(kb) for kb in key.key_blocks}
    for bad in ([data[0], data[1], np.full_like(data[2], np.nan)], [data[0], data[1][:-1], data[2]]):
        with pytest.raises(BlenderInputError):
            shapekeys.write_shape_keys(obj, list(bad), [1, 2, 3])
        assert {kb.name: _key_co(kb).tolist() for kb in key.key_blocks} == {k: v.tolist() for k, v in before.items()}
    frames = [f.copy() for f in data]
    names = shapekeys.write_shape_keys(obj, frames, [1, 2, 3])
    assert frames == [] and names == ["DT 0001", "DT 0002", "DT 0003"]
    for i, name in enumerate(names):
        np.testing.assert_array_equal(_key_co(key.key_blocks[name]), data[i].ravel())
    sink = pointcache.FrameSink(None, 3, len(V), 1)
    with sink:
        sink.write(data[:2].astype(np.float64))
        sink.write(data[2:].astype(np.float64))
    got = sink.take_frames()
    assert sink.take_frames() == [] and len(got) == 3 and all(g.dtype == np.float32 for g in got)
    assert np.array_equal(np.stack(got), data)


def test_batches_are_bounded_by_bytes_and_keep_the_solver_batches_full():
    from deformation_transfer.blender import pipeline
    from deformation_transfer.solver.transfer import FRAME_BATCH
    assert pipeline.batch_frames(8_000, 22_000, 48) == 48
    assert pipeline.batch_frames(8_000, 22_000, 500) == pipeline.BATCH_FRAMES
    k = pipeline.batch_frames(700_000, 700_000, 48)
    assert k % FRAME_BATCH == 0 and 0 < k * 24 * 1_400_000 <= pipeline.BATCH_BYTES
    assert pipeline.batch_frames(20_000_000, 20_000_000, 48) == 1


@pytest.mark.usefixtures("registered")  # the add-on (conftest)
def test_evaluated_read_equals_to_mesh_and_the_job_reads_batches_into_one_buffer(scene, monkeypatch):
    """The position attribute of the evaluated mesh is what ``to_mesh()`` gives (armature + shape
    key); a transfer in 2-frame batches (one reused buffer, one reader scene for all the batches)
    writes the same keys as one batch, and the frames a batch reads are the frames of its own range;
    the reader scene is gone after the job and after a cancel during the solve."""
    from deformation_transfer.blender import jobs, pipeline, reading
    V, faces = S.tube()
    src = S.mesh_object("Src", V, faces, location=(1, 2, 3), rotation=(0.3, 0.2, 0.1), scale=(1, 2, 1))
    S.bend_rig(src, frames=(1, 7))
    S.animated_shape_key(src, "Puff", V * [1.2, 1.2, 1], keys=((1, 0.0), (7, 1.0)))
    for f in (1, 4, 7):
        np.testing.assert_allclose(geometry.read_frames(scene, src, [f])[0], S.evaluated_world(src, f),
                                   atol=1e-5)
    tgt = S.mesh_object("Tgt", V, faces, location=(-3, 0, 1), rotation=(0, 0, 0.7), scale=(2, 2, 2))
    s = scene.deformation_transfer
    s.source, s.target, s.output = src, tgt, 'SHAPE_KEYS'
    s.use_scene_range, s.frame_start, s.frame_end = False, 1, 7
    jobs.run_sync(pipeline.identity_job(scene))
    whole = jobs.run_sync(pipeline.transfer_job(scene))
    whole_local = pipeline.local_frames(whole, tgt)  # (read back from the keys before they are replaced)
    seen = []
    real = jobs.read_frames_stepwise

    def spy(*a, **k):
        X = yield from real(*a, **k)
        seen.append((list(a[3]), X.copy()))
        return X
    monkeypatch.setattr(pipeline, "read_frames_stepwise", spy)
    monkeypatch.setattr(pipeline, "BATCH_BYTES", 2 * 24 * 2 * len(V) + 1)
    made = []
    real_reader = reading.reader_scene

    def counting_reader(*a, **k):
        made.append(a[1].name)
        return real_reader(*a, **k)
    monkeypatch.setattr(reading, "reader_scene", counting_reader)
    parts = jobs.run_sync(pipeline.transfer_job(scene))
    assert [f for f, _ in seen] == [[1, 2], [3, 4], [5, 6], [7]]
    assert made == ["Src"] and reading.READER_SCENE not in bpy.data.scenes  # one reader for 4 batches
    gen = pipeline.transfer_job(scene)
    item = next(gen)
    while not isinstance(item, jobs.Work):
        item = gen.send(None)
    item = gen.send(item.fn(jobs.Progress()))  # factored: the next Work is the first batch's solve
    assert isinstance(item, jobs.Work) and reading.READER_SCENE in bpy.data.scenes
    gen.close()  # a cancel while solving
    assert reading.READER_SCENE not in bpy.data.scenes and len(made) == 2
    origin = np.array(tgt.matrix_world)[:3, 3]
    for frames, X in seen:
        for f, x in zip(frames, X):
            np.testing.assert_allclose(x, S.evaluated_world(src, f) - origin, atol=1e-5)
    diag = np.linalg.norm(np.ptp(V, axis=0))
    parts_local = pipeline.local_frames(parts, tgt)
    assert parts["keys"] == [f"DT {f:04d}" for f in range(1, 8)] and parts_local.shape == (7, len(V), 3)
    assert np.abs(parts_local - whole_local).max() <= 1e-6 * diag
    keys = [k for k in tgt.data.shape_keys.key_blocks if k.name.startswith("DT ")]
    assert len(keys) == 7
    got = np.empty(len(V) * 3, np.float32)
    keys[3].data.foreach_get("co", got)
    assert np.array_equal(got.reshape(-1, 3), parts_local[3])
    for f in (1, 4, 7):  # what Blender plays on frame f is the frame's key
        np.testing.assert_allclose(S.evaluated_local(tgt, f), parts_local[f - 1], atol=1e-5)
    world = pipeline.world_frames(parts, tgt)
    M = np.array(tgt.matrix_world)
    np.testing.assert_allclose(world, parts_local.astype(np.float64) @ M[:3, :3].T + M[:3, 3])
