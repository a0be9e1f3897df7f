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


@pytest.fixture(scope="session", autouse=True)
def cpu_backend():
    """Every test runs on the CPU backend in float32 unless it asks otherwise
    (TI_ARCH=cuda in the environment runs them all on the GPU instead)."""
    return th.init(arch="cpu", precision="f32")


@pytest.fixture
def rng(request):
    """A numpy Generator seeded from the test's name, so each test is reproducible."""
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture
def f64():
    """Run a test in float64, then go back to float32."""
    yield th.init(arch="cpu", precision="f64")
    th.init(arch="cpu", precision="f32")


def _ffmpeg() -> str | None:
    """The ffmpeg that MP4 movies are written with, or None."""
    from taichi_heaplets import render
    return render.ffmpeg_exe()


def pytest_configure(config):
    config.addinivalue_line("markers", "ffmpeg: writes MP4 movies; skipped when no ffmpeg is found "
                                       "(imageio-ffmpeg not installed)")


def pytest_report_header(config):
    return (f"taichi_heaplets: TI_ARCH={os.environ.get('TI_ARCH', '(unset: cpu)')}, "
            f"ffmpeg: {_ffmpeg() or 'none (tests marked ffmpeg skip)'}")


def pytest_collection_modifyitems(config, items):
    if _ffmpeg() is not None:
        return
    skip = pytest.mark.skip(reason="no ffmpeg: imageio-ffmpeg is not installed, so MP4 movies fall back to GIF")
    for item in items:
        if item.get_closest_marker("ffmpeg") is not None:
            item.add_marker(skip)
