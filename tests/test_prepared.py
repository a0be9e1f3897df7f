"""Prepared launches (kernels.prepared) against Taichi's own calls: the same fields bit for
bit in every scheme, peak rule and layout; entries that go with their ndarrays; a
restart of Taichi that drops them all."""
import gc
import warnings

import numpy as np
import pytest
import taichi as ti
from helpers import python_child

import taichi_heaplets as th
from taichi_heaplets.kernels import lattice, peaks, prepared, tap


def _run(scheme: str, peak_rule: str, layout=None, replicas: int = 1, taps: int = 6):
    model = th.ModelParams(tapping_intensity=14.4, peak_rule=peak_rule)
    sim = th.Simulation((24, 24), model, th.SolverParams(scheme=scheme),
                        seed=list(range(1, replicas + 1)) if replicas > 1 else 3)
    if layout is not None:
        sim.set_layout(layout)
    iterations, measures = [], []
    for _ in range(taps):
        iterations.append(np.atleast_1d(sim.step()).copy())
        measures.append(sim.measure())
    return sim.heights(), np.concatenate(iterations), measures


def _entries_made(monkeypatch) -> list:
    """The names of the kernels whose entries are made from now on (``Prepared._prepare``)."""
    made = []
    keep = prepared.Prepared._prepare

    def counted(self, key, args):
        made.append(self.__name__)
        return keep(self, key, args)

    monkeypatch.setattr(prepared.Prepared, "_prepare", counted)
    return made


def _both(monkeypatch, *args, **kwargs):
    """The run with Taichi's calls, then with prepared launches, whose new entries (one per
    kernel and buffer set: the Simulation is new) show that it used them."""
    made = _entries_made(monkeypatch)
    monkeypatch.setattr(prepared, "ENABLED", False)
    plain = _run(*args, **kwargs)
    assert not made
    monkeypatch.setattr(prepared, "ENABLED", True)
    fast = _run(*args, **kwargs)
    if prepared.available(th.backend.current()):
        assert {"scatter", "start", "measures"} <= set(made), made
    return plain, fast


def _prepared_here():
    if not prepared.available(th.backend.current()):
        pytest.skip("prepared launches are off on this backend (a GPU, or Taichi other than 1.7)")


def _same(plain, fast):
    np.testing.assert_array_equal(plain[0], fast[0])
    np.testing.assert_array_equal(plain[1], fast[1])
    for a, b in zip(plain[2], fast[2]):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("scheme", ["explicit", "rkl2", "rkl1"])
@pytest.mark.parametrize("peak_rule", ["nearest", "window", "ascent"])
def test_prepared_launches_give_taichis_fields(monkeypatch, scheme, peak_rule):
    plain, fast = _both(monkeypatch, scheme, peak_rule)
    assert plain[1].sum() > 0
    _same(plain, fast)


@pytest.mark.parametrize("layout", [lattice.SERIAL, lattice.ROWS, lattice.REPLICAS])
@pytest.mark.parametrize("scheme", ["explicit", "rkl1"])
def test_prepared_launches_in_every_layout_and_batch(monkeypatch, layout, scheme):
    _same(*_both(monkeypatch, scheme, "nearest", layout=layout, replicas=3, taps=4))


def test_an_entry_goes_with_its_ndarrays():
    """A Simulation's taps launch through entries of their own (its ndarrays), which are
    dropped when it is freed."""
    _prepared_here()
    gc.collect()
    kernels = (tap.scatter, peaks.nearest, peaks.nearest_on_lanes)

    def entries():
        return [len(k._entries) for k in kernels]
    before = entries()
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12), seed=1)
    sim.step()
    sim.step()
    lanes = sim.plan.lifted_tap          # n_T on the relaxation's lifted buffers (CPUs)
    assert entries() == [before[0] + 1, before[1] + (not lanes), before[2] + lanes]
    del sim
    gc.collect()
    assert entries() == before


