"""Shared fixtures: headless matplotlib, a seeded rng, the CPU backend, the `slow` mark,
and the `ffmpeg` mark (tests that write MP4 movies skip, with the reason, where no
ffmpeg is found: imageio-ffmpeg not installed and no IMAGEIO_FFMPEG_EXE).

The arch: every test runs on the CPU unless TI_ARCH is set (``TI_ARCH=cuda python -m
pytest`` runs them on the GPU: ``backend.init`` lets TI_ARCH override every arch asked
for); pytest's header names the arch in use."""
import atexit
import os
import shutil
import sys
import tempfile
import zlib

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# Taichi's on-disk kernel cache of this pytest run only (shared with the tests'
# subprocesses through the environment): the tests never load kernels compiled by
# another version of the code.
if "TI_OFFLINE_CACHE_FILE_PATH" not in os.environ:
    os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = tempfile.mkdtemp(prefix="heaplets-tests-ticache-")
    atexit.register(shutil.rmtree, os.environ["TI_OFFLINE_CACHE_FILE_PATH"], ignore_errors=True)
sys.path.insert(0, os.path.dirname(__file__))   # tests/helpers.py

import taichi_heaplets as th  # noqa: E402


def precision_of(item) -> str:
    """The precision a test runs in: its ``precision`` parameter where it has one, float64
    where it asks for the ``f64`` fixture, else float32."""
    callspec = getattr(item, "callspec", None)
    if callspec is not None and callspec.params.get("precision") in ("f32", "f64"):
        return callspec.params["precision"]
    return "f64" if "f64" in getattr(item, "fixturenames", ()) else "f32"


@pytest.fixture(autouse=True)
def cpu_backend(request):
    """Every test runs on the CPU backend in its precision (``precision_of``; TI_ARCH=cuda
    in the environment runs them all on the GPU instead). The backend is not put back
    after a test, and one in the right precision is kept as it is (a module may run on
    one thread, as its sweeps' runs do). A change restarts Taichi, which then compiles
    every kernel again (seconds), so pytest_collection_modifyitems runs each module's
    float32 tests before its float64 ones: about two restarts per module instead of two
    per float64 test."""
    want = precision_of(request.node)
    current = th.backend.current_or_none()
    if current is not None and current.precision == want:
        return current          # on the threads a module's own fixture chose (test_sweep: one, as its runs)
    return th.init(arch="cpu", precision=want)


@pytest.fixture
def rng(request):
    """A numpy Generator seeded from the test's name, so each test is reproducible."""
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture
def f64(cpu_backend):
    """Run a test in float64 (``cpu_backend`` has started it so)."""
    return cpu_backend


def _ffmpeg() -> str | None:
    """The ffmpeg that MP4 movies are written with, or None."""
    from taichi_heaplets import render
    return render.ffmpeg_exe()


#: the most worker processes a run starts by itself (pytest-xdist, in the test extra)
MAX_WORKERS = 4


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:          # not on Linux
        return os.cpu_count() or 1


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """Where pytest-xdist is installed and no ``-n`` was given, the modules run in
    min(cores, MAX_WORKERS) worker processes, a module to a worker (``--dist loadfile``: its
    module fixtures and its float32-then-float64 order stay as in one process). Much of the
    suite keeps one core busy at a time (Taichi compiles a kernel on one, and small lattices
    relax on one thread), so two workers on two cores take it from about ten minutes to
    about six. ``-n 0`` runs it in this process, as do
    a run of one module or of single tests (``path::test``), ``--pdb``, and a worker itself."""
    option = config.option
    if getattr(option, "numprocesses", "absent") is not None or os.environ.get("PYTEST_XDIST_WORKER"):
        return                      # no xdist, or -n given, or this is a worker
    args = [str(a) for a in config.args]
    if option.usepdb or any("::" in a for a in args) or (len(args) == 1 and args[0].endswith(".py")):
        return
    workers = min(_cores(), MAX_WORKERS)
    if workers > 1:
        option.numprocesses = workers
        if option.dist == "no":
            option.dist = "loadfile"


def pytest_configure(config):
    config.addinivalue_line("markers", "ffmpeg: writes MP4 movies; skipped when no ffmpeg is found "
                                       "(imageio-ffmpeg not installed)")


def pytest_report_header(config):
    return (f"taichi_heaplets: TI_ARCH={os.environ.get('TI_ARCH', '(unset: cpu)')}, "
            f"ffmpeg: {_ffmpeg() or 'none (tests marked ffmpeg skip)'}")


def pytest_collection_modifyitems(config, items):
    modules: dict[str, int] = {}
    for item in items:
        modules.setdefault(item.module.__name__, len(modules))
    items.sort(key=lambda item: (modules[item.module.__name__], precision_of(item) == "f64"))  # stable
    if _ffmpeg() is not None:
        return
    skip = pytest.mark.skip(reason="no ffmpeg: imageio-ffmpeg is not installed, so MP4 movies fall back to GIF")
    for item in items:
        if item.get_closest_marker("ffmpeg") is not None:
            item.add_marker(skip)
