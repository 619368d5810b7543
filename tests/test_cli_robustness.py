"""Issue 10 ("never lose the artist's work"), command-line / file / core cases 4, 5, 7, 8, 9.

Every bad input goes through ``cli.main``: exit 2, exactly one stderr line
``deformation-transfer: error: ...``, nothing written, old files intact, and -- where the check
can be made before the work -- no fitting or solving started.
"""
import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import tracemalloc
import zipfile

import numpy as np
import pytest

from deformation_transfer.frontends import cli
from deformation_transfer.correspondence import Correspondence, CorrespondenceFileError
from deformation_transfer.fileio import read_pc2, write_markers, write_obj


def _grid(nx, ny, z=0.0):
    """A wavy open grid (quads): (V (n,3), quads (q,4))."""
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), z + 0.1 * np.sin(3 * x.ravel()) * y.ravel()], 1)
    idx = np.arange(nx * ny).reshape(nx, ny)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
    return V, quads.reshape(-1, 4)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """Valid inputs in base/: src.obj, tgt.obj, markers.txt, p0/p1.obj, corr.npz."""
    d = tmp_path_factory.mktemp("robust") / "in"
    d.mkdir()
    Vs, Qs = _grid(6, 5)
    Vt, Qt = _grid(8, 7)
    write_obj(d / "src.obj", Vs, Qs)
    write_obj(d / "tgt.obj", 1.5 * Vt + 0.2, Qt)
    write_markers(d / "markers.txt", np.stack([[0, 4, 25, 29, 12], [0, 6, 49, 55, 24]], 1))
    for k in range(2):
        X = Vs.copy()
        X[:, 2] += 0.2 * k * X[:, 0]
        write_obj(d / f"p{k}.obj", X, Qs)
    assert cli.main(["correspond", "--source", str(d / "src.obj"), "--target", str(d / "tgt.obj"),
                     "--markers", str(d / "markers.txt"), "--out", str(d / "corr.npz"), "-q"]) == 0
    return d


@pytest.fixture
def case(base, tmp_path):
    """A fresh copy of the inputs: (root, root/in)."""
    shutil.copytree(base, tmp_path / "in")
    return tmp_path, tmp_path / "in"


def _tree(root):
    """{relative path: bytes} of every file under root, plus the directories."""
    out = {}
    for r, ds, fs in os.walk(root):
        for name in ds:
            out[os.path.relpath(os.path.join(r, name), root) + "/"] = None
        for name in fs:
            p = os.path.join(r, name)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = fh.read()
    return out


