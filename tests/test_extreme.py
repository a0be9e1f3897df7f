"""Extreme taps: no tapping, hops far beyond the lattice, all the mass on one site, an
empty lattice, 1 x 1 and 2 x 3 lattices, heights up to 10^7 in float32. Each runs,
conserves mass and does what the rule says."""
import math
import re
import sys

import warnings

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import reference as ref

from helpers import min_image

XI = 0.2207


def mass(a):
    return float(np.asarray(a, dtype=np.float64).sum())


def unstable(sim):
    """Sites the last tap emptied (the count the kernel reports)."""
    return int(np.sum(sim.unstable_sites()))


def test_zero_intensity_moves_nothing_ever():
    """A = 0: dv = -(n_T - n) p sin(theta_c) <= 0 everywhere (0 on peaks), so no site is
    unstable and the relaxed field stays exactly as it is, tap after tap."""
    sim = th.Simulation((24, 24), th.ModelParams(tapping_intensity=0.0), seed=3)
    n0 = sim.heights()
    history = sim.run(taps=4)
    np.testing.assert_array_equal(sim.heights(), n0)
    assert (history["unstable_fraction"] == 0).all() and (history["iterations"] == 0).all()
    np.testing.assert_allclose(history["mass"], mass(n0), rtol=1e-12)


def test_zero_intensity_without_screening_moves_nothing():
    """p = 0 and A = 0: dv = 0 on every site, and 0 is not > 0."""
    n0 = ref.initial_heights((16, 16), 5, np.float32)
    sim = th.Simulation(n0.shape, th.ModelParams(0.0, screening=0.0), initial=n0)
    sim.tap()
    assert unstable(sim) == 0
    np.testing.assert_array_equal(sim.heights(), n0)


@pytest.mark.parametrize("A", [1000.0, 3000.0])
def test_intensity_of_a_thousand_scatters_every_grain_over_the_whole_torus(A):
    """With A >= 1000 every site is unstable (A nbar / n is far above the screening term)
    and R_max = xi dv^2 is 10^5 - 10^6 lattice spacings: grains land uniformly, so the
    tapped field is a multinomial draw of mean nbar (variance about nbar)."""
    sim = th.Simulation((32, 32), th.ModelParams(tapping_intensity=A), seed=7)
    n0 = sim.heights()
    nbar = float(n0.astype(np.float64).mean())
    dv = ref.take_off_velocity(n0, ref.peak_heights(n0), A * nbar, 5 * math.sin(math.pi / 6))
    assert (dv > 0).all() and XI * float(dv.min()) ** 2 > 1000 * 32      # R_max > 1000 lattices
    sim.tap()
    assert unstable(sim) == int((n0 > 0).sum())
    h = sim.heights().astype(np.float64)
    assert mass(h) == pytest.approx(mass(n0), rel=1e-6) and h.min() >= 0
    assert h.mean() == pytest.approx(nbar, rel=1e-6)
    assert h.var() / nbar == pytest.approx(1.0, abs=0.2)
    # the landings do not remember where the grains came from
    assert abs(np.corrcoef(n0.ravel(), h.ravel())[0, 1]) < 0.1
    history = sim.run(taps=2)
    assert np.abs(history["mass"] / mass(n0) - 1).max() < 1e-6


@pytest.mark.parametrize("N", [30, 32])
def test_hops_past_float32_resolution_stay_on_the_lattice(N):
    """A = 1e5 on a thin layer: R_max = xi (A nbar)^2 ~ 1e9, past float32's integer
    resolution (2^24). Every landing must still be a site of the lattice: mass conserved,
    nothing negative. (Past 2^24 the landing site is only as random as float32's last
    bits allow, so the spread is not uniform; float64 keeps it uniform, see below.)"""
    n0 = np.full((N, N), 0.8, np.float32)
    n0[3, 3] = 40.0
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        sim = th.Simulation(n0.shape, th.ModelParams(1e5, screening=0.0), initial=n0, seed=3)
    # the sites of 0.8 grains hop up to xi (A nbar)^2: said, with the caller's line, to be past
    # float32's resolution
    a_eff = 1e5 * mass(n0) / N ** 2
    assert [str(w.message) for w in said] == ([] if th.backend.current().precision == "f64" else
        [f"the next tap's hops reach up to {XI * a_eff ** 2:.3g} sites, and a later tap's up to xi A_eff^2 = "
         f"{XI * a_eff ** 2:.3g} (A = 100000, hop_scale = 0.2207, A_eff = {a_eff:.4g}): past 1.68e+07 sites "
         "float32 cannot resolve a landing site, so the landings lose their randomness; use precision f64"])
    assert all(w.filename == __file__ for w in said)
    sim.tap()
    h = sim.heights()
    assert unstable(sim) == N * N
    assert h.min() >= 0 and np.isfinite(h).all()
    assert mass(h) == pytest.approx(mass(n0), rel=1e-6)


