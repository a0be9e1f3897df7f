"""The registry of peak rules (peak_rules.PEAK_RULES) and its rule "none" (n_T = n), on
the CPU backend."""
import gc

import numpy as np
import pytest
import taichi as ti

import taichi_heaplets as th
from taichi_heaplets import memory
from taichi_heaplets import reference as ref
from taichi_heaplets.peak_rules import PEAK_RULES, PeakRule

from helpers import SHAPES, python_child, random_field

SIZES = {ti.i8: 1, ti.i32: 4, ti.f32: 4, ti.f64: 8}


def test_the_model_takes_its_peak_rules_from_the_registry():
    assert list(PEAK_RULES) == ["nearest", "window", "ascent", "none"]
    for name, rule in PEAK_RULES.items():
        assert rule.name == name and th.ModelParams(tapping_intensity=1.0, peak_rule=name).peak_rule == name
    with pytest.raises(ValueError, match="choose one of 'nearest', 'window', 'ascent', 'none'$"):
        th.ModelParams(tapping_intensity=1.0, peak_rule="highest")


def test_a_scratch_type_that_does_not_exist_is_refused():
    with pytest.raises(ValueError, match="peak rule 'x': scratch type 'u64' is not allowed"):
        PeakRule("x", "", ("u64",), None, lambda n, model: n)


@pytest.mark.parametrize("name", list(PEAK_RULES))
@pytest.mark.parametrize("real", [ti.f32, ti.f64])
@pytest.mark.parametrize("lifted", [False, True])
def test_the_bytes_a_rule_counts_are_the_bytes_it_allocates(name, real, lifted):
    """Where n_T runs on the relaxation's lifted buffers (lifted, and a rule with ``lanes``:
    "nearest"), the rule holds its n_T buffer and no scratch."""
    rule = PEAK_RULES[name]
    shape = (2, 3, 5)
    top, scratch = rule.allocate(shape, real, lifted)
    buffers = [b for b in (top, *scratch) if b is not None]
    assert (top is None) == (not rule.screens)
    assert len(scratch) == (0 if lifted and name == "nearest" else len(rule.scratch))
    assert rule.on_lanes(lifted) == (lifted and name == "nearest")
    assert sum(SIZES[b.dtype] for b in buffers) == rule.site_bytes(SIZES[real], lifted)
    assert all(tuple(b.shape) == shape for b in buffers)


@pytest.mark.parametrize("lanes", [16, 0])
def test_the_memory_estimate_counts_no_peak_buffers_for_none(lanes):
    """And n_T alone for "nearest" on lanes, which takes the relaxation's lifted buffers."""
    model = th.ModelParams(tapping_intensity=12.0)
    sizes = {rule: memory.device_bytes((64, 64), 2, "f32", model.replace(peak_rule=rule), lanes)
             for rule in PEAK_RULES}
    unscreened = memory.device_bytes((64, 64), 2, "f32", model.replace(screening=0.0), lanes)
    assert sizes["none"] == unscreened
    assert sizes["window"] == unscreened + 2 * 64 * 64 * 4                  # n_T
    if lanes:
        assert sizes["ascent"] > sizes["nearest"] == sizes["window"]
    else:
        assert sizes["nearest"] > sizes["ascent"] > sizes["window"]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("kind", ["uniform", "plateaus", "smooth"])
def test_none_gives_n_itself_on_the_device_and_in_its_twin(rng, shape, kind):
    n = random_field(rng, shape, kind)
    sim = th.Simulation(shape, th.ModelParams(tapping_intensity=10.0, peak_rule="none"), initial=n)
    got = sim.peak_heights()
    np.testing.assert_array_equal(got, ref.peak_heights(n, "none"))
    np.testing.assert_array_equal(got, n)
    assert not sim.screened                                               # nothing launched
    gc.collect()
    before = th.backend.device_bytes()
    held = th.Simulation(shape, th.ModelParams(tapping_intensity=10.0, peak_rule="none"), initial=n)
    with_none = th.backend.device_bytes() - before
    del held
    gc.collect()
    before = th.backend.device_bytes()
    unscreened = th.Simulation(shape, th.ModelParams(tapping_intensity=10.0, screening=0.0), initial=n)
    assert with_none == th.backend.device_bytes() - before                 # nothing held: no n_T, no scratch
    del unscreened


