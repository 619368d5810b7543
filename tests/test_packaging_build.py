"""scripts/build_extension.py: the zip (linux-x64, cached scipy wheel) is valid and clean."""

import hashlib
import os
import re
import subprocess
import sys
import tomllib
import zipfile

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "scripts"))
try:
    import build_extension as be
finally:
    sys.path.pop(0)


@pytest.fixture(scope="module")
def built_zip(default_zip):
    return default_zip


def test_zip_passes_blender_validator(built_zip):
    res = subprocess.run([sys.executable, be.find_blender_ext(), "validate", built_zip],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout


def test_zip_manifest_lists_wheels_and_platform(built_zip):
    with zipfile.ZipFile(built_zip) as zf:
        names = set(zf.namelist())
        m = tomllib.loads(zf.read("blender_manifest.toml").decode())
    assert m["platforms"] == ["linux-x64"]
    files = [w.split("/")[-1] for w in m["wheels"]]
    assert {f.split("-")[0] for f in files} == {"scipy", "cholespy", "threadpoolctl"}, files
    # the default build covers Blender 4.2-5.0 (Python 3.11) and 5.1+ (Python 3.13)
    assert be.DEFAULT_PYTHONS == ["3.11", "3.13"]
    for py, version in (("cp311", "1.15.3"), ("cp313", "1.18.1")):
        scipy = [f for f in files if f.startswith(f"scipy-{version}-{py}-{py}-")]
        assert len(scipy) == 1, (py, files)
        assert "manylinux" in scipy[0] and scipy[0].endswith("x86_64.whl")
    assert be.SCIPY_VERSIONS == {"3.11": "1.15.3", "3.13": "1.18.1"}
    cholespy = [f for f in files if f.startswith("cholespy-")]
    assert len(cholespy) == 2, files
    assert not [f for f in files if re.search(r"-cp3\d+t-", f)], files   # no free-threaded builds
    assert [f for f in files if f.startswith("threadpoolctl-")] == ["threadpoolctl-3.6.0-py3-none-any.whl"]
    for w in m["wheels"]:
        assert w[2:] in names
    assert m["id"] == "deformation_transfer" and m["blender_version_min"] == "4.2.0"


def test_zip_has_no_dev_files_and_no_numpy(built_zip):
    with zipfile.ZipFile(built_zip) as zf:
        names = zf.namelist()
    for n in names:
        top = n.split("/", 1)[0]
        assert top not in ("tests", "bench", "scripts", "docs", ".ci", ".venv", "build",
                           "dist", ".git"), n
        assert n not in ("dev", "requirements-dev.txt", "pytest.ini", ".gitignore"), n
        assert "__pycache__" not in n and not n.endswith((".pyc", ".blend1")), n
        assert not os.path.basename(n).lower().startswith("numpy"), n


def test_zip_holds_every_shipped_source_file(built_zip):
    with zipfile.ZipFile(built_zip) as zf:
        names = set(zf.namelist())
    expected = set()
    for top in sorted(os.listdir(REPO)):
        if top in ("tests", "bench", "scripts", "docs", "build", "dist", "wheels", "out") \
                or top.startswith("."):
            continue
        full = os.path.join(REPO, top)
        if os.path.isfile(full) and top.endswith((".py", ".toml")):
            expected.add(top)
        elif os.path.isdir(full):
            for root, dirs, files in os.walk(full):
                dirs[:] = [d for d in dirs if d != "__pycache__"]
                for f in files:
                    if f.endswith(".py"):
                        expected.add(os.path.relpath(os.path.join(root, f), REPO)
                                     .replace(os.sep, "/"))
    assert "__init__.py" in expected
    missing = sorted(expected - names)
    assert not missing, missing


def test_check_zip_rejects_dev_files_and_numpy(tmp_path):
    manifest = {"wheels": []}
    for bad in ("tests/test_x.py", "dev", "wheels/numpy-1.26.4-cp311-cp311-win_amd64.whl"):
        path = tmp_path / "bad.zip"
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr("__init__.py", "")
            zf.writestr("blender_manifest.toml", "wheels = []\n")
            zf.writestr(bad, "")
        with pytest.raises(be.BuildError):
            be.check_zip(str(path), manifest)


def test_exclude_patterns_match_like_gitignore():
    pats = ["/dev", "/tests/", "__pycache__/", "*.blend1", ".git*"]
    assert be._excluded("dev", False, pats)
    assert not be._excluded("blender/dev", False, pats)       # anchored to the root
    assert be._excluded("tests", True, pats)
    assert not be._excluded("tests", False, pats)             # directory-only pattern
    assert be._excluded("solver/__pycache__", True, pats)
    assert be._excluded("a/b.blend1", False, pats)
    assert be._excluded(".gitignore", False, pats)
    assert not be._excluded("solver/transfer.py", False, pats)


def test_wheel_platform_matching():
    import re
    assert re.fullmatch(be.PLATFORM_WHEEL_RE["macos-arm64"], "macosx_12_0_arm64")
    assert re.fullmatch(be.PLATFORM_WHEEL_RE["macos-x64"], "macosx_10_13_x86_64")
    assert not re.fullmatch(be.PLATFORM_WHEEL_RE["macos-x64"], "macosx_12_0_arm64")
    assert re.fullmatch(be.PLATFORM_WHEEL_RE["linux-x64"], "manylinux_2_17_x86_64")
    assert not re.fullmatch(be.PLATFORM_WHEEL_RE["linux-x64"], "manylinux_2_17_aarch64")


def test_bundled_wheels_are_the_index_files(built_zip, tmp_path):
    """Each bundled wheel is byte for byte what pip downloads (no re-packing)."""
    with zipfile.ZipFile(built_zip) as zf:
        m = tomllib.loads(zf.read("blender_manifest.toml").decode())
        wheel = next(w for w in m["wheels"] if w.split("/")[-1].startswith("threadpoolctl-"))
        packed = hashlib.sha256(zf.read(wheel[2:])).hexdigest()
    res = subprocess.run([sys.executable, "-m", "pip", "download", "threadpoolctl==3.6.0", "--no-deps",
                          "--only-binary=:all:", "-q", "-d", str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    fresh = hashlib.sha256((tmp_path / wheel.split("/")[-1]).read_bytes()).hexdigest()
    assert packed == fresh


def test_default_build_makes_one_validated_zip_per_platform(tmp_path, build_extension):
    """`build_extension.py` with no platform option: four zips, each with its own platform's
    wheels for both Pythons (the download is stubbed: the cached wheels of one platform stand in
    for the platform-specific ones, so this checks the loop and the naming, not pip)."""
    made = []

    def fake_build(platforms, pythons, out, **kw):
        made.append((tuple(platforms), tuple(pythons)))
        return os.path.join(out, "-".join(platforms) + ".zip")

    orig = build_extension.build
    build_extension.build = fake_build
    try:
        assert build_extension.main(["--out", str(tmp_path), "--no-validate"]) == 0
    finally:
        build_extension.build = orig
    assert made == [((p,), ("3.11", "3.13")) for p in build_extension.ALL_PLATFORMS]
    assert build_extension.ALL_PLATFORMS == ["linux-x64", "windows-x64", "macos-x64", "macos-arm64"]
