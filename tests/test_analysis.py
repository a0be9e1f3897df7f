"""taichi_heaplets.analysis on synthetic curves with a known exponent, onset and saturation,
and on fields with a known length.

Synthetic coarsening curve (one per run):
    V = V0                      for k < k_on
    V = V0 (k / k_on)^z         for k_on <= k <= k_sat
    V = V0 (k_sat / k_on)^z     for k > k_sat
times a multiplicative noise exp(noise * N(0, 1)) at every tap, optionally with a
per-run shift of the whole curve along k (``jitter``) and a slow per-run wiggle of ln V
(``wiggle``) so that runs differ by more than tap-to-tap noise.
"""
import importlib.util
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from taichi_heaplets import analysis as an
from helpers import python_child

K = np.arange(1, 2001, dtype=float)


def synthetic(rng, runs, k, z, k_on, k_sat, V0=10.0, noise=0.1, jitter=0.0, wiggle=0.0):
    c = np.exp(jitter * rng.standard_normal((runs, 1)))
    lnV = np.log(V0) + z * np.log(np.clip(k[None, :] / c, k_on, k_sat) / k_on)
    if wiggle:
        amp = wiggle * rng.standard_normal((runs, 1))
        phase = rng.uniform(0, 2 * np.pi, (runs, 1))
        lnV = lnV + amp * np.sin(1.5 * np.log(k)[None, :] + phase)
    return np.exp(lnV + noise * rng.standard_normal((runs, k.size)))


# ============================================================ exponent, onset, saturation
CASES = [  # z, k_on, k_sat
    (1.0, 20, 400),
    (2.0, 30, 300),
    (0.5, 10, 1000),
    (4.0, 60, 150),
]


@pytest.mark.parametrize("z, k_on, k_sat", CASES)
def test_ensemble_recovers_exponent_onset_and_saturation(z, k_on, k_sat):
    rng = np.random.default_rng(11)
    V = synthetic(rng, 10, K, z, k_on, k_sat, jitter=0.05)
    fit = an.fit_ensemble(V, K)
    assert fit.ok and fit.method == "jackknife" and fit.n_runs == 10
    assert abs(fit.z - z) <= 0.03 * z                    # 3 %
    assert abs(fit.z - z) <= 4 * fit.z_err
    assert 0 < fit.z_err < 0.05 * z
    assert fit.z_sys < 0.05 * z
    lo, hi = fit.k_range                                 # the window lies inside the power law
    assert k_on <= lo < hi <= k_sat
    assert fit.index_range == (int(np.searchsorted(K, lo)), int(np.searchsorted(K, hi)))
    assert fit.n_bins >= 4
    c = fit.crossovers
    assert c.took_off and c.saturated
    assert c.k_onset == pytest.approx(k_on, rel=0.10)    # 10 %
    assert c.k_saturation == pytest.approx(k_sat, rel=0.10)
    assert abs(K[c.onset] - c.k_onset) <= 0.5 and abs(K[c.saturation] - c.k_saturation) <= 0.5
    assert c.early_level == pytest.approx(10.0, rel=0.10)
    assert c.growth == pytest.approx((k_sat / k_on) ** z, rel=0.10)
    assert fit.z_runs.shape == (10,) and np.all(np.abs(fit.z_runs - z) < 0.1 * z)
    assert fit.amplitude * lo ** fit.z == pytest.approx(V[:, int(lo) - 1].mean(), rel=0.25)


@pytest.mark.parametrize("z, k_on, k_sat", CASES)
def test_single_curve_fit(z, k_on, k_sat):
    rng = np.random.default_rng(12)
    V = synthetic(rng, 1, K, z, k_on, k_sat)[0]
    fit = an.fit_power_law(V, K)
    assert fit.ok and fit.method == "regression" and fit.n_runs == 1
    assert abs(fit.z - z) <= 0.06 * z
    assert abs(fit.z - z) <= 5 * fit.z_err
    c = fit.crossovers
    assert c.k_onset == pytest.approx(k_on, rel=0.2) and c.k_saturation == pytest.approx(k_sat, rel=0.2)


