"""Out of memory (issue 14): a MemoryError anywhere in the command line, its plug-ins and the
headless commands ends in one stderr line (what ran out, a hint) and exit status 2, and leaves no
output behind; an operator reports it in one line."""
import io
import os
import resource
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from deformation_transfer.fileio import write_markers, write_obj
from deformation_transfer.frontends import cli
from solver_meshes import wavy_grid


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("oom")
    Vs, Qs = wavy_grid(6, 5)
    Vt, Qt = wavy_grid(8, 7)
    write_obj(d / "src.obj", Vs, Qs)
    write_obj(d / "tgt.obj", 1.5 * Vt, Qt)
    write_markers(d / "markers.txt", np.stack([[0, 4, 25, 29, 12], [0, 6, 49, 55, 24]], 1))
    for k in range(3):
        X = Vs.copy()
        X[:, 2] += 0.2 * k * X[:, 0]
        write_obj(d / f"p{k}.obj", X, Qs)
    return d


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(argv, stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def _raise(*args, **kwargs):
    raise MemoryError()


def _files(root):
    return sorted(os.path.relpath(os.path.join(r, f), root) for r, _, fs in os.walk(root) for f in fs)


def test_transfer_setup_out_of_memory(inputs, tmp_path, monkeypatch):
    import deformation_transfer.solver as solver
    monkeypatch.setattr(solver, "TransferSolver", _raise)
    out = tmp_path / "out" / "deeper"
    code, stdout, err = _run(["transfer", "--source", str(inputs / "src.obj"), "--target",
                              str(inputs / "src.obj"), "--correspondence", "identity",
                              "--out", str(out), "--pc2", str(tmp_path / "all.pc2"), "-q",
                              *(str(inputs / f"p{k}.obj") for k in range(3))])
    assert code == 2 and stdout == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("deformation-transfer: error: out of memory while building and "
                               "factoring the transfer system (source 30 vertices")
    assert "3 pose(s)" in lines[0] and "--batch-frames" in lines[0]
    assert lines[0].endswith("nothing was written")
    assert _files(tmp_path) == [] and not (tmp_path / "out").exists()


def test_transfer_solve_out_of_memory_leaves_old_outputs(inputs, tmp_path, monkeypatch):
    from deformation_transfer.solver import TransferSolver
    out = tmp_path / "out"
    out.mkdir()
    (out / "p0.obj").write_text("old")
    monkeypatch.setattr(TransferSolver, "transfer", _raise)
    code, _, err = _run(["transfer", "--source", str(inputs / "src.obj"), "--target",
                         str(inputs / "src.obj"), "--correspondence", "identity", "--out",
                         str(out), "-q", *(str(inputs / f"p{k}.obj") for k in range(3))])
    assert code == 2 and "out of memory while solving the poses" in err
    assert len(err.strip().splitlines()) == 1
    assert _files(tmp_path) == ["out/p0.obj"] and (out / "p0.obj").read_text() == "old"


def test_correspond_and_read_out_of_memory(inputs, tmp_path, monkeypatch):
    import deformation_transfer.correspondence as corr
    monkeypatch.setattr(corr, "fit_correspondence", _raise)
    argv = ["correspond", "--source", str(inputs / "src.obj"), "--target", str(inputs / "tgt.obj"),
            "--markers", str(inputs / "markers.txt"), "--out", str(tmp_path / "c.npz"), "-q"]
    code, _, err = _run(argv)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "out of memory while fitting the correspondence (source 30 vertices" in err
    assert "--coarse" in err and _files(tmp_path) == []
    # reading: before the sizes are known
    import deformation_transfer.frontends.cli as cli_module
    monkeypatch.setattr(cli_module, "read_mesh", _raise)
    code, _, err = _run(argv)
    assert code == 2 and err.strip().endswith(
        "out of memory while reading the inputs: try a smaller coarse proxy (--coarse 20000) or "
        "close other programs; nothing was written")


def test_edit_out_of_memory(inputs, tmp_path, monkeypatch):
    import deformation_transfer.editing.propagate as propagate
    monkeypatch.setattr(propagate, "EditPropagator", _raise)
    code, _, err = _run(["edit", "--reference", str(inputs / "src.obj"), "--edit",
                         f"{inputs / 'p1.obj'}={inputs / 'p2.obj'}", "--out", str(tmp_path / "o"),
                         "-q", *(str(inputs / f"p{k}.obj") for k in range(3))])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "out of memory while building and factoring" in err and _files(tmp_path) == []


def test_headless_out_of_memory(monkeypatch):
    from deformation_transfer.frontends.headless import commands, shapekeys
    monkeypatch.setattr(shapekeys, "main", _raise)
    err = io.StringIO()
    code = commands._main_blend(["transfer", "--blend", "x.blend", "--shape-keys"], None, err)
    assert code == 2
    assert err.getvalue().strip().splitlines() == [
        f"{commands.PROG}: error: out of memory: try fewer frames per batch (--batch-frames 8) "
        "or close other programs; the .blend was not saved"]


def test_operator_reports_one_line():
    from deformation_transfer.operators import reports

    class Op:
        def report(self, level, text):
            self.got = (level, text)
    op = Op()
    assert reports.cancelled(op, MemoryError()) == {'CANCELLED'}
    assert op.got == ({'ERROR'}, reports.OUT_OF_MEMORY)
    assert isinstance(MemoryError(), reports.USER_ERRORS)


_DRIVER = textwrap.dedent("""
    import resource, sys
    import numpy, scipy.sparse, scipy.sparse.linalg
    from deformation_transfer.frontends import cli
    from deformation_transfer import solver, fileio, correspondence
    solver.TransferSolver
    with open("/proc/self/status") as fh:
        vm = [int(l.split()[1]) * 1024 for l in fh if l.startswith("VmSize")][0]
    extra = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_AS, (vm + extra, resource.getrlimit(resource.RLIMIT_AS)[1]))
    sys.exit(cli.main(sys.argv[2:]))
""")


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc (Linux)")
def test_real_out_of_memory_under_rlimit_as(tmp_path):
    """A real allocation failure: the transfer of a 40,000-vertex mesh under an address-space
    limit of 16 MB above what the interpreter has once everything is imported (reading its
    poses needs more).  (Also the regression test of read_bytes reserving its 2 GiB limit for
    every file: then even a tiny file failed here.)"""
    V, Q = wavy_grid(200, 200)
    write_obj(tmp_path / "ref.obj", V, Q)
    poses = []
    for k in range(2):
        write_obj(tmp_path / f"p{k}.obj", V + 0.01 * k, Q)
        poses.append(str(tmp_path / f"p{k}.obj"))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-c", _DRIVER, str(16 << 20), "transfer", "--source",
                        str(tmp_path / "ref.obj"), "--target", str(tmp_path / "ref.obj"),
                        "--correspondence", "identity", "--out", str(out), "-q", *poses],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("deformation-transfer: error: out of memory "
                                                   "while "), r.stderr[-3000:]
    assert lines[0].endswith("nothing was written")
    assert not out.exists()


