#!/usr/bin/env python3
"""Build the installable Blender extension zips of deformation_transfer.

    python scripts/build_extension.py [--platforms linux-x64 windows-x64 macos-x64 macos-arm64]
                                      [--python-versions 3.11 3.13] [--out dist/] [--no-validate]

By default it builds one zip per platform (Linux x64, Windows x64, macOS x64 and arm64), each
with the wheels for Python 3.11 (Blender 4.2-5.0) and Python 3.13 (Blender 5.1 and later), so
every supported Blender installs it and any other Blender refuses it at install.

Steps, per platform:
1. download the scipy wheels, and the optional cholespy and threadpoolctl (binary only, no
   dependencies, so never numpy: Blender ships it; never free-threaded ``cp313t`` builds), for
   every requested Python version into the git-ignored ``wheels/`` cache, exactly as the
   package index serves them (a wheel already there is reused; nothing is downloaded then);
2. copy the source tree, minus the manifest's ``[build] paths_exclude_pattern``, into a staging
   folder ``build/stage/deformation_transfer/`` with the wheels under ``wheels/`` and a manifest
   copy that lists ``platforms`` and ``wheels``;
3. build the zip with Blender's own extension tool (``blender_ext.py build``, shipped inside the
   ``bpy`` wheel as ``bl_pkg/cli/blender_ext.py``; ``--blender EXE`` uses
   ``EXE --command extension build`` instead);
4. validate the zip with the same tool and check that it holds no development files and no numpy.

One zip path per line is printed on stdout, the last one for the last platform.  Exit status 0
on success, 1 on a build/validation failure, 2 on bad arguments.  Runs with Python 3.11+.
"""

from __future__ import annotations

import argparse
import fnmatch
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: Python versions bundled by default: 3.11 is the Python of Blender 4.2-5.0, 3.13 of 5.1 and later.
DEFAULT_PYTHONS = ["3.11", "3.13"]
#: scipy per Python.  Blender 4.2-5.0 ship numpy 1.x: scipy 1.15.x accepts numpy >= 1.23.5 (and
#: < 2.5); Blender 5.1+ ship numpy 2.x: scipy 1.18.x accepts numpy >= 2.0 and < 2.8 (bpy 5.3.1
#: installs numpy 2.5.5, which makes scipy 1.15 warn).  These are the requirements-dev pins.
SCIPY_VERSIONS = {"3.11": "1.15.3", "3.13": "1.18.1"}
CHOLESPY_VERSION = "2.2.0"
THREADPOOLCTL_VERSION = "3.6.0"

