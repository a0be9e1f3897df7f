import os

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import backend
from helpers import python_child


on_host = pytest.mark.skipif(os.environ.get("TI_ARCH", "cpu") not in ("cpu", "x64", "arm64"),
                             reason="TI_ARCH moves every init to another arch")


@on_host
def test_same_settings_are_harmless_and_other_settings_reinitialise():
    a = th.init(arch="cpu", precision="f32")
    assert th.init(arch="cpu", precision="f32") is a
    assert a.arch == "x64" or a.arch == "arm64"
    b = th.init(arch="cpu", precision="f64")
    assert b.precision == "f64" and b is not a
    sim = th.Simulation((6, 6), th.ModelParams(tapping_intensity=1.0))
    assert sim.heights().dtype.name == "float64"
    th.init(arch="cpu", precision="f32")
    sim = th.Simulation((6, 6), th.ModelParams(tapping_intensity=1.0))
    assert sim.heights().dtype.name == "float32"


@on_host
def test_ndarrays_that_outlive_a_reset_leave_the_new_runtime_alone():
    """Taichi 1.7.4 frees an ndarray through the runtime current when its Python object
    dies; without the detach in ``init`` about one of these 200 new ndarrays was freed
    by an old one sharing its address, and its launch failed ("argument not found")."""
    import gc

    import numpy as np
    import taichi as ti
    from taichi_heaplets.kernels.lattice import copy_out_2d
    old = [backend.ndarray(ti.f32, (7, 5)) for _ in range(200)]
    th.init(arch="cpu", precision="f64")
    try:
        new = [backend.ndarray(ti.f64, (7, 5)) for _ in range(200)]
        for i, a in enumerate(new):
            a.from_numpy(np.full((7, 5), float(i)))
        del old
        gc.collect()
        out = np.empty((7, 5))
        for i, a in enumerate(new):
            copy_out_2d(a, out)
            assert (out == i).all()
    finally:
        th.init(arch="cpu", precision="f32")


@pytest.mark.parametrize("kwargs, message", [
    (dict(arch="tpu"), "arch = 'tpu' is not allowed; choose one of 'auto', 'cpu', 'gpu', 'cuda', 'vulkan'"),
    (dict(precision="f16"), "precision = 'f16' is not allowed; choose 'f32' or 'f64'"),
    (dict(threads=0), "threads = 0 is out of range; allowed: None or an integer >= 1"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError) as e:
        th.init(**kwargs)
    assert str(e.value) == message


def test_current_or_none_starts_nothing():
    code = ("from taichi_heaplets import backend as b; none = b.current_or_none(); got = b.init('cpu'); "
            "print(none is None, b.current_or_none() is got is b.current())")
    out = python_child(code)
    assert out.stdout.split()[-2:] == ["True", "True"]


def test_check_available_names_an_arch_that_is_not_there_without_starting_taichi(monkeypatch):
    monkeypatch.delenv("TI_ARCH", raising=False)
    monkeypatch.setattr(backend, "available_archs", lambda: ["cpu"])
    before = backend.generation()
    backend.check_available("cpu")
    with pytest.raises(backend.ArchUnavailable, match=r"^arch = 'cuda' is not available on this machine: no CUDA"):
        backend.check_available("cuda")
    with pytest.raises(ValueError, match=r"^arch = 'tpu' is not allowed; choose one of 'auto', 'cpu'"):
        backend.check_available("tpu")
    assert backend.generation() == before


def test_auto_reports_what_it_got():
    code = "import taichi_heaplets as th; b = th.init('auto'); print(b.arch, b.requested)"
    out = python_child(code)
    arch, requested = out.stdout.split()[-2:]
    assert requested == "auto"
    assert arch == ("cuda" if backend.auto_arch() == "cuda" else arch) and arch in ("x64", "arm64", "cuda")


def test_ti_arch_overrides_and_is_logged():
    code = ("import logging, taichi_heaplets as th; logging.basicConfig(level=logging.INFO); "
            "b = th.init('auto'); print('GOT', b.arch)")
    env = dict(os.environ, TI_ARCH="cpu")
    out = python_child(code, env=env)
    assert "overrides arch='auto'" in out.stderr
    assert "GOT x64" in out.stdout or "GOT arm64" in out.stdout


def test_unknown_ti_arch_is_a_clear_error():
    code = "import taichi_heaplets as th; th.init('cpu')"
    env = dict(os.environ, TI_ARCH="tpu")
    out = python_child(code, env=env, returncode=1)
    assert "ValueError: TI_ARCH = 'tpu' is not a Taichi arch" in out.stderr


@on_host
def test_a_simulation_made_before_a_reinit_says_the_backend_was_reinitialised():
    """Before: an empty TaichiIndexError (or worse) from the freed fields."""
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12.0), seed=1)
    before = backend.generation()
    th.init(arch="cpu", precision="f64")
    try:
        assert backend.generation() == before + 1
        for use in (sim.tap, sim.relax, sim.step, sim.heights, sim.measure, sim.state, lambda: sim.run(1),
                    lambda: sim.set_heights(np.zeros((8, 8)))):
            with pytest.raises(backend.BackendResetError) as e:
                use()
            assert str(e.value).startswith("this Simulation was made before taichi_heaplets.init() re-initialised "
                                           "the backend (now x64, f64)") or "(now arm64, f64)" in str(e.value)
        fresh = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12.0), seed=1)
        fresh.step()
        assert th.init(arch="cpu", precision="f64") is backend.current() and backend.generation() == before + 1
        fresh.step()                                # the same settings again: no reset, the fields live on
    finally:
        th.init(arch="cpu", precision="f32")


def test_device_bytes_counts_the_live_arrays():
    import gc
    th.init(arch="cpu", precision="f32")
    gc.collect()
    before = th.backend.device_bytes()
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12.0), seed=1)
    grown = th.backend.device_bytes() - before
    assert grown >= 3 * 16 * 16 * 4          # at least the field, its second buffer and the scatter's counts
    assert grown % 4 == 0
    del sim
    gc.collect()
    assert th.backend.device_bytes() == before


def test_all_cores_asked_by_number_is_the_same_backend():
    """threads = the core count is Taichi's default (None): no restart, which would compile
    every kernel again; another count restarts."""
    import os
    a = th.init(arch="cpu", precision="f32")
    assert th.init(arch="cpu", precision="f32", threads=os.cpu_count()) is a
    if os.cpu_count() > 1:
        b = th.init(arch="cpu", precision="f32", threads=1)
        assert b is not a and b.threads == 1
    th.init(arch="cpu", precision="f32")


def test_more_threads_than_cores_is_warned_of_once():
    cores = os.cpu_count()
    code = ("import logging, taichi_heaplets as th; logging.basicConfig(level=logging.WARNING); "
            f"th.init('cpu', threads={cores + 2}); th.init('cpu', threads=1); th.init('cpu', threads={cores + 2}); "
            f"th.init('cpu', threads={cores})")
    err = python_child(code).stderr
    said = f"threads = {cores + 2} is more than this machine's {cores} cores"
    assert err.count(said) == 1 and "threads = 1 is" not in err and f"threads = {cores} is" not in err


def test_taichis_start_line_goes_to_the_log_not_to_stdout():
    code = ("import logging, taichi_heaplets as th; logging.basicConfig(level=logging.INFO); "
            "th.init('cpu'); print('DONE')")
    out = python_child(code)
    assert "Starting on arch" not in out.stdout and out.stdout.rstrip().endswith("DONE")
    assert "[Taichi] Starting on arch=" in out.stderr and "on Taichi 1." in out.stderr