def test_a_restart_drops_every_entry():
    """Taichi restarted twice in one process (float32, float64, float32) while Simulations
    of the old runtimes are alive: their entries are dropped at each restart, the process
    exits cleanly, and the last run repeats the first bit for bit; in Taichi's debug mode
    every launch is Taichi's own call; a restart by ti.reset itself (not through
    backend.init) drops the entries too."""
    _prepared_here()
    code = """
import numpy as np
import taichi_heaplets as th
from taichi_heaplets.kernels import tap

kept = []      # the Simulations stay alive across the restarts: their entries must not

def run():
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12), seed=1)
    for _ in range(3):
        sim.step()
    kept.append(sim)
    return sim.heights()

th.init(arch="cpu", precision="f32")
first = run()
assert tap.scatter._entries
th.init(arch="cpu", precision="f64")
assert not tap.scatter._entries
run()
th.init(arch="cpu", precision="f32")
assert len(tap.scatter._entries) == 0
np.testing.assert_array_equal(run(), first)
th.init(arch="cpu", precision="f32", debug=True)     # Taichi's checks: its own calls
np.testing.assert_array_equal(run(), first)
assert len(tap.scatter._entries) == 0

import taichi as ti
from taichi_heaplets.kernels import lattice

def copied(values):        # NumPy arrays only: the same entry's key before and after the reset
    out = np.zeros(4, np.float32)
    lattice.copy_out_1d(np.asarray(values, np.float32), out)
    lattice.copy_out_1d(np.asarray(values, np.float32), out)
    return out

th.init(arch="cpu", precision="f32")
assert copied([1, 2, 3, 4]).tolist() == [1, 2, 3, 4]
assert len(lattice.copy_out_1d._entries) == 1
ti.reset()
ti.init(arch=ti.cpu)
assert copied([5, 6, 7, 8]).tolist() == [5, 6, 7, 8]
print("ok")
"""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        out = python_child(code)
    assert not [w for w in seen if "died of" in str(w.message)], "the child died and was run again"
    assert out.stdout.strip().endswith("ok")


def test_a_wrong_argument_gets_taichis_error():
    """An argument of the wrong type goes to Taichi's call, which names what is wrong (a
    prepared launch would have cast it)."""
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12), seed=1)
    peaks.window_max(sim.field, sim._top, 1, lattice.SERIAL, 1)
    with pytest.raises(ti.TaichiRuntimeTypeError, match=r"Argument \(2,\) .*float.* required type i32"):
        peaks.window_max(sim.field, sim._top, 1.5, lattice.SERIAL, 1)


@prepared.prepared
@ti.kernel
def _vector_sum(a: ti.types.ndarray(dtype=ti.math.vec3, ndim=1)) -> ti.f32:
    total = 0.0
    for i in range(a.shape[0]):
        total += a[i][0] + a[i][1] + a[i][2]
    return total


@prepared.prepared
@ti.kernel
def _scaled_length(a: ti.types.ndarray(ndim=1), x: float) -> ti.f32:
    return a.shape[0] * x


def test_arguments_a_prepared_launch_does_not_pass_take_taichis_call():
    """A NumPy array for an ndarray of vectors (whose shape Taichi's call trims), twice and
    with another vector length, and a float argument that is not a number."""
    x = np.arange(12, dtype=np.float32).reshape(4, 3)
    assert _vector_sum(x) == _vector_sum(x) == pytest.approx(66.0)
    with pytest.raises(Exception):
        _vector_sum(np.zeros((4, 4), np.float32))
    a = np.zeros(5, np.float32)
    assert _scaled_length(a, 2.5) == pytest.approx(12.5)
    with pytest.raises(Exception):
        _scaled_length(a, "2.5")


@prepared.prepared
@ti.kernel
def _add_into(v: ti.types.ndarray(dtype=ti.math.vec2, ndim=2), a: ti.types.ndarray(ndim=2), x: float):
    for i, j in a:
        a[i, j] += x
        v[i, j] += ti.math.vec2(x, 2 * x)


def test_an_entrys_ndarrays_are_the_arrays_at_every_launch(monkeypatch):
    """Taichi ndarrays go into an entry's launch context once, by address: later launches
    read and write those arrays as they are then (new values from the host, other ndarrays
    made and freed in between), and an ndarray of vectors takes its element size along."""
    _prepared_here()
    made = _entries_made(monkeypatch)
    a = th.backend.ndarray(ti.f32, (3, 5))
    v = ti.Vector.ndarray(2, ti.f32, (3, 5))
    a.from_numpy(np.arange(15, dtype=np.float32).reshape(3, 5))
    _add_into(v, a, 1.0)
    _add_into(v, a, 0.5)
    a.from_numpy(np.full((3, 5), 10, np.float32))
    other = th.backend.ndarray(ti.f32, (3, 5))
    _add_into(v, other, 7.0)           # another entry
    del other
    gc.collect()
    _add_into(v, a, 0.25)
    assert len(made) == 2
    np.testing.assert_array_equal(a.to_numpy(), np.full((3, 5), 10.25, np.float32))
    expected = np.stack([np.full((3, 5), 8.75, np.float32), np.full((3, 5), 17.5, np.float32)], axis=-1)
    np.testing.assert_array_equal(v.to_numpy(), expected)
