"""Shared test set-up: makes the helper modules in tests/ (mesh builders, scene builders) importable
under pytest's importlib import mode."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import shutil  # noqa: E402

import pytest  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: which ./dev lane runs the suite ("current" or "4.2"; "" when pytest is run by hand)
LANE = os.environ.get("DT_TEST_LANE", "")


def _build_extension_module():
    sys.path.insert(0, os.path.join(REPO, "scripts"))
    try:
        import build_extension
    finally:
        sys.path.pop(0)
    return build_extension


@pytest.fixture(scope="session")
def build_extension():
    """scripts/build_extension.py as a module."""
    return _build_extension_module()


@pytest.fixture(scope="session")
def wheel_cache(tmp_path_factory):
    """A temporary wheel cache for test builds, seeded from the checkout's ``wheels/`` (hard
    links: the checkout is only read, never written); missing wheels are downloaded into it."""
    wheels = tmp_path_factory.mktemp("wheel_cache") / "wheels"
    cache = os.path.join(REPO, "wheels")
    if os.path.isdir(cache):
        shutil.copytree(cache, wheels, copy_function=os.link)
    return str(wheels)


@pytest.fixture(scope="session")
def default_zip(tmp_path_factory, build_extension, wheel_cache):
    """The default build for linux-x64 (wheels for every supported Python), made entirely under
    temporary folders."""
    tmp = tmp_path_factory.mktemp("default_zip")
    return build_extension.build(["linux-x64"], build_extension.DEFAULT_PYTHONS, str(tmp / "dist"),
                                 validate=True, wheels_dir=wheel_cache, stage_root=str(tmp / "stage"))


def pytest_sessionfinish(session, exitstatus):
    session.config._dt_exitstatus = int(exitstatus)


def pytest_unconfigure(config):
    bpy = sys.modules.get("bpy")
    if bpy is not None and tuple(bpy.app.version[:2]) == (4, 2):
        # bpy 4.2's *module* build segfaults at interpreter exit once a registered property holds
        # a Python callback (a PointerProperty poll): its C exit handlers free the RNA types after
        # Python is finalised (gdb: bpy_class_free -> PyGILState_Ensure without an interpreter).
        # 4.3+ and the real Blender binary exit cleanly. Every result is reported by now.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(getattr(config, "_dt_exitstatus", 0))


@pytest.fixture(scope="module")
def registered():
    """The add-on registered from the source tree for one test module (``pytestmark =
    pytest.mark.usefixtures("registered")``), unregistered after its last test."""
    import deformation_transfer
    deformation_transfer.register()
    yield
    deformation_transfer.unregister()


@pytest.fixture
def frame_readers(monkeypatch):
    """The names of the objects ``blender.geometry.frame_reader`` is entered for during a test, in
    order (a job should make one reader for all its batches)."""
    from deformation_transfer.blender import geometry
    names = []
    real = geometry.frame_reader

    def counted(*a, **kw):
        names.append(a[2].name)
        return real(*a, **kw)
    monkeypatch.setattr(geometry, "frame_reader", counted)
    return names