def test_find_crossovers_matches_the_fit():
    V = synthetic(np.random.default_rng(13), 8, K, 1.0, 20, 400)
    c = an.find_crossovers(V, K)
    assert c == an.fit_ensemble(V, K).crossovers
    assert an.find_crossovers(V[0]).took_off            # 1-D and k defaulting to 1..taps


def test_error_bar_covers_true_z_and_is_calibrated():
    """40 seeded ensembles of 10 runs: z within 2 error bars in >= 80 % of them, and the
    mean error bar matches the actual scatter of z over ensembles within a factor 1.6."""
    k = K[:1000]
    zs, errs = [], []
    for seed in range(40):
        V = synthetic(np.random.default_rng(1000 + seed), 10, k, 1.0, 20, 300, jitter=0.1, wiggle=0.05)
        fit = an.fit_ensemble(V, k)
        zs.append(fit.z)
        errs.append(fit.z_err)
    zs, errs = np.array(zs), np.array(errs)
    covered = np.abs(zs - 1.0) <= 2 * errs
    assert covered.mean() >= 0.8
    ratio = errs.mean() / zs.std(ddof=1)
    assert 1 / 1.6 <= ratio <= 1.6
    assert abs(zs.mean() - 1.0) < 0.01


def test_error_bar_shrinks_with_more_runs():
    k = K[:1000]

    def median_err(runs):
        return np.median([an.fit_ensemble(synthetic(np.random.default_rng(2000 + s), runs, k, 1.0, 20, 300,
                                                    jitter=0.1, wiggle=0.05), k).z_err for s in range(5)])
    # 8 times the runs: expected sqrt(8) = 2.8 times smaller
    assert median_err(40) < median_err(5) / 1.8


def test_bootstrap_agrees_with_jackknife_and_is_reproducible():
    V = synthetic(np.random.default_rng(14), 10, K[:1000], 1.0, 20, 300, wiggle=0.05)
    jack = an.fit_ensemble(V)
    boot = an.fit_ensemble(V, error="bootstrap", n_boot=300, seed=5)
    assert boot.method == "bootstrap" and boot.z == jack.z
    assert boot.z_replicates.shape == (300,) and jack.z_replicates.shape == (10,)
    assert 1 / 1.5 < boot.z_err / jack.z_err < 1.5
    assert an.fit_ensemble(V, error="bootstrap", n_boot=300, seed=5).z_err == boot.z_err
    refit = an.fit_ensemble(V, error="bootstrap", n_boot=100, seed=5, refit_window=True)
    assert refit.z == jack.z and 1 / 2 < refit.z_err / jack.z_err < 2


def test_geometric_average_and_log_spaced_taps():
    k = np.unique(np.round(np.logspace(0, np.log10(3000), 120)))
    V = synthetic(np.random.default_rng(15), 10, k, 1.5, 15, 500)
    for average in ("mean", "geometric"):
        fit = an.fit_ensemble(V, k, average=average)
        assert abs(fit.z - 1.5) < 0.05
        assert fit.crossovers.k_onset == pytest.approx(15, rel=0.15)
        assert fit.crossovers.k_saturation == pytest.approx(500, rel=0.15)
    geo = an.fit_ensemble(V, k, average="geometric")
    assert geo.z == pytest.approx(geo.z_runs.mean())    # <ln V> is linear in the runs


def test_curve_that_never_saturates():
    V = synthetic(np.random.default_rng(16), 10, K, 1.0, 20, 1e9)
    fit = an.fit_ensemble(V, K)
    c = fit.crossovers
    assert fit.ok and abs(fit.z - 1.0) < 0.03
    assert c.took_off and not c.saturated
    assert c.saturation is None and c.k_saturation is None
    assert c.late_slope == pytest.approx(1.0, abs=0.1)
    assert "never saturates" in repr(c)


def test_curve_that_rises_from_the_first_tap():
    V = synthetic(np.random.default_rng(17), 10, K, 1.0, 1, 300)
    fit = an.fit_ensemble(V, K)
    assert fit.ok and abs(fit.z - 1.0) < 0.03
    assert fit.crossovers.onset <= 2