def test_none_sends_every_loaded_site_away_where_a_screening_rule_holds_some(rng):
    n = random_field(rng, (16, 16), "smooth")
    n[0, 0] = 0.0
    counts = {}
    for rule in ("nearest", "none"):
        model = th.ModelParams(tapping_intensity=3.0, peak_rule=rule)
        sim = th.Simulation((16, 16), model, initial=n, seed=3)
        sim.tap()
        counts[rule] = int(sim.unstable_sites()[0])
        want = ref.tap(n, model, seed=3, tap_index=1, mean=float(sim.mean_thickness[0]))[1]
        assert counts[rule] == want
    assert counts["none"] == int((n > 0).sum())                          # dv = A_eff/n > 0 wherever n > 0
    assert counts["nearest"] < counts["none"]


def test_a_tap_under_none_matches_its_twin(rng):
    """Grain for grain, bit for bit."""
    n = random_field(rng, (16, 16), "smooth")
    model = th.ModelParams(tapping_intensity=16.8, peak_rule="none")
    sim = th.Simulation((16, 16), model, initial=n, seed=7)
    sim.tap()
    want, unstable = ref.tap(n, model, seed=7, tap_index=1, mean=float(sim.mean_thickness[0]))
    assert int(sim.unstable_sites()[0]) == unstable
    np.testing.assert_array_equal(sim.heights(), want)


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_none_is_a_run_without_screening_bit_for_bit(precision):
    """n_T = n removes the screening term (n_T - n) p sin(theta_c) of Eq. dv, as p = 0 does:
    the two runs are the same, whatever p and the peak radius say; both conserve mass."""
    base = th.ModelParams(tapping_intensity=12.0)
    none = th.Simulation((24, 24), [base.replace(peak_rule="none", tapping_intensity=a) for a in (8.0, 12.0)],
                         seed=5)
    bare = th.Simulation((24, 24), [base.replace(screening=0.0, tapping_intensity=a) for a in (8.0, 12.0)],
                         seed=5)
    h_none, h_bare = none.run(8), bare.run(8)
    np.testing.assert_array_equal(none.heights(), bare.heights())
    for key in ("mass", "l", "V", "max_slope", "unstable_fraction", "peaks", "iterations"):
        np.testing.assert_array_equal(h_none[key], h_bare[key], err_msg=key)
    drift = np.abs(h_none["mass"] / none.initial_mass - 1)
    assert drift.max() < (1e-9 if precision == "f64" else 1e-5)
    screened = th.Simulation((24, 24), [base.replace(tapping_intensity=a) for a in (8.0, 12.0)], seed=5)
    screened.run(8)
    assert not np.array_equal(screened.heights(), none.heights())


def test_the_twin_of_none_is_the_twin_without_screening(rng):
    n = random_field(rng, (12, 20), "smooth")
    model = th.ModelParams(tapping_intensity=12.0, peak_rule="none")
    got = ref.tap(n, model, seed=2, tap_index=4)
    want = ref.tap(n, model.replace(screening=0.0, peak_rule="nearest"), seed=2, tap_index=4)
    np.testing.assert_array_equal(got[0], want[0])
    assert got[1] == want[1]
    assert got[0].astype(np.float64).sum() == pytest.approx(n.astype(np.float64).sum(), rel=1e-6)


def test_the_rules_and_the_parameters_load_without_taichi():
    code = ("import sys, taichi_heaplets.peak_rules, taichi_heaplets.params, taichi_heaplets.initial; "
            "print('taichi' in sys.modules)")
    out = python_child(code).stdout
    assert out.strip().splitlines()[-1] == "False"
