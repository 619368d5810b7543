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

from deformation_transfer.fileio import read_pc2
from deformation_transfer.render import read_png

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CANDIDATE = os.environ.get("BLENDER") or os.path.join(REPO, "..", "shared", "real-blender", "blender")


def _blender():
    if not (os.path.isfile(CANDIDATE) and os.access(CANDIDATE, os.X_OK)):
        pytest.skip(f"no real Blender: {CANDIDATE} not found (set BLENDER=/path/to/blender)")
    try:
        r = subprocess.run([CANDIDATE, "-b", "--factory-startup", "--python-expr",
                            "import sys; print('DT_PYVER=%d.%d' % sys.version_info[:2])"],
                           capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"real Blender {CANDIDATE} does not run: {exc}")
    ver = [l.split("=", 1)[1] for l in r.stdout.splitlines() if l.startswith("DT_PYVER=")]
    if r.returncode != 0 or not ver:
        pytest.skip(f"real Blender {CANDIDATE} does not run (exit {r.returncode}; its set-up: "
                    "../shared/real-blender/setup.sh)")
    return os.path.abspath(CANDIDATE), ver[0]


@pytest.fixture(scope="module")
def installed(tmp_path_factory, default_zip):
    if os.environ.get("DT_TEST_LANE") == "4.2":
        pytest.skip("the real Blender binary does not depend on the bpy lane: run once, in the current lane")
    blender, pyver = _blender()
    base = tmp_path_factory.mktemp("real_blender")
    zip_path = default_zip
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(base / "user"))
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