def test_curve_that_never_takes_off():
    rng = np.random.default_rng(18)
    flat = 10.0 * np.exp(0.1 * rng.standard_normal((6, 2000)))
    fit = an.fit_ensemble(flat)
    assert not fit.ok and fit.status == "no_takeoff"
    assert math.isnan(fit.z) and math.isnan(fit.z_err) and fit.k_range is None and fit.index_range is None
    c = fit.crossovers
    assert not c.took_off and not c.saturated and c.onset is None and c.saturation is None
    assert c.growth == pytest.approx(1.0, abs=0.05)
    assert "no_takeoff" in repr(fit) and "never takes off" in repr(c)
    assert an.fit_power_law(flat[0]).status == "no_takeoff"


def test_sudden_rise_refines_the_bins():
    rng = np.random.default_rng(19)
    # V x 30 over 10 taps at k = 100: too steep for 20 bins per decade
    ramp = 10 * np.exp(np.log(30) * np.clip((K - 100) / 10, 0, 1)) * np.exp(0.02 * rng.standard_normal(K.size))
    fit = an.fit_power_law(ramp)
    assert fit.ok and fit.bins_per_decade > 20 and fit.n_bins >= 4
    assert fit.z > 10 and 100 <= fit.k_range[0] < fit.k_range[1] <= 110
    # a jump between two taps has no window at all
    step = np.where(K < 100, 10.0, 300.0) * np.exp(0.02 * rng.standard_normal(K.size))
    fit = an.fit_power_law(step)
    assert fit.status == "window_too_short" and math.isnan(fit.z)
    c = fit.crossovers
    assert c.took_off and c.saturated and K[c.onset] == pytest.approx(100, abs=1)
    assert c.saturation == c.onset                  # at once, never before it


def test_rule_thresholds_are_honoured():
    V = synthetic(np.random.default_rng(20), 10, K, 1.0, 20, 400)   # grows 20 times
    assert an.fit_ensemble(V, rule=an.WindowRule(min_growth=30)).status == "no_takeoff"
    narrow = an.fit_ensemble(V, rule=an.WindowRule(low=0.4, high=0.6))
    wide = an.fit_ensemble(V)
    assert narrow.k_range[0] > wide.k_range[0] and narrow.k_range[1] < wide.k_range[1]
    assert abs(narrow.z - 1.0) < 0.05


def test_local_slope():
    k, g = an.local_slope(synthetic(np.random.default_rng(21), 10, K, 1.5, 10, 1000, noise=0.02))
    assert np.all(np.diff(k) > 0) and g.shape == k.shape
    middle = (k > 30) & (k < 300)
    assert np.all(np.abs(g[middle] - 1.5) < 0.1)
    assert np.all(np.abs(g[k > 1500]) < 0.1)
    kb, Vb, counts = an.log_bin(np.arange(1, 101.0) ** 2)
    assert counts.sum() == 100 and np.allclose(Vb, kb ** 2, rtol=1e-2)


# ============================================================ no pattern
def test_detect_pattern_tells_flat_from_coarsening():
    rng = np.random.default_rng(22)
    flat = 10.0 * np.exp(0.1 * rng.standard_normal((5, 1000)))
    rough = flat * np.linspace(1.0, 1.5, 1000)            # roughens by 1.5, no heaps
    heaps = synthetic(rng, 5, K[:1000], 1.0, 20, 300)
    t = an.detect_pattern(flat)
    assert not t and not t.pattern and t.growth == pytest.approx(1.0, abs=0.1) and t.threshold == 2.0
    assert t.per_run.tolist() == [False] * 5 and t.fraction == 0.0
    assert not an.detect_pattern(rough).pattern
    t = an.detect_pattern(heaps)
    assert t and t.growth == pytest.approx(15, rel=0.1) and t.fraction == 1.0
    mixed = an.detect_pattern(np.vstack([flat[:3], heaps[:2]]))
    assert mixed.per_run.tolist() == [False, False, False, True, True] and mixed.fraction == 0.4
    assert not an.detect_pattern(flat[0]).pattern and an.detect_pattern(heaps[0]).per_run is None
    assert "no pattern" in repr(an.detect_pattern(flat)) and "5/5 runs" in repr(an.detect_pattern(heaps))