def test_hops_that_pass_float32_resolution_as_sites_thin_are_said_at_that_tap():
    """A flat layer of 10 grains at xi A^2 = 0.8 * 2^24: its first tap's hops stay below
    float32's resolution, and once the taps leave a site thinner than 10 / sqrt(0.8) grains
    the next tap's reach past it. The warning comes before that tap, once, naming the
    caller's line; a layer of the paper's intensities never reads its field for it."""
    A = math.sqrt(0.8 * 2.0 ** 24 / XI)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        sim = th.Simulation((32, 32), th.ModelParams(A), initial=np.full((32, 32), 10.0), seed=1)
        assert said == []
        thinnest = []
        for _ in range(4):
            h = sim.heights()
            thinnest.append(float(h[h > 0].min()))
            line = sys._getframe().f_lineno + 1
            sim.step()
    first = next(k for k, t in enumerate(thinnest) if XI * (A * 10.0 / t) ** 2 >= 2.0 ** 24)
    assert first >= 1                                    # the first tap's hops were resolved
    assert len(said) == 1 and said[0].filename == __file__ and said[0].lineno == line
    assert str(said[0].message).startswith(
        f"the next tap's hops reach up to {XI * (A * 10.0 / thinnest[first]) ** 2:.3g} sites")
    assert not th.Simulation((16, 16), th.ModelParams(17.6), seed=1)._hops_watched


def test_hops_of_1e14_sites_in_float64_land_uniformly(f64):
    """float64 resolves landing sites up to R_max ~ 2^53: a thin layer (one parcel of 0.8
    a site) tapped with R_max = 3.5e14 lands as a Poisson draw (count variance = mean)."""
    N = 30
    n0 = np.full((N, N), 0.8)
    A = 5e7
    assert 1e14 < XI * (A * 0.8) ** 2 < 2.0 ** 53
    sim = th.Simulation(n0.shape, th.ModelParams(A, screening=0.0), initial=n0, seed=3)
    sim.tap()
    h = sim.heights()
    assert mass(h) == pytest.approx(mass(n0), rel=1e-12) and h.min() >= 0
    count = np.round(h / 0.8)
    np.testing.assert_allclose(count * 0.8, h, atol=1e-6)
    assert count.var() / count.mean() == pytest.approx(1.0, abs=0.2)


def test_all_the_mass_on_one_site_short_hops():
    """The one peak: dv = A nbar / n = A / (N M) and R_max = xi dv^2. With R_max = 6 every
    grain lands within R_max + 1/2 of the column (nearest site, both axes)."""
    N, H, r_max = 48, 20000.0, 6.0
    n0 = np.zeros((N, N), np.float32)
    at = (10, 40)
    n0[at] = H
    A = N * N * math.sqrt(r_max / XI)
    sim = th.Simulation(n0.shape, th.ModelParams(tapping_intensity=A), initial=n0, seed=9)
    sim.tap()
    assert unstable(sim) == 1
    h = sim.heights().astype(np.float64)
    assert mass(h) == pytest.approx(H, rel=1e-7)
    dx = min_image(np.arange(N) - at[0], N)[:, None]
    dy = min_image(np.arange(N) - at[1], N)[None, :]
    assert np.hypot(dx, dy)[h > 0].max() <= r_max + math.sqrt(0.5)
    assert h[at] < 0.1 * H                                 # most grains left the site
    # then the heap relaxes and the run goes on, mass conserved
    history = sim.run(taps=3)
    assert np.abs(history["mass"] / H - 1).max() < 1e-6
    assert sim.heights().min() >= 0


def test_all_the_mass_on_one_site_tiny_hops_land_home():
    """With the paper's A = 16.8 on 64 x 64 the column's dv = A / 4096, R_max ~ 4e-6: every
    grain lands back on its own site, so the tap changes nothing."""
    n0 = np.zeros((64, 64), np.float32)
    n0[5, 5] = 1000.0
    sim = th.Simulation(n0.shape, th.ModelParams(tapping_intensity=16.8), initial=n0, seed=1)
    sim.tap()
    assert unstable(sim) == 1
    np.testing.assert_array_equal(sim.heights(), n0)


