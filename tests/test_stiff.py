"""Stiff relaxations: steep columns, a checkerboard, a tall step, a small angle of repose and
a large avalanche rate. Each finishes without NaN or Inf, without a negative n, with the
mass conserved (relative 1e-6 in float32, 1e-12 in float64), with the maximum never rising
along the way, and with no face steeper than s_c + tolerance at the end, under the explicit
scheme, whose convex updates bound the maximum (the super steps' stiff set: tests/test_rkl.py)."""
import math
import warnings

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import reference as ref

from helpers import EXPLICIT

MASS_TOL = {"f32": 1e-6, "f64": 1e-12}


@pytest.fixture(params=["f32", "f64"])
def precision(request):
    """Run the test in each precision (float64 through the shared fixture)."""
    if request.param == "f64":
        request.getfixturevalue("f64")
    return request.param


def dtype_of(precision):
    return np.float64 if precision == "f64" else np.float32


def column(N, height, background=1.0, dtype=np.float32):
    n = np.full((N, N), background, dtype)
    n[N // 2, N // 2] = height
    return n


def relax_watched(n0, model, precision, chunk=16, cap=60_000):
    """Relax ``n0`` through the public API by the explicit scheme, ``chunk`` iterations at a
    time, and check after every chunk: all finite, n >= 0, the maximum not above the one
    before, the mass. Returns (the relaxed field, iterations, the maxima seen)."""
    solver = EXPLICIT.replace(check_interval=chunk, max_iterations=chunk)
    sim = th.Simulation(n0.shape, model, solver, initial=n0)
    m0 = n0.astype(np.float64).sum()
    maxima = [float(n0.max())]
    total = 0
    while True:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", th.RelaxationWarning)
            done = sim.relax()
        total += done
        h = sim.heights()
        assert np.isfinite(h).all(), f"non-finite height after {total} iterations"
        assert h.min() >= 0, f"negative height {h.min()} after {total} iterations"
        assert float(h.max()) <= maxima[-1], f"maximum rose from {maxima[-1]} to {h.max()} at {total}"
        maxima.append(float(h.max()))
        assert abs(h.astype(np.float64).sum() - m0) <= MASS_TOL[precision] * m0, f"mass drift at {total}"
        if done < chunk:
            break
        assert total < cap, "did not converge"
    sc = model.critical_slope
    assert ref.max_slope(h) <= sc + th.SolverParams().slope_tolerance + 1e-6 * max(1.0, sc)
    return h, total, maxima


def relax_whole(n0, model, precision):
    """One uninterrupted relax() (the compensated float32 path as a run uses it): the
    invariants at the end. Returns (field, iterations)."""
    sim = th.Simulation(n0.shape, model, initial=n0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", th.RelaxationWarning)
        iterations = sim.relax()
    h = sim.heights()
    m0 = n0.astype(np.float64).sum()
    assert np.isfinite(h).all() and h.min() >= 0
    assert h.max() <= n0.max()
    assert abs(h.astype(np.float64).sum() - m0) <= MASS_TOL[precision] * m0
    assert ref.max_slope(h) <= model.critical_slope + th.SolverParams().slope_tolerance + 1e-6
    return h, iterations


MODEL = th.ModelParams(tapping_intensity=1.0)


def test_lone_column_of_a_thousand(precision):
    """A column of 10^3 on a layer of 1 becomes a cone of slope s_c (radius about 12)."""
    n0 = column(32, 1e3, dtype=dtype_of(precision))
    h, iterations, maxima = relax_watched(n0, MODEL, precision)
    assert iterations < 2000
    # a cone: the top is at the centre, the layer far away is untouched
    assert np.unravel_index(np.argmax(h), h.shape) == (16, 16)
    assert h[0, 0] == pytest.approx(1.0, abs=1e-6)
    # its volume above the layer, pi r^2 (s_c r) / 3 = 999, fixes its height s_c r
    r = (3 * 999 / (math.pi * MODEL.critical_slope)) ** (1 / 3)
    assert h.max() - 1 == pytest.approx(MODEL.critical_slope * r, rel=0.1)
    relax_whole(n0, MODEL, precision)


def test_lone_column_of_a_hundred_thousand_on_a_small_layer():
    """10^5 grains on 64 x 64: the heap (radius about 54) is wider than the lattice, so
    it spreads over the whole torus; slopes start at 10^5."""
    n0 = column(64, 1e5)
    h, iterations, maxima = relax_watched(n0, MODEL, "f32", chunk=16)
    assert iterations < 20_000
    assert maxima[-1] < 50
    relax_whole(n0, MODEL, "f32")


@pytest.mark.slow
def test_lone_column_of_a_hundred_thousand_on_a_lattice_that_holds_its_heap():
    n0 = column(128, 1e5)
    h, iterations, maxima = relax_watched(n0, MODEL, "f32", chunk=16)
    assert iterations < 20_000
    r = (3 * (1e5 - 1) / (math.pi * MODEL.critical_slope)) ** (1 / 3)
    assert h.max() - 1 == pytest.approx(MODEL.critical_slope * r, rel=0.1)
    assert h[0, 0] == pytest.approx(1.0, abs=1e-5)


def test_checkerboard_of_0_and_100(precision):
    N = 16
    ii, jj = np.indices((N, N))
    n0 = (100.0 * ((ii + jj) % 2)).astype(dtype_of(precision))
    h, iterations, maxima = relax_watched(n0, MODEL, precision, chunk=1)
    assert iterations < 100
    # by symmetry every site ends near the mean, 50
    assert np.abs(h - 50).max() < 1
    relax_whole(n0, MODEL, precision)


def test_step_of_height_a_thousand(precision):
    """Half the torus at 1000, half at 0: on 32 x 32 the two fronts meet and the layer
    ends within s_c * N / 2 of the mean."""
    N = 32
    n0 = np.zeros((N, N), dtype_of(precision))
    n0[:, : N // 2] = 1000
    h, iterations, maxima = relax_watched(n0, MODEL, precision, chunk=16)
    assert iterations < 10_000
    assert np.abs(h - 500).max() <= MODEL.critical_slope * N / 2 + 1
    # the step is along the first axis only: the result does not vary along it
    assert np.abs(h - h[:1, :]).max() <= 1e-3


def test_critical_slope_of_one_twentieth(precision):
    """theta_c = atan(0.05): beta = 400, so dt is 200 times smaller on the paper's random state."""
    model = th.ModelParams(tapping_intensity=1.0, angle_of_repose=math.atan(0.05))
    assert model.beta == pytest.approx(400)
    n0 = ref.initial_heights((32, 32), 1, dtype_of(precision))
    h, iterations, maxima = relax_watched(n0, model, precision)
    assert iterations < 2000
    assert ref.max_slope(h) <= 0.05 + 1e-3 + 1e-6
    relax_whole(n0, model, precision)


def test_large_avalanche_rate_only_sets_the_time_unit(precision):
    """eta = 1e6: the same iterations and the same field, bit for bit, as eta = 1."""
    n0 = ref.initial_heights((32, 32), 2, dtype_of(precision)) * 20
    h_fast, it_fast = relax_whole(n0, th.ModelParams(1.0, avalanche_rate=1e6), precision)
    h_slow, it_slow = relax_whole(n0, th.ModelParams(1.0), precision)
    assert it_fast == it_slow
    np.testing.assert_array_equal(h_fast, h_slow)
    relax_watched(n0, th.ModelParams(1.0, avalanche_rate=1e6), precision)


def test_stiff_float32_mass_drift_is_round_off():
    """The compensated float32 path: a 10^5 column drifts by about 1e-8, far below 1e-6."""
    n0 = column(48, 1e5)
    sim = th.Simulation(n0.shape, MODEL, initial=n0)
    sim.relax()
    m0 = n0.astype(np.float64).sum()
    assert abs(sim.heights().astype(np.float64).sum() - m0) / m0 < 1e-7


@pytest.mark.parametrize("scheme", ["explicit", "rkl2", "rkl1"])
def test_relaxation_time_is_in_units_of_the_avalanche_rate(precision, scheme):
    """eta sets the time unit: eta = 4 relaxes to the same field in the same iterations in a
    quarter of the time of eta = 1, for one lattice and for each replica of a batch; the
    explicit steps' eta*dt are at most dt_safety / 8 each; the twin counts the same time."""
    n0 = ref.initial_heights((24, 24), 3, dtype_of(precision)) * 4
    solver = th.SolverParams(scheme=scheme)
    runs = {}
    for eta in (1.0, 4.0):
        sim = th.Simulation(n0.shape, th.ModelParams(1.0, avalanche_rate=eta), solver, initial=n0)
        assert sim.last_relaxation_time == 0.0
        iterations = sim.relax()
        runs[eta] = (sim.heights(), iterations, sim.last_relaxation_time)
    (h1, it1, t1), (h4, it4, t4) = runs[1.0], runs[4.0]
    np.testing.assert_array_equal(h1, h4)
    assert it1 == it4 > 0 and isinstance(t1, float)
    assert t1 > 0 and t4 == t1 / 4
    if scheme == "explicit":
        assert t1 <= it1 * solver.dt_safety / 8
    stats = {}
    ref.relax(n0.copy(), th.ModelParams(1.0), solver, stats)
    assert stats["time"] == pytest.approx(t1, rel=1e-12 if precision == "f64" else 1e-5)
    batch = th.Simulation(n0.shape, [th.ModelParams(a, avalanche_rate=4.0) for a in (1.0, 2.0)], solver,
                          initial=np.stack([n0, n0[::-1]]))
    batch.relax()
    alone = th.Simulation(n0.shape, th.ModelParams(2.0, avalanche_rate=4.0), solver, initial=n0[::-1])
    alone.relax()
    assert batch.last_relaxation_time.shape == (2,)
    assert batch.last_relaxation_time[0] == t4 and batch.last_relaxation_time[1] == alone.last_relaxation_time


def test_rkl2_in_float32_warns_where_its_tolerance_is_below_the_heights_resolution():
    """A layer of 1e4 grains a site is resolved to 2**-10 in float32: rkl2's super steps
    stalled at max_iterations in some of its relaxations under the default tolerance, where
    rkl1 met it. A tall spike on a thin layer, which relaxes into one, does not warn."""
    if th.backend.current().precision != "f32":
        pytest.skip("a float32 case")
    thick = 1e4 + np.random.default_rng(1).uniform(0, 5, (16, 16))
    message = (f"scheme 'rkl2' in float32: a layer {thick.mean():.4g} grains thick is resolved to 0.00098, and its "
               "super steps may not meet slope_tolerance = 0.001, below twice that (they can stall at "
               "max_iterations); rkl1 and explicit meet it, or use precision f64 or a larger tolerance")
    with pytest.warns(UserWarning) as said:
        th.Simulation((16, 16), th.ModelParams(1000.0), th.SolverParams(scheme="rkl2", max_iterations=2000),
                      seed=1, initial=thick)
    assert [str(w.message) for w in said] == [message] and said[0].filename == __file__
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for solver in (th.SolverParams(scheme="rkl1"), th.SolverParams(scheme="rkl2", slope_tolerance=2e-3),
                       th.SolverParams(scheme="rkl2")):
            th.Simulation((16, 16), th.ModelParams(1000.0), solver, seed=1,
                          initial=thick if solver.scheme == "rkl1" or solver.slope_tolerance > 1e-3 else None)
        spike = np.zeros((33, 33), np.float32)
        spike[16, 16] = 1e4
        th.Simulation(spike.shape, th.ModelParams(1.0), th.SolverParams(scheme="rkl2"), initial=spike)
        later = th.Simulation((16, 16), th.ModelParams(1000.0), th.SolverParams(scheme="rkl1"), seed=1,
                              initial=thick)
    with pytest.warns(UserWarning, match="^scheme 'rkl2' in float32: a layer") as said:    # a solver set later too
        later.solver = th.SolverParams(scheme="rkl2", max_iterations=2000)
    assert said[0].filename == __file__
