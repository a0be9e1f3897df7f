"""The hop scatter: mass, positivity, landing statistics, reproducibility."""
import json
import math

import numpy as np
import pytest

import taichi_heaplets as th

from helpers import min_image, python_child, random_field

XI = 0.2207


def column(shape, height, r_max, at=None):
    """A lone column whose grains all hop with range uniform in [0, r_max):
    screening off and the printed reading, so dv = A / n on the column."""
    n = np.zeros(shape, np.float32)
    at = at or (shape[0] // 2, shape[1] // 2)
    n[at] = height
    A = height * math.sqrt(r_max / XI)
    model = th.ModelParams(tapping_intensity=A, screening=0.0, intensity_reading="printed")
    return n, model, at


def landed(sim, at):
    h = sim.heights().astype(np.float64)
    N, M = h.shape
    dx = min_image(np.arange(N) - at[0], N)[:, None]
    dy = min_image(np.arange(M) - at[1], M)[None, :]
    return h, dx, dy


@pytest.mark.parametrize("precision, rel", [("f32", 1e-6), ("f64", 1e-12)])
def test_mass_conserved_and_never_negative(precision, rel, rng):
    dtype = np.float64 if precision == "f64" else np.float32
    n = random_field(rng, (24, 20), "smooth", dtype=dtype)
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=16.8), initial=n, seed=3)
    m0 = n.astype(np.float64).sum()
    for _ in range(5):
        sim.tap()
        h = sim.heights()
        assert h.min() >= 0
        assert abs(h.astype(np.float64).sum() - m0) <= rel * m0


def test_screened_sites_are_stable_and_a_zero_intensity_moves_nothing():
    n = np.full((10, 10), 3.0, np.float32)
    n[5, 5] = 9.0
    # The 4 axis neighbours of the peak have it as their nearest peak (distance 1; a
    # plateau maximum at distance 1 ties and the higher wins): n_T = 9, so
    # dv = A*nbar/3 - (9 - 3)*p*sin(pi/6) < 0 for A = 10. The diagonal neighbours have a
    # plateau maximum at distance 1 < sqrt(2); every other site is a plateau maximum itself.
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=10.0), initial=n)
    top = sim.peak_heights()
    assert (top[[4, 6, 5, 5], [5, 5, 4, 6]] == 9).all() and top[4, 4] == 3
    sim.tap()
    assert sim.unstable_sites()[0] == 100 - 4
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=0.0), initial=n)
    sim.tap()
    assert sim.unstable_sites()[0] == 0
    np.testing.assert_array_equal(sim.heights(), n)


def test_mean_squared_hop_of_a_lone_column():
    """R uniform in [0, R_max): <R^2> = R_max^2 / 3, plus 1/6 from rounding to the nearest site."""
    r_max = 10.0
    n, model, at = column((64, 64), 20000, r_max)
    sim = th.Simulation(n.shape, model, initial=n, seed=11)
    sim.tap()
    h, dx, dy = landed(sim, at)
    assert h.sum() == pytest.approx(20000, rel=1e-6)
    msd = float((h * (dx ** 2 + dy ** 2)).sum() / h.sum())
    assert msd == pytest.approx(r_max ** 2 / 3 + 1 / 6, rel=0.03)
    assert np.hypot(dx, dy)[h > 0].max() <= r_max + 1


def test_hops_are_isotropic():
    n, model, at = column((64, 64), 40000, 20.0)
    sim = th.Simulation(n.shape, model, initial=n, seed=5)
    sim.tap()
    h, dx, dy = landed(sim, at)
    w = h / h.sum()
    assert abs((w * dx).sum()) < 0.15 and abs((w * dy).sum()) < 0.15
    assert (w * dx ** 2).sum() == pytest.approx((w * dy ** 2).sum(), rel=0.04)
    # eight angular sectors beyond the lattice scale hold equal shares
    far = np.hypot(dx, dy) > 4
    sector = (np.floor((np.arctan2(dy, dx) + np.pi) / (np.pi / 4)).astype(int) % 8)
    shares = np.array([(h * (far & (sector == s))).sum() for s in range(8)])
    shares /= shares.sum()
    np.testing.assert_allclose(shares, 1 / 8, atol=0.01)


def test_hops_far_beyond_the_lattice_wrap_around_uniformly():
    n, model, at = column((8, 8), 32000, 1e5)      # R_max = 12500 lattices
    sim = th.Simulation(n.shape, model, initial=n, seed=2)
    sim.tap()
    h = sim.heights().astype(np.float64)
    assert h.sum() == pytest.approx(32000, rel=1e-6)
    expected = 32000 / 64
    assert np.abs(h - expected).max() < 5 * math.sqrt(expected)   # Poisson spread


def test_fractional_parcel_hops_whole():
    n = np.zeros((16, 16), np.float32)
    n[8, 8] = 0.375          # a thin site: one parcel, dv = A*nbar
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1e4, screening=0), initial=n, seed=1)
    sim.tap()
    h = sim.heights()
    assert np.count_nonzero(h) == 1 and h.sum() == pytest.approx(0.375, abs=1e-9)


def tap_field(seed, threads=None, taps=2):
    code = f"""
import json, sys, numpy as np, taichi_heaplets as th
th.init(arch="cpu", threads={threads!r})
sim = th.Simulation((40, 36), th.ModelParams(tapping_intensity=16.8), seed={seed})
for _ in range({taps}):
    sim.tap()
sys.stdout.write(json.dumps(sim.heights().tolist()))
"""
    out = python_child(code)
    return np.array(json.loads(out.stdout.strip().splitlines()[-1]))


def test_same_seed_same_field_on_any_thread_count():
    a = tap_field(seed=4, threads=1)
    b = tap_field(seed=4, threads=2)
    np.testing.assert_array_equal(a, b)


def test_same_seed_same_field_and_another_seed_another():
    def run(seed):
        sim = th.Simulation((32, 32), th.ModelParams(tapping_intensity=16.8), seed=seed)
        sim.run(taps=3)
        return sim.heights()
    a, b, c = run(9), run(9), run(10)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