def test_empty_lattice():
    """No grains: nbar = 0, no site is unstable, l and V are 0 (not NaN), the guard is
    content (no mass to drift)."""
    n0 = np.zeros((12, 10), np.float32)
    sim = th.Simulation(n0.shape, th.ModelParams(tapping_intensity=16.8), initial=n0)
    assert sim.relax() == 0
    history = sim.run(taps=3)
    np.testing.assert_array_equal(sim.heights(), n0)
    for key in ("mass", "l", "V", "max_slope", "unstable_fraction", "peaks", "iterations"):
        assert (history[key] == 0).all(), key
    assert ref.measures(sim.heights())["l"] == 0


@pytest.mark.parametrize("height", [0.3, 1.0, 7.25, 1e6])
def test_one_by_one_lattice(height):
    """The only site is a peak (dv = A nbar / n > 0): all its grains hop and land, on a
    ring of one site, back on it; its own neighbour, it has no slope to relax."""
    n0 = np.full((1, 1), height, np.float32)
    sim = th.Simulation((1, 1), th.ModelParams(tapping_intensity=16.8), initial=n0, seed=2)
    history = sim.run(taps=3)
    assert (history["unstable_fraction"] == 1).all()
    assert (history["iterations"] == 0).all() and (history["max_slope"] == 0).all()
    assert sim.heights()[0, 0] == pytest.approx(height, rel=1e-7)
    assert history["V"][-1] == pytest.approx(height ** 3, rel=1e-6)


def test_two_by_three_lattice_follows_the_reference(rng):
    """N = 2: each site's neighbour up and down is the same site, through two faces. Tap
    and relaxation agree with the NumPy twins and conserve mass."""
    model = th.ModelParams(tapping_intensity=6.0)
    n0 = rng.uniform(0, 8, (2, 3)).astype(np.float32)
    sim = th.Simulation((2, 3), model, initial=n0, seed=4)
    m0 = mass(n0)
    expected = n0.copy()
    for k in range(1, 6):
        sim.tap()
        expected, count = ref.tap(expected, model, 4, k, mean=m0 / 6)
        np.testing.assert_array_equal(sim.heights(), expected)
        assert unstable(sim) == count
        sim.relax()
        expected, _ = ref.relax(expected, model, sim.solver)
        np.testing.assert_allclose(sim.heights(), expected, rtol=1e-5, atol=1e-5)
        expected = sim.heights()
        assert mass(expected) == pytest.approx(m0, rel=1e-6) and expected.min() >= 0
        assert ref.max_slope(expected) <= model.critical_slope + sim.solver.slope_tolerance + 1e-6


def test_heights_of_ten_million_in_float32():
    """A 16 x 16 layer with a column of 10^7 grains (float32 resolves 1 grain there): the
    tap sends the column's grains away (dv = A nbar / n = A / 256 with nbar = 10^7/256),
    everything lands on the lattice, and the relaxation of the 10^7 step converges, with
    the mass conserved to 1e-6."""
    N = 16
    n0 = np.zeros((N, N), np.float32)
    n0[8, 8] = 1e7
    model = th.ModelParams(tapping_intensity=16.8 * N * N * 4)     # R_max = xi 67.2^2 ~ 1000
    sim = th.Simulation(n0.shape, model, initial=n0, seed=5)
    sim.tap()
    assert unstable(sim) == 1
    h = sim.heights()
    assert mass(h) == pytest.approx(1e7, rel=1e-6)
    # R ~ uniform in [0, R_max): the landing density falls as 1/r from the column, then
    # wraps ~60 times round the torus: every site gets grains, the column keeps few
    assert h.min() > 0.5 * h.mean()
    assert h[8, 8] < 2 * h.mean()
    history = sim.run(taps=2)
    assert np.abs(history["mass"] / 1e7 - 1).max() < 1e-6
    assert sim.heights().min() >= 0 and np.isfinite(sim.heights()).all()


@pytest.mark.filterwarnings("ignore:the next tap's hops")      # it relaxes, and never taps
def test_ten_million_column_relaxes_in_float32():
    N = 16
    n0 = np.ones((N, N), np.float32)
    n0[8, 8] = 1e7
    sim = th.Simulation(n0.shape, th.ModelParams(tapping_intensity=1.0), initial=n0)
    iterations = sim.relax()
    h = sim.heights()
    assert 0 < iterations < 50_000
    assert mass(h) == pytest.approx(mass(n0), rel=1e-6)
    assert h.min() >= 0 and h.max() <= 1e7
    assert ref.max_slope(h) <= sim.model.critical_slope + sim.solver.slope_tolerance + 1e-3