def test_detect_pattern_against_the_flat_layer_value():
    # l = 2.5 * 1.3 at every tap: no growth from the start, but V is 2.2 times the flat layer's
    V = np.full(200, (2.5 * 1.3) ** 3)
    assert not an.detect_pattern(V).pattern
    t = an.detect_pattern(V, reference=2.5 ** 3)
    assert t.pattern and t.reference == pytest.approx(2.5 ** 3) and t.growth == pytest.approx(1.3 ** 3)


# ============================================================ structure-factor length
N, M = 64, 96
I, J = np.meshgrid(np.arange(N), np.arange(M), indexing="ij")


@pytest.mark.parametrize("field, lam", [
    (3 + np.cos(2 * np.pi * J / 12), 12.0),                            # along the long axis
    (3 + np.sin(2 * np.pi * I / 16), 16.0),                            # along the short axis
    (np.cos(2 * np.pi * (I / 8 + J / 8)), 8 / math.sqrt(2)),           # diagonal
    (np.cos(2 * np.pi * (I / 16 + J / 24)), 1 / math.hypot(1 / 16, 1 / 24)),
])
def test_single_mode_gives_its_wavelength(field, lam):
    assert an.structure_factor_length(field) == pytest.approx(lam, rel=1e-9)


def test_length_is_independent_of_offset_amplitude_and_scales_with_spacing():
    f = np.cos(2 * np.pi * J / 12) + 0.3 * np.cos(2 * np.pi * I / 8)
    L = an.structure_factor_length(f)
    assert an.structure_factor_length(5 + 7 * f) == pytest.approx(L, rel=1e-12)
    assert an.structure_factor_length(f, spacing=2.0) == pytest.approx(2 * L, rel=1e-12)
    assert an.structure_factor_length(np.cos(2 * np.pi * J / 12), spacing=(1.0, 0.5)) == pytest.approx(6.0)