# ---------------------------------------------------------------- transfer --json timings

@pytest.mark.parametrize("poses,batch", [(1, None), (3, None), (3, 1)])
def test_json_solve_per_frame_excludes_the_one_off_work(inputs, tmp_path, monkeypatch, poses,
                                                        batch):
    """A fake clock (no wall-clock figure is asserted): the source operators' one-off precompute
    ('prepare', inside the first transfer call) takes 100 clock seconds, everything else about
    nothing; solve_per_frame must not hold any of them, precompute must, for one pose or several,
    in one batch or streamed batch by batch."""
    import itertools
    import json
    import time as time_module
    from deformation_transfer.solver import transfer as transfer_module
    from deformation_transfer.frontends import common
    ticks = itertools.count()
    offset = [0.0]

    class Clock:
        def __getattr__(self, name):
            return getattr(time_module, name)

        @staticmethod
        def perf_counter():
            return next(ticks) * 1e-6 + offset[0]
    monkeypatch.setattr(transfer_module, "time", Clock())
    monkeypatch.setattr(common, "time", Clock())
    original = transfer_module.TransferSolver._prepare_source_rhs

    def timed_prepare(self):         # 100 clock seconds inside the measured 'prepare' interval
        if self._source_rhs_ready:
            return original(self)
        real_setup = self._setup_source_displacements

        def setup_and_wait():
            real_setup()
            offset[0] += 100.0
        self._setup_source_displacements = setup_and_wait
        try:
            return original(self)
        finally:
            del self._setup_source_displacements
    monkeypatch.setattr(transfer_module.TransferSolver, "_prepare_source_rhs", timed_prepare)
    argv = ["transfer", "--source", str(inputs / "src.obj"), "--target", str(inputs / "src.obj"),
            "--correspondence", "identity", "--out", str(tmp_path / "o"), "--json", "-q",
            *(str(inputs / f"p{k}.obj") for k in range(poses))]
    if batch:
        argv += ["--batch-frames", str(batch)]
    code, out, err = _run(argv)
    assert code == 0, err
    t = json.loads(out)["timings"]
    assert t["prepare"] >= 100.0 and t["precompute"] >= t["setup"] + 100.0 - 1e-9
    assert t["solve"] >= 100.0
    assert 0.0 <= t["solve_per_frame"] < 0.1            # clock seconds: the 100 s are not in it
    assert t["solve_per_frame"] * poses + t["prepare"] == pytest.approx(t["solve"])