def test_random_heights_up_to_ten_million_in_float32():
    """8 x 8 with every site up to 10^7 (3e8 grains: within the scatter's 2^30 a lattice):
    a whole tap; the screened sites stay, the others spread; mass kept."""
    rng = np.random.default_rng(11)
    n0 = rng.uniform(0, 1e7, (8, 8)).astype(np.float32)
    model = th.ModelParams(tapping_intensity=16.8)
    sim = th.Simulation(n0.shape, model, initial=n0, seed=6)
    nbar = mass(n0) / 64
    dv = ref.take_off_velocity(n0, ref.peak_heights(n0), 16.8 * nbar, 5 * math.sin(math.pi / 6))
    sim.tap()
    assert unstable(sim) == int((dv > 0).sum()) > 0
    h = sim.heights()
    assert mass(h) == pytest.approx(mass(n0), rel=1e-6) and h.min() >= 0
    stay = dv <= 0
    np.testing.assert_array_equal(h[stay] >= n0[stay], True)     # they keep their grains (and may get more)


def test_hops_past_float64_resolution_are_said_and_intensities_past_the_precision_refused():
    """float64 resolves a landing up to 2^53 sites: past it (A = 1e12) the warning names
    float64 and a smaller A. An A_eff the precision cannot hold (1e300 in float32) is
    refused, naming A; heights that are 0 in float32 (1e-50) are said, values past its
    range refused."""
    try:
        th.init(arch="cpu", precision="f64")
        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always")
            th.Simulation(16, th.ModelParams(1e7), seed=1)              # xi A_eff^2 ~ 1e14: resolved
            assert said == []
            th.Simulation(16, th.ModelParams(1e12), seed=1)
            th.Simulation(16, th.ModelParams(1e200), seed=1)        # xi A_eff^2 past float64's range
        assert len(said) == 2 and "past 9.01e+15 sites float64 cannot resolve a landing site" in str(said[0].message)
        assert re.search(r"later tap's up to xi A_eff\^2 = \d\.\d+e\+40[01] \(A = 1e\+200", str(said[1].message)), \
            str(said[1].message)
        assert "a smaller A or hop_scale gives the same well-mixed landings" in str(said[0].message)
        th.init(arch="cpu", precision="f32")
        with pytest.raises(ValueError, match=r"^tapping_intensity = 1e\+300: A_eff = A nbar = .* is past what "
                                             r"float32 holds \(3.4e\+38\); give a smaller A or precision f64$"):
            th.Simulation(16, th.ModelParams(1e300), seed=1)
        thin = np.full((8, 8), 1e-50)
        thin[0, 0] = 3.0
        with pytest.warns(UserWarning, match=r"heights: 63 sites of nonzero height \(e.g. 1e-50\) are 0 in float32"):
            sim = th.Simulation(8, th.ModelParams(12.0), initial=thin, seed=1)
        assert sim.heights().sum() == 3.0
        huge = np.ones((8, 8))
        huge[2, 2] = 1e39
        with pytest.raises(ValueError, match=r"^heights: 1e\+39 is past what float32 holds"):
            th.Simulation(8, th.ModelParams(12.0), initial=huge, seed=1)
    finally:
        th.init(arch="cpu", precision="f32")


def test_model_numbers_past_float32_in_the_kernels_are_refused():
    """A column of 1e7 grains at theta_c = 1e-12 (beta = 1e24): beta g^2 passes float32,
    whose relaxation then never moved a grain in 200 000 passes; a screening whose weight
    passes it made every site stable. Both are refused, naming the parameter; the same
    layer in float64, and the paper's layers in float32, are taken."""
    column = np.zeros((16, 16))
    column[3, 3] = 1e7
    try:
        th.init(arch="cpu", precision="f32")
        with pytest.raises(ValueError, match=r"^angle_of_repose = 1e-12 \(beta = 1/tan\^2 theta_c = 1e\+24\) with "
                                             r"1e\+07 grains: .* use precision f64, or a larger angle_of_repose$"):
            th.Simulation(16, th.ModelParams(12.0, angle_of_repose=1e-12), initial=column)
        with pytest.raises(ValueError, match=r"^screening = 1e\+39: its weight p sin\(theta_c\) = 5e\+38 is past "
                                             r"what float32 holds"):
            th.Simulation(16, th.ModelParams(12.0, screening=1e39), seed=1)
        th.Simulation(16, th.ModelParams(12.0, angle_of_repose=1e-12), seed=1)          # 640 grains: taken
        th.init(arch="cpu", precision="f64")
        sim = th.Simulation(16, th.ModelParams(12.0, angle_of_repose=1e-12), initial=column)
        sim.relax()
        h = sim.heights()
        assert ref.max_slope(h) <= sim.model.critical_slope + sim.solver.slope_tolerance
        assert h.sum() == pytest.approx(1e7, rel=1e-12) and h.min() >= 0
    finally:
        th.init(arch="cpu", precision="f32")