#: Blender platform -> the pip ``--platform`` tags asked for (first published match is used).
PLATFORM_PIP_TAGS: dict[str, list[str]] = {
    "linux-x64": ["manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    # pip takes these as "this macOS or older": Blender 4.2+ needs macOS 11.2, so any wheel
    # built for 11.0 or earlier loads on every Mac that runs a supported Blender
    "macos-x64": ["macosx_11_0_x86_64"],
    "macos-arm64": ["macosx_12_0_arm64"],
}
#: Blender platform -> regular expression on a wheel's platform tag.
PLATFORM_WHEEL_RE: dict[str, str] = {
    "linux-x64": r"manylinux[0-9_]*_x86_64|manylinux2014_x86_64",
    "windows-x64": r"win_amd64",
    "macos-x64": r"macosx_\d+_\d+_(x86_64|universal2)",
    "macos-arm64": r"macosx_\d+_\d+_(arm64|universal2)",
}
#: Further tags accepted for the optional packages (cholespy publishes manylinux_2_28 wheels).
EXTRA_PIP_TAGS: dict[str, list[str]] = {
    "linux-x64": ["manylinux_2_28_x86_64"],
}
ALL_PLATFORMS = list(PLATFORM_PIP_TAGS)

#: Paths that must never appear inside the zip (checked after the build).
FORBIDDEN_TOP = ("tests/", "bench/", "scripts/", "docs/", ".ci/", ".venv/", "build/", "dist/",
                 ".git")
FORBIDDEN_FILES = ("dev", "requirements-dev.txt", "pytest.ini", ".gitignore")


class BuildError(RuntimeError):
    """A build step failed; the message is one line for the user."""


def log(msg: str) -> None:
    print(f"[build_extension] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- wheels

def _py_tag(version: str) -> str:
    major, minor = version.split(".")[:2]
    return f"cp{major}{minor}"


#: Bundled packages: (name, version or {python: version}, kind). scipy is required; cholespy
#: (CHOLMOD, the fast sparse Cholesky) and threadpoolctl (one BLAS thread around SuperLU's
#: back-substitution) are optional speed-ups the core uses when importable, so a platform without
#: a cholespy wheel still builds.
BUNDLED = [
    ("scipy", SCIPY_VERSIONS, "binary"),
    ("cholespy", CHOLESPY_VERSION, "optional"),
    ("threadpoolctl", THREADPOOLCTL_VERSION, "pure"),
]


def scipy_version(python: str) -> str:
    try:
        return SCIPY_VERSIONS[python]
    except KeyError:
        raise BuildError(f"no scipy version chosen for Python {python} "
                         f"(supported: {', '.join(SCIPY_VERSIONS)})") from None


def _version_for(version, python: str | None) -> str:
    if isinstance(version, dict):
        return scipy_version(python) if version is SCIPY_VERSIONS else version[python]
    return version


def _cache_dir(wheels_dir: str, name: str, version: str, platform: str | None, py: str | None) -> str:
    leaf = f"{name}-{version}" + (f"-{platform}-py{py}" if platform else "")
    return os.path.join(wheels_dir, leaf)


def _cached(folder: str) -> str | None:
    found = sorted(glob.glob(os.path.join(folder, "*.whl")))
    return found[0] if found else None


def _download(name: str, version: str, folder: str, platform: str | None, py: str | None) -> str | None:
    """pip-download one wheel into ``folder``; returns its path, or None if none is published."""
    os.makedirs(folder, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", f"{name}=={version}", "--only-binary=:all:",
           "--no-deps", "--disable-pip-version-check", "-q", "-d", folder]
    if platform is not None:
        # explicit ABIs: the GIL build's own ABI and the stable ABI, never free-threaded (cp313t)
        cmd += ["--python-version", py, "--implementation", "cp",
                "--abi", _py_tag(py), "--abi", "abi3", "--abi", "none"]
        for tag in PLATFORM_PIP_TAGS[platform] + EXTRA_PIP_TAGS.get(platform, []):
            cmd += ["--platform", tag]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-1:] or ["?"]
        log(f"pip download of {name} for {platform or 'any platform'}/py{py or '-'} failed: {tail[0]}")
        return None
    return _cached(folder)


def fetch_wheels(platforms: list[str], pythons: list[str], wheels_dir: str) -> list[str]:
    """Return the wheel paths to bundle (per platform and Python), downloading missing ones."""
    os.makedirs(wheels_dir, exist_ok=True)
    out = []
    for name, versions, kind in BUNDLED:
        targets = [(None, None)] if kind == "pure" else [(p, py) for p in platforms for py in pythons]
        for platform, py in targets:
            version = _version_for(versions, py)
            folder = _cache_dir(wheels_dir, name, version, platform, py)
            path = _cached(folder)
            if path is None:
                log(f"downloading {name}=={version} for {platform or 'any platform'}, Python {py or 'any'}")
                path = _download(name, version, folder, platform, py)
            if path is None:
                if kind == "optional":
                    log(f"no {name} wheel for {platform}/py{py}: that platform uses the SuperLU backend")
                    continue
                raise BuildError(f"pip downloaded no {name} wheel matching {platform or 'any'}/py{py or '-'}")
            out.append(path)
    for path in out:
        base = os.path.basename(path).lower()
        if base.startswith("numpy-"):
            raise BuildError("refusing to bundle numpy: Blender ships its own")
        if re.search(r"-cp3\d+t-", base):
            raise BuildError(f"refusing to bundle the free-threaded wheel {base}")
    return list(dict.fromkeys(out))


# --------------------------------------------------------------------------- staging

def _excluded(rel: str, is_dir: bool, patterns: list[str]) -> bool:
    """gitignore-like match used by Blender's builder: '/x' anchored, 'x/' directories only."""
    name = rel.rsplit("/", 1)[-1]
    for pat in patterns:
        dir_only = pat.endswith("/")
        p = pat.rstrip("/")
        if dir_only and not is_dir:
            continue
        if p.startswith("/"):
            if fnmatch.fnmatchcase(rel, p[1:]):
                return True
        elif fnmatch.fnmatchcase(name, p) or ("/" in p and fnmatch.fnmatchcase(rel, p)):
            return True
    return False


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        if not v:
            return "[]"
        return "[\n" + "".join(f"  {_toml_value(x)},\n" for x in v) + "]"
    raise BuildError(f"manifest value of unsupported type {type(v).__name__}")


def dump_manifest(data: dict) -> str:
    """Write the (flat: scalars, lists, one level of tables) manifest as TOML."""
    lines = []
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    for k, v in data.items():
        if k not in tables:
            lines.append(f"{k} = {_toml_value(v)}")
    for name, table in tables.items():
        lines.append("")
        lines.append(f"[{name}]")
        for k, v in table.items():
            if isinstance(v, dict):
                raise BuildError(f"nested table [{name}.{k}] in manifest is not supported")
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def stage(src: str, stage_dir: str, wheel_paths: list[str], platforms: list[str]) -> dict:
    """Copy the shippable source files and the wheels to stage_dir; return the staged manifest."""
    with open(os.path.join(src, "blender_manifest.toml"), "rb") as fh:
        manifest = tomllib.load(fh)
    patterns = list(manifest.get("build", {}).get("paths_exclude_pattern", []))
    if os.path.isdir(stage_dir):
        shutil.rmtree(stage_dir)
    os.makedirs(stage_dir)
    for root, dirs, files in os.walk(src):
        rel_root = os.path.relpath(root, src).replace(os.sep, "/")
        rel_root = "" if rel_root == "." else rel_root + "/"
        dirs[:] = sorted(d for d in dirs if not _excluded(rel_root + d, True, patterns))
        for f in files:
            rel = rel_root + f
            if rel == "blender_manifest.toml" or _excluded(rel, False, patterns):
                continue
            dst = os.path.join(stage_dir, rel)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            shutil.copy2(os.path.join(root, f), dst)
    wheels_stage = os.path.join(stage_dir, "wheels")
    os.makedirs(wheels_stage, exist_ok=True)
    rel_wheels = []
    for path in wheel_paths:
        dst = os.path.join(wheels_stage, os.path.basename(path))
        try:
            os.link(path, dst)
        except OSError:
            shutil.copy2(path, dst)
        rel_wheels.append("./wheels/" + os.path.basename(path))
    manifest["platforms"] = list(platforms)
    manifest["wheels"] = rel_wheels
    build = dict(manifest.get("build", {}))
    build["paths_exclude_pattern"] = [p for p in patterns if p.strip("/") != "wheels"]
    manifest["build"] = build
    # tables last, keys in the committed order
    ordered = {k: v for k, v in manifest.items() if not isinstance(v, dict)}
    ordered.update({k: v for k, v in manifest.items() if isinstance(v, dict)})
    with open(os.path.join(stage_dir, "blender_manifest.toml"), "w", encoding="utf-8") as fh:
        fh.write(dump_manifest(ordered))
    return ordered


# --------------------------------------------------------------------------- Blender's tool

def find_blender_ext() -> str:
    """Path of Blender's extension CLI (``bl_pkg/cli/blender_ext.py``) inside the bpy wheel."""
    env = os.environ.get("BLENDER_EXT")
    if env:
        return env
    spec = importlib.util.find_spec("bpy")
    roots = list(spec.submodule_search_locations or []) if spec else []
    for root in roots:
        hits = sorted(glob.glob(os.path.join(
            root, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")))
        if hits:
            return hits[-1]
    raise BuildError("Blender's blender_ext.py not found: install bpy (./dev setup), "
                     "set BLENDER_EXT=/path/to/blender_ext.py, or pass --blender EXE")


def ext_command(blender: str | None, *args: str) -> list[str]:
    if blender:
        return [blender, "-b", "--factory-startup", "--command", "extension", *args]
    return [sys.executable, find_blender_ext(), *args]


def run_tool(cmd: list[str], what: str) -> str:
    res = subprocess.run(cmd, capture_output=True, text=True)
    text = (res.stdout + res.stderr).strip()
    if res.returncode != 0:
        raise BuildError(f"{what} failed: " + " | ".join(text.splitlines()[-5:]))
    return text


def check_zip(zip_path: str, manifest: dict) -> None:
    """Our own checks on top of Blender's validator."""
    with zipfile.ZipFile(zip_path) as zf:
        names = zf.namelist()
        bad = [n for n in names
               if n.startswith(FORBIDDEN_TOP) or n in FORBIDDEN_FILES
               or "__pycache__/" in n or n.endswith(".pyc")]
        if bad:
            raise BuildError(f"zip holds development files: {', '.join(bad[:5])}")
        numpy = [n for n in names if os.path.basename(n).lower().startswith("numpy")]
        if numpy:
            raise BuildError(f"zip holds numpy: {numpy[0]}")
        for rel in manifest["wheels"]:
            if rel[2:] not in names:
                raise BuildError(f"zip is missing the wheel {rel}")
        for required in ("__init__.py", "blender_manifest.toml"):
            if required not in names:
                raise BuildError(f"zip is missing {required}")
        packed = tomllib.loads(zf.read("blender_manifest.toml").decode("utf-8"))
        if packed.get("wheels") != manifest["wheels"]:
            raise BuildError("packed manifest's wheels list differs from the staged one")


# --------------------------------------------------------------------------- main

def build(platforms: list[str], pythons: list[str], out_dir: str, validate: bool = True,
          blender: str | None = None, wheels_dir: str | None = None,
          src: str = REPO, stage_root: str | None = None) -> str:
    """Build (and validate) the zip from the source tree `src`; return the zip's path.

    Wheels are cached in `wheels_dir` (default ``src/wheels``); the staging copy goes to
    ``stage_root/deformation_transfer`` (default ``src/build/stage``).
    """
    t0 = time.perf_counter()
    wheels_dir = wheels_dir or os.path.join(src, "wheels")
    wheel_paths = fetch_wheels(platforms, pythons, wheels_dir)
    t1 = time.perf_counter()
    stage_dir = os.path.join(stage_root or os.path.join(src, "build", "stage"),
                             "deformation_transfer")
    manifest = stage(src, stage_dir, wheel_paths, platforms)
    os.makedirs(out_dir, exist_ok=True)
    name = f"{manifest['id']}-{manifest['version']}"
    if sorted(platforms) != sorted(ALL_PLATFORMS):
        name += "-" + "-".join(p.replace("-", "_") for p in platforms)
    zip_path = os.path.abspath(os.path.join(out_dir, name + ".zip"))
    if os.path.exists(zip_path):
        os.remove(zip_path)
    run_tool(ext_command(blender, "build", "--source-dir", stage_dir,
                         "--output-filepath", zip_path), "blender_ext build")
    if not os.path.isfile(zip_path):
        raise BuildError(f"Blender's builder wrote no {zip_path}")
    t2 = time.perf_counter()
    check_zip(zip_path, manifest)
    if validate:
        run_tool(ext_command(blender, "validate", zip_path), "blender_ext validate")
    t3 = time.perf_counter()
    size = os.path.getsize(zip_path) / 2**20
    log(f"{zip_path}: {size:.1f} MiB, platforms {', '.join(platforms)}; wheels {t1 - t0:.1f} s, "
        f"build {t2 - t1:.1f} s, checks{' + validate' if validate else ''} {t3 - t2:.1f} s")
    return zip_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--platforms", nargs="+", default=ALL_PLATFORMS, choices=ALL_PLATFORMS,
                    metavar="PLATFORM", help=f"Blender platforms (default: all: "
                    f"{' '.join(ALL_PLATFORMS)})")
    ap.add_argument("--python-versions", nargs="+", default=DEFAULT_PYTHONS, metavar="X.Y",
                    help="Python versions to bundle wheels for (default: 3.11 3.13, the Pythons "
                    "of Blender 4.2-5.0 and of 5.1 and later)")
    ap.add_argument("--out", default=os.path.join(REPO, "dist"), help="output folder (dist/)")
    ap.add_argument("--wheels-dir", default=None, help="wheel cache (default: wheels/)")
    ap.add_argument("--no-validate", action="store_true", help="skip Blender's validator")
    ap.add_argument("--blender", default=None, metavar="EXE",
                    help="use EXE --command extension build/validate instead of the bpy copy")
    args = ap.parse_args(argv)
    for py in args.python_versions:
        if not re.fullmatch(r"3\.\d+", py):
            ap.error(f"--python-versions: expected X.Y, got {py!r}")
    platforms = list(dict.fromkeys(args.platforms))
    pythons = list(dict.fromkeys(args.python_versions))
    try:
        for py in pythons:
            scipy_version(py)
        # one zip per platform: each holds only its own wheels (for every Python)
        for platform in platforms:
            path = build([platform], pythons, args.out, validate=not args.no_validate,
                         blender=args.blender, wheels_dir=args.wheels_dir)
            print(path, flush=True)
    except BuildError as exc:
        print(f"build_extension: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