def test_checkerboards():
    sq = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    assert an.structure_factor_length((sq[0] + sq[1]) % 2) == pytest.approx(math.sqrt(2), rel=1e-9)
    for b in (2, 4, 8):   # blocks of b x b: fundamental at (pi/b, pi/b), odd harmonics shorten it
        L = an.structure_factor_length((sq[0] // b + sq[1] // b) % 2)
        assert 0.7 * math.sqrt(2) * b < L <= math.sqrt(2) * b * (1 + 1e-9)


def test_stripes():
    sq = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    lengths = []
    for lam in (8, 16, 32):
        x = (sq[1] % lam < lam // 2).astype(float)
        y = (sq[0] % lam < lam // 2).astype(float)
        L = an.structure_factor_length(x)
        assert an.structure_factor_length(y) == pytest.approx(L, rel=1e-12)   # same along either axis
        # odd harmonics h of power P_h: L lies between lam * sum P_h / sum h P_h
        # (every mode weighed alike) and lam (the fundamental alone)
        P = np.abs(np.fft.fft(x[0]))[::64 // lam] ** 2
        h = np.arange(P.size)
        h = np.minimum(h, lam - h)[1:]                                        # folded harmonics
        lower = lam * P[1:].sum() / (h * P[1:]).sum()
        assert lower < L < lam
        lengths.append(L)
    assert lengths[1] / lengths[0] == pytest.approx(2, rel=0.1)
    assert lengths[2] / lengths[1] == pytest.approx(2, rel=0.1)


def test_flat_and_noise_fields():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert math.isnan(an.structure_factor_length(np.full((32, 48), 2.5, dtype=np.float32)))
        assert math.isnan(an.structure_factor_length(np.zeros((8, 8))))
        batch = an.structure_factor_length(np.stack([np.cos(2 * np.pi * J / 12), np.ones((N, M))]))
    assert batch.shape == (2,) and batch[0] == pytest.approx(12.0) and math.isnan(batch[1])
    noise = an.structure_factor_length(np.random.default_rng(23).random((64, 64)))
    assert 1.5 < noise < 4          # white noise: a few lattice spacings


def test_radial_structure_factor_peaks_at_the_mode():
    q, S = an.radial_structure_factor(2 + np.cos(2 * np.pi * J / 12))
    assert np.all(np.diff(q) > 0) and q[0] > 0
    assert q[np.argmax(S)] == pytest.approx(2 * np.pi / 12, rel=0.02)   # mean |q| of the shell's modes
    q2, S2 = an.radial_structure_factor(np.stack([np.cos(2 * np.pi * J / 12)] * 3))
    assert S2.shape == (3, q2.size) and np.allclose(S2[0], S)


# ============================================================ results and validation
def test_a_batched_historys_k_is_taken_as_it_is():
    """history["k"] of a batch is (taps, runs), one column a run: the same fit as the 1-D k."""
    V = synthetic(np.random.default_rng(26), 3, K[:100], 1.0, 10, 50)
    k2 = np.repeat(K[:100, None], 3, axis=1)
    assert an.fit_ensemble(V, k2).z == an.fit_ensemble(V, K[:100]).z == an.fit_ensemble(V, k2.T).z
    assert an.fit_power_law(V[0], k2[:, :1]).z == an.fit_power_law(V[0], K[:100]).z
    # as many runs as taps: either layout is read by the one whose runs agree
    Vs = synthetic(np.random.default_rng(27), 12, K[:12], 1.0, 2, 10)
    ks = np.repeat(K[:12, None], 12, axis=1)
    assert an.fit_ensemble(Vs, ks).z == an.fit_ensemble(Vs, ks.T).z == an.fit_ensemble(Vs, K[:12]).z
    with pytest.raises(ValueError, match="k must be finite"):
        an.fit_ensemble(V, np.where(k2 == 5, np.nan, k2))


def test_reprs_are_readable():
    fit = an.fit_ensemble(synthetic(np.random.default_rng(24), 10, K, 1.0, 20, 400))
    text = repr(fit)
    assert re.match(r"PowerLawFit\(z=(0\.99|1\.00)\d* ± 0\.0\d+ \[jackknife, 10 runs\]", text), text
    assert "status='ok'" in text and "k in [" in text and "bins at 20/decade" in text
    assert repr(fit.crossovers).startswith("Crossovers(onset k = ")
    assert repr(an.WindowRule()).startswith("WindowRule(low=0.2, high=0.8")


V_OK = synthetic(np.random.default_rng(25), 3, K[:100], 1.0, 10, 50)


@pytest.mark.parametrize("call, message", [
    (lambda: an.fit_power_law(V_OK), "V must be 1-D (taps,), got shape (3, 100)"),
    (lambda: an.fit_ensemble(V_OK[0]), "V must be 2-D (runs, taps), got shape (100,)"),
    (lambda: an.find_crossovers(np.ones((2, 3, 4))), "V must be 1-D (taps,) or 2-D (runs, taps), got shape (2, 3, 4)"),
    (lambda: an.fit_ensemble(V_OK[:1]), "fit_ensemble needs at least 2 runs for an error bar, got 1; "
                                        "use fit_power_law for one curve"),
    (lambda: an.fit_ensemble({"k": np.arange(101), "V": np.r_[1.0, V_OK[0]]}),     # a one-run metrics table
     "fit_ensemble needs at least 2 runs for an error bar, got 1; use fit_power_law for one curve"),
    (lambda: an.fit_power_law(V_OK[0, :9]), "V has 9 taps; at least 10 are needed "
                                            "(early_bins + min_bins + late_bins of the rule)"),
    (lambda: an.fit_power_law(np.r_[V_OK[0, :5], np.nan, V_OK[0, 6:]]), "V must be finite; found nan at index 5"),
    (lambda: an.fit_ensemble(np.where(np.arange(100) == 7, np.inf, V_OK)), "V must be finite; found inf at index (0, 7)"),
    (lambda: an.fit_power_law(np.r_[V_OK[0, :3], 0.0, V_OK[0, 4:]]),
     "V must be positive (its logarithm is taken); found 0 at index 3"),
    (lambda: an.detect_pattern(-V_OK), "V must be positive (its logarithm is taken); found -"),
    (lambda: an.fit_power_law(["a"] * 20), "V must be an array of real numbers"),
    (lambda: an.fit_power_law(V_OK[0] + 1j), "V must be an array of real numbers, got a complex array"),
    (lambda: an.find_crossovers(V_OK > 0), "V must be an array of real numbers, got a boolean array"),
    (lambda: an.fit_power_law(np.ma.masked_array(V_OK[0], mask=K[:100] > 50)),
     "V is a masked array with 50 masked values; pass only the values to use"),
    # a curve over too short a range of k: its early and late levels would overlap, and V, which
    # grows 8 times, was said to grow 1.95 times and not to take off
    (lambda: an.fit_power_law((K[9:20] / 10) ** 3, K[9:20]),
     "k from 10 to 20 spans too little for the rule: its early level (the first early_bins = 3 log-bins) and "
     "its late level (the last factor late_span = 2 in k, at least late_bins = 3 bins) overlap in its 7 bins at "
     "bins_per_decade = 20; fit a curve over a wider range of k"),
    (lambda: an.detect_pattern(V_OK[0], rule=an.WindowRule(late_bins=30)), "k from 1 to 100 spans too little"),
    (lambda: an.fit_power_law(V_OK[0], K[:99]), "k must be 1-D with one tap number per sample of V (100), got shape (99,)"),
    (lambda: an.fit_ensemble(V_OK, np.stack([K[:100], K[:100], K[1:101]], axis=1)),
     "k of shape (100, 3) gives the runs different taps; give one 1-D k of 100 taps"),
    (lambda: an.fit_power_law(V_OK[0], np.r_[0.0, K[1:100]]),
     "k must be positive (its logarithm is taken); found 0 at index 0"),
    (lambda: an.fit_power_law(V_OK[0], np.r_[K[:4], 4.0, K[5:100]]), "k must be strictly increasing; k[4] = 4 follows k[3] = 4"),
    (lambda: an.fit_ensemble(V_OK, error="bayes"), "error must be 'jackknife' or 'bootstrap', got 'bayes'"),
    (lambda: an.fit_ensemble(V_OK, average="median"), "average must be 'mean' or 'geometric', got 'median'"),
    (lambda: an.fit_ensemble(V_OK, error="bootstrap", n_boot=1), "n_boot must be at least 2, got 1"),
    (lambda: an.fit_ensemble(V_OK, refit_window="yes"), "refit_window must be True or False, got 'yes'"),
    (lambda: an.fit_power_law(V_OK[0], rule={"low": 0.1}), "rule must be a WindowRule, got dict"),
    (lambda: an.WindowRule(low=0.8, high=0.2), "low and high must satisfy 0 < low < high < 1; got low = 0.8, high = 0.2"),
    (lambda: an.WindowRule(min_bins=2), "min_bins must be at least 3, got 2"),
    (lambda: an.WindowRule(min_bins=4.5), "min_bins must be an integer, got 4.5"),
    (lambda: an.WindowRule(min_growth=1.0), "min_growth must be greater than 1, got 1.0"),
    (lambda: an.WindowRule(bins_per_decade=float("nan")), "bins_per_decade must be finite, got nan"),
    (lambda: an.WindowRule(late_span=1), "late_span must be greater than 1, got 1"),
    (lambda: an.WindowRule(saturation_slope=0), "saturation_slope must be positive, got 0"),
    (lambda: an.detect_pattern(V_OK, reference=-1.0), "reference must be positive, got -1.0"),
    (lambda: an.detect_pattern(V_OK, reference="x"), "reference must be a real number, got 'x'"),
    (lambda: an.local_slope(V_OK, smooth=0), "smooth must be at least 1, got 0"),
    (lambda: an.log_bin(V_OK, bins_per_decade=0), "bins_per_decade must be positive, got 0"),
    (lambda: an.structure_factor_length(np.ones(5)),
     "field must be a 2-D array (N, M) or a batch (R, N, M), got shape (5,)"),
    (lambda: an.structure_factor_length(np.ones((1, 5))),
     "field must have at least 2 sites along each lattice axis, got shape (1, 5)"),
    (lambda: an.structure_factor_length(np.where(I == 2, np.nan, 1.0)), "field must be finite; found nan at index (2, 0)"),
    (lambda: an.structure_factor_length(np.ones((4, 4)), spacing=-1),
     "spacing must be a positive number or a pair (dy, dx) of them, got -1"),
    (lambda: an.radial_structure_factor(np.ones((4, 4)), spacing=(1, 2, 3)),
     "spacing must be a positive number or a pair (dy, dx) of them, got (1, 2, 3)"),
])
def test_bad_input_raises_value_error(call, message):
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        call()


def test_module_imports_neither_taichi_nor_matplotlib():
    path = Path(an.__file__)
    code = (f"import importlib.util, sys\n"
            f"spec = importlib.util.spec_from_file_location('heaplet_analysis', {str(path)!r}, "
            f"submodule_search_locations=[{str(path.parent)!r}])\n"
            f"mod = importlib.util.module_from_spec(spec); sys.modules['heaplet_analysis'] = mod\n"
            f"spec.loader.exec_module(mod)\n"
            f"bad = [m for m in ('taichi', 'matplotlib') if m in sys.modules]\n"
            f"assert not bad, bad\n")
    python_child(code, timeout=60)
    assert importlib.util.find_spec("taichi_heaplets.analysis") is not None


def test_resamples_without_a_window_are_counted_and_left_out():
    # one run grows 3.5 times, the other stays flat: the mean grows about 2.25 times, but
    # a bootstrap resample drawing the flat run twice never takes off
    rng = np.random.default_rng(26)
    V = np.vstack([synthetic(rng, 1, K[:500], 1.0, 20, 70, noise=0.01),
                   10 * np.exp(0.01 * rng.standard_normal((1, 500)))])
    fit = an.fit_ensemble(V, error="bootstrap", n_boot=200, refit_window=True)
    assert fit.ok and np.isfinite(fit.z_err)
    failed = int(re.search(r"(\d+) of 200 resamples had no window", fit.note).group(1))
    assert 20 < failed < 80 and fit.z_replicates.size == 200 - failed


def test_a_history_or_a_metrics_table_is_taken_whole_with_its_taps():
    """fit_ensemble(history) is fit_ensemble(history["V"].T, history["k"]); a batch's
    metrics table (rows tap by tap, replicas within, the initial state's k = 0 first)
    gives the same curves; V laid out as the history's (taps, runs) with its k is refused
    by name, as is a k starting at 0."""
    rng = np.random.default_rng(3)
    taps, runs = 80, 10
    k = np.arange(1, taps + 1)
    V = 10 * np.minimum(np.maximum(k, 8), 50)[None, :] ** 0.9 * np.exp(0.05 * rng.standard_normal((runs, taps)))
    history = {"k": np.repeat(k[:, None], runs, axis=1), "V": V.T, "l": V.T ** (1 / 3)}
    fit = an.fit_ensemble(V, k)
    assert fit.ok and an.fit_ensemble(history).z == fit.z
    assert an.find_crossovers(history) == an.find_crossovers(V, k)
    assert an.detect_pattern(history).pattern == an.detect_pattern(V, k).pattern
    table = {"k": np.repeat(np.arange(taps + 1), runs), "replica": np.tile(np.arange(runs), taps + 1),
             "V": np.vstack([np.full(runs, 7.0), V.T]).ravel()}
    got_V, got_k = an.curves(table)
    np.testing.assert_array_equal(got_V, V)
    np.testing.assert_array_equal(got_k, k)
    assert an.fit_ensemble(table).z == fit.z
    one = {"k": np.arange(taps + 1), "V": np.r_[7.0, V[0]]}                      # one lattice's metrics.csv
    assert an.fit_power_law(one).z == an.fit_power_law(V[0], k).z
    np.testing.assert_array_equal(an.curves(history, "l")[0], V ** (1 / 3))
    with pytest.raises(ValueError, match=r"has the layout of a batched history's k, \(taps, runs\); give "
                                         r"history\['V'\]\.T"):
        an.fit_ensemble(history["V"], history["k"])
    with pytest.raises(ValueError, match=r"layout of a batched history's k"):          # 3 replicas: not "3 taps"
        an.fit_ensemble(history["V"][:, :3], history["k"][:, :3])
    with pytest.raises(ValueError, match=r"found 0 at index 0: the initial state \(metrics.csv's first row\)"):
        an.fit_power_law(one["V"], one["k"])
    with pytest.raises(ValueError, match="k is taken from the table"):
        an.fit_ensemble(history, k)
    with pytest.raises(ValueError, match="the table has no column 'V'"):
        an.curves({"k": k})
    with pytest.raises(ValueError, match="not tap by tap with replicas 0, 1, ..."):
        an.curves({**table, "replica": table["replica"][::-1]})