def _expect_error(root, argv, capsys, match, quiet=True):
    """Run the CLI; exit 2, one error line containing ``match``, nothing under root changed.
    Returns the stderr text."""
    before = _tree(root)
    code = cli.main([str(a) for a in argv] + (["--quiet"] if quiet else []))
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert out == ""
    lines = err.splitlines()
    errors = [ln for ln in lines if ln.startswith("deformation-transfer: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], err
    if quiet:
        assert len(lines) == 1, err
    assert match in errors[0], err
    assert _tree(root) == before, "a failed run must write nothing and keep old files"
    return err


def _transfer(d, *poses, corr=None, out=None, extra=()):
    argv = ["transfer", "--source", d / "src.obj", "--target", d / "tgt.obj",
            "--correspondence", corr or (d / "corr.npz")]
    if out is not False:
        argv += ["--out", out or (d.parent / "out")]
    return argv + list(extra) + list(poses or [d / "p0.obj", d / "p1.obj"])


@pytest.fixture
def no_solve(monkeypatch):
    """Any fit, factorization or transfer solve fails the test (checks come before the work)."""
    from deformation_transfer import correspondence, solver

    def forbidden(*a, **k):
        raise AssertionError("the work started before the inputs/outputs were checked")
    monkeypatch.setattr(solver, "TransferSolver", forbidden)
    monkeypatch.setattr(correspondence, "fit_correspondence", forbidden)


# ============================================================================ case 4: a path is a path

def test_markers_option_is_a_path_even_when_it_looks_like_marker_text(case, capsys, monkeypatch):
    root, d = case
    monkeypatch.chdir(root)
    for text in ("12 40", "0 0\n4 6\n25 49"):
        _expect_error(root, ["correspond", "--source", d / "src.obj", "--target", d / "tgt.obj",
                             "--markers", text, "--out", root / "c.npz"], capsys,
                      "does not exist")


# ============================================================================ case 7: crafted .npz

def _crafted(d, name, **changes):
    """Save the valid corr.npz's fields with ``changes`` (None deletes) as d/name."""
    with np.load(d / "corr.npz", allow_pickle=False) as z:
        fields = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            del fields[k]
        else:
            fields[k] = v
    np.savez(d / name, **fields)
    return d / name


def _stats_with(d, **kv):
    with np.load(d / "corr.npz", allow_pickle=False) as z:
        st = json.loads(str(z["stats_json"]))
    st.update(kv)
    return np.array(json.dumps(st))


def _pairs(d):
    with np.load(d / "corr.npz", allow_pickle=False) as z:
        return z["pairs"]


@pytest.mark.parametrize("what, make, match", [
    ("bool pairs", lambda d: {"pairs": _pairs(d) % 2 == 0}, "booleans"),
    ("float pairs", lambda d: {"pairs": _pairs(d).astype(np.float64)}, "floats"),
    ("complex pairs", lambda d: {"pairs": _pairs(d).astype(np.complex128)}, "complex"),
    ("empty pairs", lambda d: {"pairs": np.zeros((0, 2), np.int64)}, "no triangle pairs"),
    ("negative pair", lambda d: {"pairs": _pairs(d) - 1}, "out of range"),
    ("3-d pairs", lambda d: {"pairs": _pairs(d)[:4].reshape(2, 2, 2)}, "bad shape"),
    ("huge uint", lambda d: {"pairs": _pairs(d).astype(np.uint64) + np.uint64(2 ** 63)},
     "too large"),
    ("motion_scale 1e300", lambda d: {"stats_json": _stats_with(d, motion_scale=1e300)},
     "motion_scale"),
    ("motion_scale NaN", lambda d: {"stats_json": _stats_with(d, motion_scale=float("nan"))},
     "motion_scale nan"),
    ("motion_scale text", lambda d: {"stats_json": _stats_with(d, motion_scale="2")},
     "motion_scale '2'"),
    ("NaN fitted vertex", lambda d: {"fitted_vertices": np.full((30, 3), np.nan)}, "not finite"),
    ("float version", lambda d: {"version": np.array(1.5)}, "version"),
    ("negative marker", lambda d: {"markers": -np.ones((2, 2), np.int64)}, "marker"),
    ("short signature", lambda d: {"target_signature": np.zeros((3, 3))}, "rows"),
    ("bad hash", lambda d: {"source_triangles_hash": np.array("x" * 64)}, "sha256"),
    ("zero counts", lambda d: {"source_counts": np.zeros(2, np.int64)}, "source_counts"),
])
def test_crafted_correspondence_fields_are_refused(case, capsys, what, make, match):
    root, d = case
    bad = _crafted(d, "bad.npz", **make(d))
    err = _expect_error(root, _transfer(d, corr=bad), capsys, match)
    assert "not a valid correspondence" in err


def _bomb(path, declared_mib):
    """A .npz whose pairs.npy is a valid header followed by ``declared_mib`` MiB of zeros
    (deflated to a tiny file: a zip bomb)."""
    from numpy.lib import format as npy
    count = (declared_mib << 20) // 8
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        with zf.open("pairs.npy", "w", force_zip64=True) as fh:
            npy.write_array_header_1_0(fh, {"descr": "<i8", "fortran_order": False,
                                            "shape": (count // 2, 2)})
            block = bytes(1 << 22)
            for _ in range(declared_mib // 4):
                fh.write(block)
        zf.writestr("format.npy", b"")


def test_zip_bomb_is_refused_from_the_directory_in_bounded_memory(tmp_path):
    path = tmp_path / "bomb.npz"
    _bomb(path, 256)
    assert os.path.getsize(path) < 2 << 20       # < 2 MiB on disk, 256 MiB inside
    tracemalloc.start()
    try:
        with pytest.raises(CorrespondenceFileError, match="zip bomb"):
            Correspondence.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"refusing a bomb allocated {peak / 2**20:.1f} MiB"


def test_npy_header_claiming_more_than_the_member_holds_is_refused(tmp_path):
    """A .npy header whose shape needs 80 GB, in a member of a few bytes: refused before any
    allocation (numpy.load would allocate the whole claimed shape first)."""
    from numpy.lib import format as npy
    import io
    buf = io.BytesIO()
    npy.write_array_header_1_0(buf, {"descr": "<i8", "fortran_order": False,
                                     "shape": (5 * 10 ** 9, 2)})
    buf.write(bytes(64))
    path = tmp_path / "liar.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("pairs.npy", buf.getvalue())
    tracemalloc.start()
    try:
        with pytest.raises(CorrespondenceFileError, match="declares"):
            Correspondence.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20


def test_crafted_zip_members_are_refused(tmp_path, base):
    (tmp_path / "many.npz").write_bytes(b"")
    with zipfile.ZipFile(tmp_path / "many.npz", "w") as zf:
        for i in range(100):
            zf.writestr(f"f{i}.npy", b"")
    with pytest.raises(CorrespondenceFileError, match="members"):
        Correspondence.load(tmp_path / "many.npz")
    with zipfile.ZipFile(tmp_path / "odd.npz", "w") as zf:
        zf.writestr("../evil.txt", b"x")
    with pytest.raises(CorrespondenceFileError, match="unexpected member"):
        Correspondence.load(tmp_path / "odd.npz")
    np.savez(tmp_path / "obj.npz", format=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(CorrespondenceFileError, match="unsupported type"):
        Correspondence.load(tmp_path / "obj.npz")
    # the real file still loads, bit for bit what numpy reads
    c = Correspondence.load(base / "corr.npz")
    with np.load(base / "corr.npz") as z:
        np.testing.assert_array_equal(c.pairs, z["pairs"])
        np.testing.assert_array_equal(c.fitted_vertices, z["fitted_vertices"])


def test_bomb_through_the_command_line(case, capsys):
    root, d = case
    _bomb(d / "bomb.npz", 256)
    _expect_error(root, _transfer(d, corr=d / "bomb.npz"), capsys, "zip bomb")


# ============================================================================ case 8: output checks first

@pytest.mark.parametrize("extra, match", [
    (["--pc2-start", "1e39"], "start frame"),
    (["--pc2-start=-1e39"], "start frame"),
    (["--pc2-start", "nan"], "start frame"),
    (["--pc2-rate", "1e-50"], "sample rate"),
    (["--pc2-rate", "inf"], "sample rate"),
    (["--pc2-rate", "0"], "sample rate"),
    (["--pc2-rate=-2"], "sample rate"),
    (["--pc2-start", "3e38", "--pc2-rate", "3e38"], "last sample"),
])
def test_bad_pc2_header_values_exit_2_before_any_work(case, capsys, no_solve, extra, match):
    root, d = case
    # not quiet: the error must come before even the first progress line (reading)
    _expect_error(root, _transfer(d, out=False, extra=["--pc2", root / "x.pc2", *extra]),
                  capsys, match, quiet=False)


@pytest.mark.parametrize("start, rate, k", [
    (1.0, 1.0, 3), (-3.0e38, 1.0, 2), (3.0e38, 1e-3, 4), (0.0, 1e-45, 3), (0.0, 1.5e-38, 2),
    (1e39, 1.0, 1), (0.0, 1e-50, 2), (0.0, 3.4e38, 3), (2.0e38, 1.0e38, 3), (float("nan"), 1, 1),
])
def test_every_pc2_header_written_is_one_the_reader_accepts(tmp_path, start, rate, k):
    from deformation_transfer.fileio import FileFormatError, read_pc2_header, write_pc2
    F = np.arange(k * 4 * 3, dtype=np.float64).reshape(k, 4, 3)
    try:
        write_pc2(tmp_path / "a.pc2", F, start=start, sample_rate=rate)
    except FileFormatError:
        assert not (tmp_path / "a.pc2").exists() and os.listdir(tmp_path) == []
        return
    h = read_pc2_header(tmp_path / "a.pc2")          # must not raise
    assert h.num_samples == k and h.num_points == 4
    assert h.start == float(np.float32(start)) and h.sample_rate == float(np.float32(rate))


def test_out_through_a_missing_directory_and_dotdot_is_refused_first(case, capsys, no_solve,
                                                                      monkeypatch):
    root, d = case
    work = root / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    # 'out' does not exist, so the OS cannot resolve out/../..: refused, root/x never made
    _expect_error(root, _transfer(d, out="out/../../x"), capsys, "does not exist")
    _expect_error(root, _transfer(d, out=False, extra=["--pc2", "out/../../x.pc2"]), capsys,
                  "does not exist")
    assert not (root / "x").exists() and not (root / "x.pc2").exists()


def test_output_under_a_file_and_too_long_names_are_refused_first(case, capsys, no_solve):
    root, d = case
    (root / "afile").write_text("mine")
    _expect_error(root, _transfer(d, out=False, extra=["--pc2", root / "afile" / "x.pc2"]),
                  capsys, "not a directory")
    _expect_error(root, _transfer(d, out=root / "afile" / "sub"), capsys, "not a directory")
    long_pc2 = root / ("c" * 300 + ".pc2")
    _expect_error(root, _transfer(d, out=False, extra=["--pc2", long_pc2]), capsys,
                  "bytes long")
    _expect_error(root, _transfer(d, out=root / ("o" * 300) / "x"), capsys, "bytes long")


def test_a_250_character_pose_name_works(case, capsys):
    """The final name is within the 255-byte limit; the temporaries next to it must be too."""
    root, d = case
    name = "p" * 246 + ".obj"
    shutil.copy(d / "p1.obj", d / name)
    assert cli.main([str(a) for a in _transfer(d, d / name, out=root / "out",
                                               extra=["--pc2", root / ("q" * 246 + ".pc2")])]
                    + ["-q"]) == 0, capsys.readouterr()
    assert sorted(os.listdir(root / "out")) == [name]
    assert (root / ("q" * 246 + ".pc2")).exists()
    assert [f for f in os.listdir(root) if f.startswith(".")] == []


def test_unwritable_output_folder_fails_before_the_solve(case, capsys, no_solve, monkeypatch):
    """Staging the outputs (an empty temporary per output) happens before the solve, so a folder
    that refuses new files fails first.  Simulated (the suite may run as root, for whom chmod
    does not stop writes): creating a temporary raises EACCES."""
    root, d = case
    import tempfile

    def refuse(*a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    monkeypatch.setattr(cli, "check_output_path", lambda *a, **k: None)  # reach the staging
    _expect_error(root, _transfer(d, out=False, extra=["--pc2", root / "x.pc2"]), capsys,
                  "Permission denied")
    _expect_error(root, ["correspond", "--source", d / "src.obj", "--target", d / "tgt.obj",
                         "--markers", d / "markers.txt", "--out", root / "c.npz"], capsys,
                  "Permission denied")


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes into read-only folders")
def test_read_only_output_folder_fails_before_the_solve(case, capsys, no_solve):
    root, d = case
    ro = root / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _expect_error(root, _transfer(d, out=ro / "out"), capsys, "ermission denied")
        _expect_error(root, _transfer(d, out=False, extra=["--pc2", ro / "x.pc2"]), capsys,
                      "ermission denied")
    finally:
        ro.chmod(0o755)


_DISK_FULL_DRIVER = textwrap.dedent("""
    import builtins, errno, io, os, sys
    budget = [int(sys.argv[1])]

    class Full:
        def __init__(self, fh):
            self._fh = fh
        def write(self, data):
            budget[0] -= len(data)
            if budget[0] < 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self._fh.write(data)
        def __getattr__(self, name):
            return getattr(self._fh, name)
        def __enter__(self):
            return self
        def __exit__(self, *exc):
            self._fh.close()
            return False
        def __iter__(self):
            return iter(self._fh)

    real_open, real_fdopen = builtins.open, os.fdopen
    def wrap(fh, mode):
        return Full(fh) if any(c in str(mode) for c in "wax") else fh
    builtins.open = lambda file, mode="r", *a, **k: wrap(real_open(file, mode, *a, **k), mode)
    os.fdopen = lambda fd, mode="r", *a, **k: wrap(real_fdopen(fd, mode, *a, **k), mode)
    from deformation_transfer.frontends import cli
    sys.exit(cli.main(sys.argv[2:]))
""")


@pytest.mark.parametrize("job", ["correspond", "transfer-obj", "transfer-pc2", "join-pc2"])
def test_disk_full_gives_one_line_and_leaves_nothing(case, job):
    root, d = case
    (root / "out").mkdir()
    (root / "out" / "p0.obj").write_text("an old result\n")      # must survive untouched
    if job == "correspond":
        argv = ["correspond", "--source", d / "src.obj", "--target", d / "tgt.obj",
                "--markers", d / "markers.txt", "--out", root / "out" / "c.npz"]
    elif job == "transfer-obj":
        argv = _transfer(d, out=root / "out")
    elif job == "transfer-pc2":
        argv = _transfer(d, out=False, extra=["--pc2", root / "out" / "x.pc2",
                                              "--batch-frames", "1"])
    else:
        from deformation_transfer.fileio import write_pc2
        write_pc2(d / "a.pc2", np.zeros((2, 400, 3)), start=1.0)
        write_pc2(d / "b.pc2", np.zeros((2, 400, 3)), start=3.0)
        argv = ["join-pc2", "--out", root / "out" / "all.pc2", d / "a.pc2", d / "b.pc2"]
    before = _tree(root)
    r = subprocess.run([sys.executable, "-c", _DISK_FULL_DRIVER, "500", *map(str, argv)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == sum(1 for ln in r.stderr.splitlines()
                                       if ln.startswith("deformation-transfer: ")), r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1 and errors[0].startswith("deformation-transfer: error: "), r.stderr
    assert "No space left on device" in errors[0], r.stderr
    assert "Exception ignored" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert _tree(root) == before, "disk full must leave no partial output"


# ============================================================================ case 9: one error line

@pytest.mark.parametrize("which", ["target", "pose"])
def test_huge_finite_coordinates_give_one_line_with_the_right_reason(case, capsys, which):
    import warnings
    root, d = case
    from deformation_transfer.fileio import read_obj
    m = read_obj(d / ("tgt.obj" if which == "target" else "p1.obj"))
    write_obj(d / "huge.obj", m.vertices * 1e307 + 1e308 * (m.vertices > 0.5), m.polygons)
    runs = []
    if which == "target":
        runs.append(["correspond", "--source", d / "src.obj", "--target", d / "huge.obj",
                     "--markers", d / "markers.txt", "--out", root / "c.npz"])
        argv = _transfer(d, corr="identity")
        argv[4] = d / "huge.obj"
        runs.append(argv)
    else:
        runs.append(_transfer(d, d / "p0.obj", d / "huge.obj"))
        runs.append(_transfer(d, corr="identity", out=False,
                              extra=["--pc2", root / "x.pc2"])[:-2] + [d / "huge.obj"])
        runs[-1][4] = d / "src.obj"
    for argv in runs:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            err = _expect_error(root, argv, capsys, "coordinates too large", quiet=False)
        assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], \
            [str(w.message) for w in caught]
        assert "singular" not in err.lower() and "zero area" not in err


# ============================================================================ case 5: transfer streams

_PEAK_DRIVER = textwrap.dedent("""
    import json, sys, tracemalloc
    argv = json.load(open(sys.argv[1]))
    from deformation_transfer.frontends import cli
    import deformation_transfer.solver, deformation_transfer.fileio  # imports are not the job
    tracemalloc.start()
    code = cli.main(argv)
    print(json.dumps({"code": code, "peak": tracemalloc.get_traced_memory()[1]}))
""")


@pytest.fixture(scope="module")
def stream_inputs(tmp_path_factory):
    """A 12 x 12 grid (144 vertices) and 5 bent versions (vertices only, which poses may be:
    quick to read 2,000 times): source = target (identity)."""
    d = tmp_path_factory.mktemp("stream")
    V, Q = _grid(12, 12)
    write_obj(d / "ref.obj", V, Q)
    poses = []
    for k in range(5):
        X = V.copy()
        X[:, 2] += 0.1 * (k + 1) * np.sin(2 * X[:, 0] + k)
        write_obj(d / f"pose{k}.obj", X, None)
        poses.append(X)
    return d, V, Q, np.stack(poses)


def _peak(d, tmp_path, n_frames, batch):
    argv = ["transfer", "--source", str(d / "ref.obj"), "--target", str(d / "ref.obj"),
            "--correspondence", "identity", "--pc2", str(tmp_path / f"{n_frames}.pc2"),
            "--batch-frames", str(batch), "--json", "-q"]
    argv += [str(d / f"pose{i % 5}.obj") for i in range(n_frames)]
    (tmp_path / "argv.json").write_text(json.dumps(argv))
    r = subprocess.run([sys.executable, "-c", _PEAK_DRIVER, str(tmp_path / "argv.json")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    result = json.loads(lines[-1])
    assert result["code"] == 0, r.stderr
    return result["peak"], tmp_path / f"{n_frames}.pc2"


def test_pc2_transfer_peak_memory_does_not_grow_with_the_number_of_frames(stream_inputs, tmp_path):
    d, V, Q, poses = stream_inputs
    batch = 32
    batch_bytes = batch * len(V) * 3 * 8 * 2          # one batch of float64 poses + results
    peak_200, f200 = _peak(d, tmp_path, 200, batch)
    peak_2000, f2000 = _peak(d, tmp_path, 2000, batch)
    all_frames = 2000 * len(V) * 3 * 8                 # what holding the poses alone would cost
    print(f"\npeak traced memory: 200 frames {peak_200 / 2**20:.2f} MiB, 2000 frames "
          f"{peak_2000 / 2**20:.2f} MiB (one batch {batch_bytes / 2**20:.2f} MiB, all poses "
          f"{all_frames / 2**20:.1f} MiB)")
    assert peak_2000 - peak_200 < batch_bytes, (peak_200, peak_2000, batch_bytes)
    # and the streamed file holds the right poses: frame i is the transfer of pose i % 5,
    # which for an identity transfer onto the source itself is the pose (up to translation
    # of its centroid, which identity keeps) -- compare with the solver run in one go
    from deformation_transfer.solver import TransferSolver
    expected = TransferSolver(V, cli.read_mesh(str(d / "ref.obj"), "r").triangles, None,
                              source_vertices=V,
                              source_triangles=cli.read_mesh(str(d / "ref.obj"), "r").triangles
                              ).transfer(poses)
    F, start, rate = read_pc2(f2000)
    assert F.shape == (2000, len(V), 3) and (start, rate) == (1.0, 1.0)
    np.testing.assert_allclose(F, expected[np.arange(2000) % 5].astype(np.float32),
                               rtol=0, atol=1e-5)
    np.testing.assert_allclose(expected, poses, atol=1e-6)   # identity onto itself: the poses


def test_obj_outputs_stream_and_match_the_one_batch_result(stream_inputs, tmp_path, capsys):
    d, V, Q, poses = stream_inputs
    names = [d / f"pose{k}.obj" for k in range(5)]
    base = ["transfer", "--source", d / "ref.obj", "--target", d / "ref.obj",
            "--correspondence", "identity", "-q"]
    assert cli.main([str(a) for a in base + ["--out", tmp_path / "one", "--pc2",
                                             tmp_path / "one.pc2", *names]]) == 0
    assert cli.main([str(a) for a in base + ["--out", tmp_path / "two", "--pc2",
                                             tmp_path / "two.pc2", "--batch-frames", "2",
                                             *names]]) == 0
    capsys.readouterr()
    from deformation_transfer.fileio import read_obj
    for k in range(5):
        a = read_obj(tmp_path / "one" / f"pose{k}.obj")
        b = read_obj(tmp_path / "two" / f"pose{k}.obj")
        np.testing.assert_allclose(b.vertices, a.vertices, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.vertices, poses[k], atol=1e-6)
        assert b.same_faces(read_obj(d / "ref.obj"))  # the target's faces are written
    np.testing.assert_allclose(read_pc2(tmp_path / "two.pc2")[0], read_pc2(tmp_path / "one.pc2")[0],
                               atol=1e-6)


def test_streamed_job_checks_every_pose_before_solving(stream_inputs, tmp_path, capsys, no_solve):
    d, V, Q, poses = stream_inputs
    write_obj(tmp_path / "short.obj", poses[0][:-1], None)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "pose1.obj").write_text("an old result\n")
    unique = [d / f"pose{k}.obj" for k in range(5)] + [tmp_path / "short.obj"]
    repeated = [d / f"pose{k % 5}.obj" for k in range(9)] + [tmp_path / "short.obj"]
    for extra, names in ((["--out", tmp_path / "out"], unique),
                         (["--pc2", tmp_path / "out" / "x.pc2"], repeated)):
        argv = ["transfer", "--source", d / "ref.obj", "--target", d / "ref.obj",
                "--correspondence", "identity", "--batch-frames", "2", *extra, *names]
        _expect_error(tmp_path, argv, capsys, "has 143 vertices but its reference")


def test_streamed_job_failing_late_leaves_nothing(stream_inputs, tmp_path, capsys, monkeypatch):
    """A pose whose faces differ is found only by its full read, in the last batch; an interrupt
    in the middle of the stream: both leave no output, old files intact."""
    d, V, Q, poses = stream_inputs
    write_obj(tmp_path / "faces.obj", poses[1], Q[:, ::-1].copy())
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "pose1.obj").write_text("an old result\n")
    names = [d / f"pose{k}.obj" for k in range(5)] + [tmp_path / "faces.obj"]
    argv = ["transfer", "--source", d / "ref.obj", "--target", d / "ref.obj",
            "--correspondence", "identity", "--batch-frames", "2", "--out", tmp_path / "out",
            "--pc2", tmp_path / "x.pc2", *names]
    _expect_error(tmp_path, argv, capsys, "different faces")

    from deformation_transfer.solver import TransferSolver
    calls = []
    real = TransferSolver.transfer

    def interrupted(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)
    monkeypatch.setattr(TransferSolver, "transfer", interrupted)
    before = _tree(tmp_path)
    assert cli.main([str(a) for a in argv[:-1]] + ["-q"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert _tree(tmp_path) == before and len(calls) == 2


def test_transfer_with_edit_streams_too(tmp_path):
    """``transfer --edit`` in batches (the hooks get the lazy pose sequence) = the library."""
    from deformation_transfer.editing import transfer_with_edit
    from deformation_transfer.fileio import read_obj
    from deformation_transfer.tooling.procedural import bump, make_creature
    from deformation_transfer.tooling.procedural.animation import skin, walk_cycle
    c = make_creature("horse", 1500)
    X = skin(c, walk_cycle(c, 5))
    write_obj(tmp_path / "ref.obj", c.vertices, c.quads)
    poses = []
    for i, x in enumerate(X):
        write_obj(tmp_path / f"pose_{i}.obj", x, c.quads)
        poses.append(str(tmp_path / f"pose_{i}.obj"))
    Xe = bump(X[2], c.triangles, c.landmarks["back"], 0.03 * c.diagonal, 0.08 * c.diagonal)
    write_obj(tmp_path / "edited.obj", Xe, c.quads)
    assert cli.main(["transfer", "--source", str(tmp_path / "ref.obj"), "--target",
                     str(tmp_path / "ref.obj"), "--correspondence", "identity", "--out",
                     str(tmp_path / "out"), "--batch-frames", "2", "--edit",
                     f"{poses[2]}={tmp_path / 'edited.obj'}", "-q", *poses]) == 0
    F = read_obj(tmp_path / "ref.obj").triangles
    want = transfer_with_edit(c.vertices, F, c.vertices, F, None, X, 2, Xe)
    for i in range(5):
        got = read_obj(tmp_path / "out" / f"pose_{i}.obj").vertices
        np.testing.assert_allclose(got, want[i], rtol=0, atol=1e-9 * c.diagonal)


@pytest.mark.parametrize("text", [
    "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "\ufeffv 0 0 0\r\nv 1 0 0\r\nv\t0 1 0\r\nvt 0 0\r\nvn 0 0 1\r\n",
    "# c\n  v 0 0 0\n\tv 1 0 0\nv 0 1 0 \\\n  \nv 2 2 2\n",
    "v 0 0 \\\n 5\nv 1 1 1\rv 2 2 2\r",
    "o x\nvp 1\nv 1 2 3\nf 1 1 1\n",
])
def test_cheap_vertex_count_agrees_with_the_reader(tmp_path, text):
    from deformation_transfer.fileio import read_obj
    from deformation_transfer.fileio.scan import count_obj_vertices
    p = tmp_path / "m.obj"
    p.write_bytes(text.encode("utf-8"))
    n = read_obj(p).n_vertices
    assert n >= 1 and count_obj_vertices(p) == n


def test_edit_command_stages_its_outputs_before_solving(case, capsys, monkeypatch):
    root, d = case
    import tempfile

    from deformation_transfer.editing import propagate

    def forbidden(*a, **k):
        raise AssertionError("solved before the outputs were staged")
    from deformation_transfer.fileio import read_obj
    m = read_obj(d / "p1.obj")
    edited = m.vertices + 0.05 * np.array([0, 0, 1.0]) * (m.vertices[:, :1] > 0.5)  # a local edit
    write_obj(d / "p1_edit.obj", edited, m.polygons)
    argv = ["edit", "--reference", d / "src.obj", "--edit", f"{d / 'p1.obj'}={d / 'p1_edit.obj'}",
            "--out", root / "edited", d / "p0.obj", d / "p1.obj"]
    monkeypatch.setattr(propagate, "EditPropagator", forbidden)
    monkeypatch.setattr(tempfile, "mkstemp", lambda *a, **k: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    _expect_error(root, argv, capsys, "No space left on device")
    monkeypatch.undo()
    assert cli.main([str(a) for a in argv] + ["-q"]) == 0, capsys.readouterr()
    assert sorted(os.listdir(root / "edited")) == ["p0.obj", "p1.obj"]
    np.testing.assert_allclose(read_obj(root / "edited" / "p1.obj").vertices, edited,
                               atol=1e-9)                   # posed mode: the edited frame, exact
