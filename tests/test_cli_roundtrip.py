"""`deformation-transfer` command: correspond + transfer on files reproduce the library
calls bit for bit; identity transfer; --json output; PC2 output and join-pc2; subprocess."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from deformation_transfer.frontends import cli
from deformation_transfer.correspondence import Correspondence, FitSettings, fit_correspondence
from deformation_transfer.fileio import read_obj, read_pc2, write_markers, write_obj
from deformation_transfer.solver import TransferSolver


def _surface(D):
    """Bumpy ellipsoid: unit directions (n,3) -> surface points (n,3)."""
    x, y, z = D.T
    r = 1.0 + 0.2 * np.sin(3 * x + 1) * np.cos(2 * y) + 0.1 * z * z
    return D * r[:, None] * np.array([1.5, 1.0, 0.8])


def _latlong(n_lat, n_lon, quads):
    """Lat/long sphere directions and faces: quads (or split quads) plus pole fans."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False) + 0.3 * (not quads)
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    D = np.vstack([[0, 0, 1.0], ring.reshape(-1, 3), [0, 0, -1.0]])
    idx = 1 + np.arange(n_lat - 1)[:, None] * n_lon + np.arange(n_lon)[None, :]
    nxt = np.roll(idx, -1, axis=1)
    polys = [[0, idx[0, j], nxt[0, j]] for j in range(n_lon)]
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, (j + 1) % n_lon], nxt[i, j]
            polys += [[a, b, c, d]] if quads else [[a, b, c], [a, c, d]]
    bottom = len(D) - 1
    polys += [[bottom, nxt[-1, j], idx[-1, j]] for j in range(n_lon)]
    return D, polys


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    Ds, Ps = _latlong(9, 14, quads=True)        # source: quads + triangles
    Dt, Pt = _latlong(12, 19, quads=False)      # target: other resolution, triangles
    Vs = _surface(Ds)
    ang = 0.6
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    Vt = 2.0 * _surface(Dt) @ R.T + np.array([1.0, -2.0, 0.5])
    pick = np.linspace(0, len(Ds) - 1, 14).astype(int)
    markers = np.stack([pick, np.argmax(Ds[pick] @ Dt.T, axis=1)], 1)
    write_obj(d / "src.obj", Vs, Ps)
    write_obj(d / "tgt.obj", Vt, Pt)
    write_markers(d / "markers.txt", markers)
    poses = []
    for k in range(3):
        a = 0.4 * k
        X = Vs.copy()
        bend = a * np.clip(X[:, 0], 0, None)       # bend the +x half upwards
        X[:, 2] += bend * X[:, 0] * 0.5
        X[:, 1] += 0.05 * k
        p = d / "poses" / f"pose_{k:03d}.obj"
        p.parent.mkdir(exist_ok=True)
        write_obj(p, X, Ps)
        poses.append(str(p))
    return d, poses, markers


def _run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_correspond_then_transfer_matches_library_bit_for_bit(files, capsys):
    d, poses, markers = files
    corr_path = d / "corr.npz"
    code, out, err = _run(["correspond", "--source", d / "src.obj", "--target", d / "tgt.obj",
                           "--markers", d / "markers.txt", "--out", corr_path, "--json",
                           "--threshold", "0.06"], capsys)
    assert code == 0, err
    info = json.loads(out)                       # exactly one JSON object on stdout
    assert info["command"] == "correspond" and info["pairs"] > 0
    assert len(info["timings"]["fit_iterations"]) == 5 and "pairing" in info["timings"]
    assert info["coverage"]["target_paired_fraction"] > 0.9
    assert "correspond" in err                   # progress went to stderr

    src, tgt = read_obj(d / "src.obj"), read_obj(d / "tgt.obj")
    lib = fit_correspondence(src.vertices, src.triangles, tgt.vertices, tgt.triangles, markers,
                             settings=FitSettings(pair_threshold=0.06))
    saved = Correspondence.load(corr_path, src.vertices, src.triangles, tgt.vertices,
                                tgt.triangles)
    assert np.array_equal(saved.pairs, lib.pairs)

    out_dir = d / "out"
    code, out, err = _run(["transfer", "--source", d / "src.obj", "--target", d / "tgt.obj",
                           "--correspondence", corr_path, "--out", out_dir, "--json",
                           "--pc2", d / "anim.pc2", *poses], capsys)
    assert code == 0, err
    info = json.loads(out)
    assert info["poses"] == 3 and len(info["outputs"]) == 3
    for key in ("read", "setup", "factor", "solve", "solve_per_frame", "write", "total",
                "prepare", "precompute", "rhs_per_frame", "backsolve_per_frame"):
        assert info["timings"][key] >= 0.0
    t = info["timings"]      # the one-off source operators are not part of the per-frame cost
    assert info["solver_timings"]["prepare"] == t["prepare"] > 0.0
    assert abs(t["solve_per_frame"] * 3 + t["prepare"] - t["solve"]) <= 1e-9 + 1e-9 * t["solve"]
    assert t["precompute"] == t["setup"] + t["prepare"]
    frames = np.stack([read_obj(p).vertices for p in poses])
    expected = TransferSolver(tgt.vertices, tgt.triangles, lib.pairs,
                              source_vertices=src.vertices, source_triangles=src.triangles,
                              backend="auto",
                              source_map=lib.source_map(src.vertices, tgt.vertices)).transfer(frames)
    assert sorted(os.listdir(out_dir)) == [os.path.basename(p) for p in poses]
    for k, p in enumerate(poses):
        got = read_obj(out_dir / os.path.basename(p))
        assert got.vertices.tobytes() == expected[k].tobytes()       # bit for bit
        assert got.same_faces(tgt)                                   # the target's own faces
    # the transfer moved something and the pc2 holds the same frames in float32
    assert np.abs(expected[2] - tgt.vertices).max() > 1e-2
    cache, start, rate = read_pc2(d / "anim.pc2")
    assert (start, rate) == (1.0, 1.0)
    assert np.array_equal(cache, expected.astype(np.float32))


