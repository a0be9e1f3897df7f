"""Prepared launches (kernels.prepared) against Taichi's own calls: the same fields bit for
bit in every scheme, peak rule and layout; entries that go with their ndarrays; a
restart of Taichi that drops them all."""
import gc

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


def _both(monkeypatch, *args, **kwargs):
    monkeypatch.setattr(prepared, "ENABLED", False)
    plain = _run(*args, **kwargs)
    monkeypatch.setattr(prepared, "ENABLED", True)
    return plain, _run(*args, **kwargs)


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
    if tuple(ti.__version__)[:2] != (1, 7):
        pytest.skip("prepared launches are off under Taichi other than 1.7")
    gc.collect()
    before = len(tap.scatter._entries), len(peaks.nearest._entries)
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12), seed=1)
    sim.step()
    sim.step()
    assert (len(tap.scatter._entries), len(peaks.nearest._entries)) == (before[0] + 1, before[1] + 1)
    del sim
    gc.collect()
    assert (len(tap.scatter._entries), len(peaks.nearest._entries)) == before


def test_a_restart_drops_every_entry():
    """Taichi restarted twice in one process (float32, float64, float32) while Simulations
    of the old runtimes are alive: their entries are dropped at each restart, the process
    exits cleanly, and the last run repeats the first bit for bit; in Taichi's debug mode
    every launch is Taichi's own call."""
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
print("ok")
"""
    assert python_child(code).stdout.strip().endswith("ok")


def test_a_wrong_argument_gets_taichis_error():
    """An argument of the wrong type goes to Taichi's call, which names what is wrong (a
    prepared launch would have cast it)."""
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12), seed=1)
    peaks.window_max(sim.field, sim._top, 1, lattice.SERIAL, 1)
    with pytest.raises(ti.TaichiRuntimeTypeError, match=r"Argument \(2,\) .*float.* required type i32"):
        peaks.window_max(sim.field, sim._top, 1.5, lattice.SERIAL, 1)
