"""The command inside a real ``blender`` executable, as farms run it: build the zip, install
it with Blender's own extension installer into a throw-away user folder, then
``blender -b --command deformation_transfer demo ...``, a farm chunk to PC2 on the demo's
.blend, and bad input (exit 2, one line on stderr).

Uses $BLENDER or ../shared/real-blender/blender (Debian's Blender 4.3.2, see its README);
skipped with the reason when neither runs.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

import _real_blender

from deformation_transfer.fileio import read_pc2
from deformation_transfer.tooling.render import read_png

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _blender():
    return _real_blender.find()


@pytest.fixture(scope="module")
def installed(tmp_path_factory, default_zip):
    blender, pyver = _blender()
    base = tmp_path_factory.mktemp("real_blender")
    zip_path = default_zip
    env = _real_blender.clean_env(BLENDER_USER_RESOURCES=str(base / "user"))
    os.makedirs(env["BLENDER_USER_RESOURCES"])
    inst = subprocess.run([blender, "--command", "extension", "install-file", "-r",
                           "user_default", "--enable", zip_path],
                          capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
    assert inst.returncode == 0, (inst.stdout + inst.stderr)[-2000:]
    return blender, env, base


def _cmd(installed, *args, timeout=300):
    blender, env, _ = installed
    return subprocess.run([blender, "-b", "--command", "deformation_transfer", *args],
                          capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)


@pytest.fixture(scope="module")
def demo_out(installed):
    out = installed[2] / "demo"
    r = _cmd(installed, "demo", "--out", str(out), "--size", "small", "--frames", "8")
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    return out, r


def test_real_blender_demo(demo_out):
    out, r = demo_out
    assert f"wrote {out / 'demo.blend'}" in r.stdout and "correspondence" in r.stdout
    assert "deformation-transfer: fitting the correspondence" in r.stderr   # progress on stderr
    img = read_png(out / "demo.png").astype(float)
    assert img.var() > 100.0
    assert (out / "demo.blend").stat().st_size > 10000


def test_real_blender_farm_chunk(installed, demo_out):
    out, _ = demo_out
    pc2 = installed[2] / "chunk.pc2"
    r = _cmd(installed, "transfer", "--blend", str(out / "demo.blend"), "--source", "Horse",
             "--target", "Camel", "--frame-start", "3", "--frame-end", "6", "--pc2", str(pc2), "-q")
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    frames, start, rate = read_pc2(str(pc2))[:3]
    assert np.asarray(frames).shape[0] == 4 and float(start) == 3.0
    assert np.isfinite(np.asarray(frames)).all()


@pytest.mark.parametrize("args", [
    ("demo", "--frames", "0"),
    ("transfer", "--blend", "/nonexistent.blend", "--source", "A", "--target", "B", "--save"),
    ("frobnicate",),
])
def test_real_blender_bad_input(installed, args):
    r = _cmd(installed, *args, "-q") if args[0] != "frobnicate" else _cmd(installed, *args)
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("blender --command deformation_transfer: error:"), lines


def _json_file(path):
    import json
    with open(path) as fh:
        text = fh.read()
    assert text.count("\n") == 1, text      # one object, nothing else
    return json.loads(text)


def test_real_blender_json_out_is_parseable(installed, demo_out):
    """Issue 10 case 10: inside Blender 4.3 stdout can end with Blender's own lines after the
    --json object; --json-out FILE holds just that object (written atomically)."""
    out, _ = demo_out
    base = installed[2]
    corr = base / "corr_json.npz"
    r = _cmd(installed, "correspond", "--blend", str(out / "demo.blend"), "--source", "Horse",
             "--target", "Camel", "--out", str(corr), "--json", "--json-out",
             str(base / "correspond.json"), "-q")
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    j = _json_file(base / "correspond.json")
    assert j["command"] == "correspond" and j["pairs"] > 0 and str(corr) in j["outputs"]
    assert corr.stat().st_size > 1000
    assert any(line.startswith('{"command": "correspond"') for line in r.stdout.splitlines())
    chunks = []
    for s, e in ((1, 4), (5, 8)):
        p = base / f"json_{s}.pc2"
        r = _cmd(installed, "transfer", "--blend", str(out / "demo.blend"), "--source", "Horse",
                 "--target", "Camel", "--frame-start", str(s), "--frame-end", str(e), "--pc2",
                 str(p), "--json-out", str(base / f"transfer_{s}.json"), "-q")
        assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
        j = _json_file(base / f"transfer_{s}.json")
        assert j["command"] == "transfer" and (j["frame_start"], j["frame_end"]) == (s, e)
        chunks.append(str(p))
    r = _cmd(installed, "join-pc2", "--out", str(base / "json_all.pc2"), *chunks[::-1], "--json",
             "--json-out", str(base / "join.json"), "-q")
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    j = _json_file(base / "join.json")
    assert j["command"] == "join-pc2" and j["samples"] == 8 and j["start"] == 1.0
    assert read_pc2(str(base / "json_all.pc2"))[0].shape[0] == 8
    assert [f for f in os.listdir(base) if f.startswith(".")] == []      # no temporaries


def test_real_blender_transfer_without_blend_names_blend(installed):
    r = _cmd(installed, "transfer", "--source", "Horse", "--target", "Camel", "-q")
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and "needs --blend FILE" in lines[0], lines
    assert "--correspondence CORR.npz|identity" in lines[0] and "required" not in lines[0]