def test_identity_transfer_and_join_pc2(files, capsys, tmp_path):
    d, poses, _ = files
    src = read_obj(d / "src.obj")
    chunks = []
    for i, chunk in enumerate((poses[:2], poses[2:])):
        pc2 = tmp_path / f"chunk{i}.pc2"
        code, out, err = _run(["transfer", "--source", d / "src.obj", "--target", d / "src.obj",
                               "--correspondence", "identity", "--pc2", pc2,
                               "--pc2-start", 1 + 2 * i, "-q", *chunk], capsys)
        assert code == 0, err
        assert err == ""                      # --quiet
        assert out.startswith("wrote 0 pose(s)")
        chunks.append(pc2)
    code, out, err = _run(["join-pc2", "--out", tmp_path / "all.pc2", "--json",
                           chunks[1], chunks[0]], capsys)
    assert code == 0, err
    assert json.loads(out)["samples"] == 3
    frames = np.stack([read_obj(p).vertices for p in poses])
    solver = TransferSolver(src.vertices, src.triangles, None, source_vertices=src.vertices,
                            source_triangles=src.triangles, backend="auto")
    # each chunk was solved by its own run: compare with the same chunking
    expected = np.concatenate([solver.transfer(frames[:2]), solver.transfer(frames[2:])])
    cache, start, rate = read_pc2(tmp_path / "all.pc2")
    assert start == 1.0 and np.array_equal(cache, expected.astype(np.float32))
    # identity transfer onto the same mesh reproduces the poses (up to solver round-off)
    diag = np.linalg.norm(np.ptp(src.vertices, axis=0))
    assert np.abs(expected - frames).max() < 1e-8 * diag


def test_help_and_registry(capsys):
    assert cli.main(["--help"]) == 0
    out, _ = capsys.readouterr()
    for name in ("correspond", "transfer", "join-pc2", "edit", "demo"):
        assert name in out
    assert cli.main([]) == 2
    capsys.readouterr()


def test_plugin_registry_lazy_import(capsys):
    registry = dict(cli.SUBCOMMANDS)
    registry["fake"] = ("deformation_transfer.no_such_module_xyz", "not installed")
    assert cli.main(["fake"], subcommands=registry) == 2
    _, err = capsys.readouterr()
    assert err.count("\n") == 1 and "not available" in err
    # listing help never imports plug-ins
    assert cli.main(["--help"], subcommands=registry) == 0
    assert "fake" in capsys.readouterr().out


def test_subprocess_module_entry_point(files, tmp_path):
    d, poses, _ = files
    env = dict(os.environ)
    ok = subprocess.run([sys.executable, "-m", "deformation_transfer.frontends.cli", "transfer",
                         "--source", str(d / "src.obj"), "--target", str(d / "src.obj"),
                         "--correspondence", "identity", "--out", str(tmp_path / "o"),
                         "--json", poses[0]], capture_output=True, text=True, env=env,
                        timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["outputs"] == [str(tmp_path / "o" / "pose_000.obj")]
    bad = subprocess.run([sys.executable, "-m", "deformation_transfer.frontends.cli", "transfer",
                          "--source", str(d / "src.obj"), "--target", str(d / "tgt.obj"),
                          "--correspondence", "identity", "--out", str(tmp_path / "p"),
                          "--quiet", poses[0]], capture_output=True, text=True, env=env,
                         timeout=120)
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.startswith("deformation-transfer: error: ")
    assert bad.stderr.count("\n") == 1 and "identity" in bad.stderr
    assert not (tmp_path / "p").exists()


def test_plugin_contract_and_clean_json_stdout(capsys, monkeypatch):
    import types
    mod = types.ModuleType("dt_fake_cli_plugin")

    def add_arguments(parser):
        parser.add_argument("--value", type=int, required=True)

    def run(args):
        print("stray output from the core")          # must not pollute --json stdout
        args.reporter.progress("working")
        with args.reporter.phase("work"):
            pass
        if args.value < 0:
            raise ValueError("value must be non-negative\nsecond line")
        return args.reporter.finish({"value": args.value}, f"value {args.value}")

    mod.add_arguments, mod.run = add_arguments, run
    monkeypatch.setitem(sys.modules, "dt_fake_cli_plugin", mod)
    registry = {"fake": ("dt_fake_cli_plugin", "a test plug-in")}
    assert cli.main(["fake", "--value", "3", "--json"], subcommands=registry) == 0
    out, err = capsys.readouterr()
    info = json.loads(out)
    assert info["command"] == "fake" and info["value"] == 3 and "work" in info["timings"]
    assert "stray output" in err and "working" in err
    assert cli.main(["fake", "--value", "4"], subcommands=registry) == 0
    assert capsys.readouterr().out.endswith("value 4\n")
    assert cli.main(["fake", "--value", "-1", "-q"], subcommands=registry) == 2
    out, err = capsys.readouterr()
    assert err == "deformation-transfer: error: value must be non-negative second line\n"
