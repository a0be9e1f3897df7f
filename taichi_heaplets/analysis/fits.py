"""Power-law fits of coarsening curves V(k): the fit-window rule (``WindowRule``), the
log-binning, the fits of one curve and of an ensemble with their error bars, and the
onset and saturation taps. The rule is described in the package's docstring.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np

from .checks import check_curves, check_integer, check_real, log_average

_LN10 = math.log(10.0)
STATUSES = ("ok", "no_takeoff", "window_too_short")


# ====================================================================== the rule
@dataclass(frozen=True)
class WindowRule:
    """The thresholds of the fit-window rule (see the package's docstring for the rule).

    low, high         the window spans the part of the rise of ln V between these
                      fractions of the way from the early to the late level [0.2, 0.8]
    bins_per_decade   log-bins per decade of k [20]
    min_bins          fewest bins a window may hold (at least 3) [4]
    early_bins        bins whose median is the early level [3]
    late_span         the late level and slope come from the last factor late_span in k [2]
    late_bins         ... and from at least this many bins [3]
    min_growth        least growth late/early of V for a take-off (a pattern) [2]
    saturation_slope  saturated when the late slope is below this times z [0.25]
    """

    low: float = 0.2
    high: float = 0.8
    bins_per_decade: float = 20.0
    min_bins: int = 4
    early_bins: int = 3
    late_span: float = 2.0
    late_bins: int = 3
    min_growth: float = 2.0
    saturation_slope: float = 0.25

    def __post_init__(self):
        low, high = check_real("low", self.low), check_real("high", self.high)
        if not 0.0 < low < high < 1.0:
            raise ValueError(f"low and high must satisfy 0 < low < high < 1; got low = {self.low!r}, "
                             f"high = {self.high!r}")
        if check_real("bins_per_decade", self.bins_per_decade) <= 0:
            raise ValueError(f"bins_per_decade must be positive, got {self.bins_per_decade!r}")
        check_integer("min_bins", self.min_bins, 3)
        check_integer("early_bins", self.early_bins, 1)
        check_integer("late_bins", self.late_bins, 2)
        if check_real("late_span", self.late_span) <= 1:
            raise ValueError(f"late_span must be greater than 1, got {self.late_span!r}")
        if check_real("min_growth", self.min_growth) <= 1:
            raise ValueError(f"min_growth must be greater than 1, got {self.min_growth!r}")
        if check_real("saturation_slope", self.saturation_slope) <= 0:
            raise ValueError(f"saturation_slope must be positive, got {self.saturation_slope!r}")

    @property
    def min_taps(self) -> int:
        """The fewest taps a curve needs for the rule to apply."""
        return self.early_bins + self.min_bins + self.late_bins


def rule_or_default(rule: WindowRule | None) -> WindowRule:
    """``rule``, or the default WindowRule for None."""
    if rule is None:
        return WindowRule()
    if not isinstance(rule, WindowRule):
        raise ValueError(f"rule must be a WindowRule, got {type(rule).__name__}")
    return rule


# ====================================================================== results
def format_g(x: float | None) -> str:
    """A number to 4 significant digits in the results' texts; None as None."""
    return "None" if x is None else f"{x:.4g}"


@dataclass(frozen=True, repr=False)
class Crossovers:
    """Where a curve V(k) leaves its early plateau and reaches its late one.

    onset, saturation      sample indices (into k) of the crossover taps; None when the
                           curve never takes off / never saturates within the run
    k_onset, k_saturation  the crossover taps themselves (real numbers; see rule 9)
    early_level, late_level  V at the early and late plateaus (rule 3)
    growth                 late_level / early_level
    late_slope             d ln V / d ln k over the last factor late_span in k
    took_off, saturated    rules 4 and 8
    """

    took_off: bool
    saturated: bool
    onset: int | None
    saturation: int | None
    k_onset: float | None
    k_saturation: float | None
    early_level: float
    late_level: float
    growth: float
    late_slope: float

    def __repr__(self) -> str:
        if not self.took_off:
            return (f"Crossovers(never takes off: V {format_g(self.early_level)} -> {format_g(self.late_level)}, "
                    f"growth {self.growth:.3g})")
        on = f"onset k = {format_g(self.k_onset)} (index {self.onset})"
        sat = (f"saturation k = {format_g(self.k_saturation)} (index {self.saturation})" if self.saturated
               else f"never saturates (late slope {self.late_slope:.3g})")
        return (f"Crossovers({on}, {sat}, V {format_g(self.early_level)} -> {format_g(self.late_level)}, "
                f"growth {self.growth:.3g})")


@dataclass(frozen=True, repr=False)
class PowerLawFit:
    """V ~ amplitude * k^z over a window of taps.

    z, z_err      the exponent and its standard error (nan unless status == "ok")
    method        "regression" (one curve), "jackknife" or "bootstrap" (over runs)
    n_runs        how many runs went into the curve
    k_range       (first, last) tap of the window; index_range the same as sample indices
    n_bins        bins in the window, found at bins_per_decade bins per decade
    amplitude     prefactor of the fitted law
    z_sys         largest change of z when a window end moves by one bin (rule 7)
    status        "ok", "no_takeoff" or "window_too_short"; note says why in words
    crossovers    onset and saturation (``Crossovers``)
    z_runs        for an ensemble: z of each run alone over the same window
    z_replicates  the jackknife or bootstrap values of z
    """

    z: float
    z_err: float
    method: str
    n_runs: int
    k_range: tuple[float, float] | None
    index_range: tuple[int, int] | None
    n_bins: int
    bins_per_decade: float
    amplitude: float
    z_sys: float
    status: str
    note: str
    crossovers: Crossovers
    z_runs: np.ndarray | None = None
    z_replicates: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """True when z was measured."""
        return self.status == "ok"

    def __repr__(self) -> str:
        runs = f"{self.n_runs} run{'s' if self.n_runs != 1 else ''}"
        if not self.ok:
            return f"PowerLawFit(z=nan, status={self.status!r}: {self.note}; {runs})"
        lo, hi = self.k_range
        return (f"PowerLawFit(z={self.z:.4g} ± {self.z_err:.2g} [{self.method}, {runs}], "
                f"k in [{lo:g}, {hi:g}] ({self.n_bins} bins at {self.bins_per_decade:g}/decade), "
                f"z_sys={self.z_sys:.2g}, status='ok')")


# ====================================================================== binning
def _starts(lnk: np.ndarray, bpd: float) -> np.ndarray:
    """First sample index of each occupied log-bin (k is increasing, so bins are contiguous)."""
    b = np.floor((lnk - lnk[0]) * (bpd / _LN10) + 1e-9).astype(np.int64)
    return np.flatnonzero(np.r_[True, b[1:] != b[:-1]])


def _binned(y: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Mean of y (..., T) over each bin."""
    counts = np.diff(np.r_[starts, y.shape[-1]])
    return np.add.reduceat(y, starts, axis=-1) / counts


def _median3(y: np.ndarray) -> np.ndarray:
    if y.size < 3:
        return y.copy()
    out = y.copy()
    out[1:-1] = np.median(np.stack([y[:-2], y[1:-1], y[2:]]), axis=0)
    return out


def _ols(x: np.ndarray, Y: np.ndarray):
    """Least-squares line through (x, Y[..., :]); returns slope, intercept, slope s.e."""
    n = x.size
    xm = x.mean()
    dx = x - xm
    sxx = float(dx @ dx)
    ym = Y.mean(axis=-1)
    slope = (Y - ym[..., None]) @ dx / sxx
    icpt = ym - slope * xm
    if n > 2:
        r = Y - icpt[..., None] - slope[..., None] * x
        se = np.sqrt((r * r).sum(axis=-1) / (n - 2) / sxx)
    else:
        se = np.full_like(slope, np.nan)
    return slope, icpt, se


@dataclass
class _Analysis:
    """Everything the rule finds on one curve (internal)."""

    e: float
    s: float
    late_slope: float
    took_off: bool
    starts: np.ndarray | None = None     # the bins the window was found on
    lo: int = 0
    hi: int = 0                           # window = bins [lo, hi)
    bpd: float = 0.0
    z: float = math.nan
    icpt: float = math.nan
    se: float = math.nan
    saturated: bool = False
    status: str = "no_takeoff"


def _window(xb, yb, e, D, rule):
    sm = _median3(yb)
    t_lo, t_hi = e + rule.low * D, e + rule.high * D
    above = np.flatnonzero(sm >= t_hi)
    hi = int(above[0]) if above.size else sm.size
    below = np.flatnonzero(sm[:hi] < t_lo)
    lo = int(below[-1]) + 1 if below.size else 0
    return lo, hi


def analyse(y: np.ndarray, lnk: np.ndarray, rule: WindowRule) -> _Analysis:
    """Apply rules 2-8 to the curve y = ln V(k)."""
    T = y.size
    starts = _starts(lnk, rule.bins_per_decade)
    xb, yb = _binned(lnk, starts), _binned(y, starts)
    nb = xb.size
    e = float(np.median(yb[:min(rule.early_bins, nb)]))
    late = np.flatnonzero(xb >= lnk[-1] - math.log(rule.late_span))
    if late.size < rule.late_bins:
        late = np.arange(max(nb - rule.late_bins, 0), nb)
    if late[0] < rule.early_bins:
        raise ValueError(
            f"k from {math.exp(lnk[0]):g} to {math.exp(lnk[-1]):g} spans too little for the rule: its early level "
            f"(the first early_bins = {rule.early_bins} log-bins) and its late level (the last factor late_span = "
            f"{rule.late_span:g} in k, at least late_bins = {rule.late_bins} bins) overlap in its {nb} bin{'s' if nb != 1 else ''} at "
            f"bins_per_decade = {rule.bins_per_decade:g}; fit a curve over a wider range of k, or use a WindowRule "
            "with more bins_per_decade, a smaller late_span or fewer early_bins or late_bins")
    s = float(np.median(yb[late]))
    late_slope = float(_ols(xb[late], yb[late])[0]) if late.size >= 2 else math.nan
    D = s - e
    a = _Analysis(e=e, s=s, late_slope=late_slope, took_off=D >= math.log(rule.min_growth))
    if not a.took_off:
        return a
    bpd = rule.bins_per_decade
    # bins narrower than the closest pair of taps hold one tap each: no need to go finer
    finest = 2.0 * _LN10 / float(np.diff(lnk).min())
    lo, hi = _window(xb, yb, e, D, rule)
    while hi - lo < rule.min_bins and starts.size < T:
        bpd *= 2.0
        if bpd >= finest:
            starts = np.arange(T)
        else:
            starts = _starts(lnk, bpd)
        xb, yb = _binned(lnk, starts), _binned(y, starts)
        lo, hi = _window(xb, yb, e, D, rule)
    a.starts, a.lo, a.hi, a.bpd = starts, lo, hi, bpd
    if hi - lo >= rule.min_bins:
        z, icpt, se = _ols(xb[lo:hi], yb[lo:hi])
        a.z, a.icpt, a.se, a.status = float(z), float(icpt), float(se), "ok"
        z_ref = a.z
    else:
        a.status = "window_too_short"
        x0 = xb[max(lo - 1, 0)]
        x1 = xb[min(hi, xb.size - 1)]
        z_ref = (rule.high - rule.low) * D / (x1 - x0) if x1 > x0 else math.inf
    a.saturated = bool(late_slope < rule.saturation_slope * z_ref)
    return a


def _sample_range(a: _Analysis, T: int) -> tuple[int, int]:
    ends = np.r_[a.starts, T]
    return int(ends[a.lo]), int(ends[a.hi]) - 1


def _crossovers(a: _Analysis, lnk: np.ndarray) -> Crossovers:
    growth = math.exp(a.s - a.e)
    base = dict(early_level=math.exp(a.e), late_level=math.exp(a.s), growth=growth, late_slope=a.late_slope)
    if not a.took_off:
        return Crossovers(took_off=False, saturated=False, onset=None, saturation=None,
                          k_onset=None, k_saturation=None, **base)

    def at(lnx):
        lnx = min(max(lnx, lnk[0]), lnk[-1])
        return int(np.argmin(np.abs(lnk - lnx))), math.exp(lnx)

    if a.status == "ok" and a.z > 0:
        on_i, k_on = at((a.e - a.icpt) / a.z)
        sat_i, k_sat = at((a.s - a.icpt) / a.z) if a.saturated else (None, None)
    else:
        i0, i1 = _sample_range(a, lnk.size)
        i1 = max(i0, i1)                        # an empty window (a step): onset and saturation at once
        on_i, k_on = i0, math.exp(lnk[i0])
        sat_i, k_sat = (i1, math.exp(lnk[i1])) if a.saturated else (None, None)
    return Crossovers(took_off=True, saturated=a.saturated, onset=on_i, saturation=sat_i,
                      k_onset=k_on, k_saturation=k_sat, **base)


def _z_sys(a: _Analysis, y: np.ndarray, lnk: np.ndarray) -> float:
    xb, yb = _binned(lnk, a.starts), _binned(y, a.starts)
    best = 0.0
    for lo, hi in ((a.lo - 1, a.hi), (a.lo + 1, a.hi), (a.lo, a.hi - 1), (a.lo, a.hi + 1)):
        if 0 <= lo and hi <= xb.size and hi - lo >= 3:
            best = max(best, abs(float(_ols(xb[lo:hi], yb[lo:hi])[0]) - a.z))
    return best


def _fit(a: _Analysis, y: np.ndarray, k: np.ndarray, rule: WindowRule, method: str, n_runs: int,
         err: float, z_runs=None, z_reps=None) -> PowerLawFit:
    lnk = np.log(k)
    cross = _crossovers(a, lnk)
    if a.status == "no_takeoff":
        note = f"V grew by a factor {cross.growth:.3g} < min_growth = {rule.min_growth:g}"
    elif a.status == "window_too_short":
        i0, i1 = _sample_range(a, lnk.size)
        note = (f"the rise from the low to the high level spans {max(i1 - i0 + 1, 0)} sampled tap(s), "
                f"fewer than min_bins = {rule.min_bins}")
    else:
        note = "fit over the rule's window"
    if a.status != "ok":
        return PowerLawFit(z=math.nan, z_err=math.nan, method=method, n_runs=n_runs, k_range=None,
                           index_range=None, n_bins=0, bins_per_decade=a.bpd, amplitude=math.nan,
                           z_sys=math.nan, status=a.status, note=note, crossovers=cross)
    i0, i1 = _sample_range(a, lnk.size)
    return PowerLawFit(z=a.z, z_err=float(err), method=method, n_runs=n_runs,
                       k_range=(float(k[i0]), float(k[i1])), index_range=(i0, i1),
                       n_bins=a.hi - a.lo, bins_per_decade=a.bpd, amplitude=math.exp(a.icpt),
                       z_sys=_z_sys(a, y, lnk), status="ok", note=note, crossovers=cross,
                       z_runs=z_runs, z_replicates=z_reps)


# ====================================================================== the fits
def log_bin(V: Any, k: Any = None, *, bins_per_decade: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Log-bin a curve (rule 2): returns (k_bin, V_bin, counts), with k_bin and V_bin the
    geometric means of k and V over each occupied bin. A 2-D V (runs, taps) is first
    averaged over runs (arithmetic mean)."""
    V2, k = check_curves(V, k, (1, 2), 1, "")
    bpd = check_real("bins_per_decade", bins_per_decade)
    if bpd <= 0:
        raise ValueError(f"bins_per_decade must be positive, got {bins_per_decade!r}")
    lnk = np.log(k)
    starts = _starts(lnk, bpd)
    y = np.log(V2.mean(axis=0))
    return np.exp(_binned(lnk, starts)), np.exp(_binned(y, starts)), np.diff(np.r_[starts, k.size])


def local_slope(V: Any, k: Any = None, *, bins_per_decade: float = 20.0, smooth: int = 3
                ) -> tuple[np.ndarray, np.ndarray]:
    """The local exponent d ln V / d ln k of a log-binned curve, for plots and checks.

    Central differences between neighbouring bins, then a running mean over ``smooth``
    differences (1: none). Returns (k, slope): k at the midpoints (geometric) of the
    differences. A 2-D V (runs, taps) is averaged over runs first.
    """
    smooth = check_integer("smooth", smooth, 1)
    kb, Vb, _ = log_bin(V, k, bins_per_decade=bins_per_decade)
    if kb.size < smooth + 1:
        raise ValueError(f"the curve has {kb.size} log-bins; local_slope needs at least {smooth + 1}")
    x, y = np.log(kb), np.log(Vb)
    g = np.diff(y) / np.diff(x)
    xm = 0.5 * (x[1:] + x[:-1])
    if smooth > 1:
        w = np.ones(smooth) / smooth
        g = np.convolve(g, w, mode="valid")
        xm = np.convolve(xm, w, mode="valid")
    return np.exp(xm), g


def fit_power_law(V: Any, k: Any = None, *, rule: WindowRule | None = None) -> PowerLawFit:
    """Fit V ~ k^z to one curve over the window chosen by ``rule`` (the package's docstring).

    V  1-D, V at each sampled tap (positive, finite); or a one-lattice history or metrics
       table, with no k (``curves``)
    k  the taps, strictly increasing positive numbers [1, 2, ..., len(V)]

    The error bar is the regression standard error of the slope. z is nan, with
    ``status`` saying why, when the curve never takes off or rises too steeply to fit.
    """
    rule = rule_or_default(rule)
    V2, k = check_curves(V, k, 1, rule.min_taps)
    lnk, y = np.log(k), np.log(V2[0])
    a = analyse(y, lnk, rule)
    return _fit(a, y, k, rule, "regression", 1, a.se)


def fit_ensemble(V: Any, k: Any = None, *, rule: WindowRule | None = None, error: str = "jackknife",
                 average: str = "mean", n_boot: int = 1000, seed: int | None = 0,
                 refit_window: bool = False) -> PowerLawFit:
    """Fit V ~ k^z to an ensemble of runs, with an error bar from the spread over runs.

    V             2-D (runs, taps), at least 2 runs; for a batched Simulation history
                  pass ``history["V"].T``, or the history itself (or a batch's metrics
                  table) with no k (``curves``)
    k             the taps [1, 2, ..., taps], or the history's ``history["k"]`` (taps, runs)
    error         "jackknife" (leave one run out) or "bootstrap" (resample runs)
    average       "mean": fit ln <V> (the paper's average); "geometric": fit <ln V>
    n_boot, seed  bootstrap resamples and the seed of their generator
    refit_window  re-find the window in every resample (else keep the ensemble's);
                  resamples without a window are left out of the error bar (``note``
                  says how many), and z_err is nan when fewer than 2 remain

    ``z_runs`` holds each run's own z over the ensemble's window; ``z_replicates`` the
    jackknife or bootstrap values.
    """
    rule = rule_or_default(rule)
    if error not in ("jackknife", "bootstrap"):
        raise ValueError(f"error must be 'jackknife' or 'bootstrap', got {error!r}")
    if average not in ("mean", "geometric"):
        raise ValueError(f"average must be 'mean' or 'geometric', got {average!r}")
    V2, k = check_curves(V, k, (1, 2) if isinstance(V, Mapping) else 2, rule.min_taps)
    R = V2.shape[0]
    if R < 2:           # (a history or a table of one run gives one curve)
        raise ValueError(f"fit_ensemble needs at least 2 runs for an error bar, got {R}; "
                         f"use fit_power_law for one curve")
    if error == "bootstrap":
        n_boot = check_integer("n_boot", n_boot, 2)
    if not isinstance(refit_window, (bool, np.bool_)):
        raise ValueError(f"refit_window must be True or False, got {refit_window!r}")
    lnk = np.log(k)
    y = log_average(V2, average)
    a = analyse(y, lnk, rule)
    if a.status != "ok":
        return _fit(a, y, k, rule, error, R, math.nan)

    # the curves of the resamples: weights (B, R) over runs, each row summing to 1
    if error == "jackknife":
        W = (np.ones((R, R)) - np.eye(R)) / (R - 1)
    else:
        rng = np.random.default_rng(seed)
        picks = rng.integers(0, R, size=(n_boot, R))
        W = np.stack([np.bincount(p, minlength=R) for p in picks]).astype(np.float64) / R
    Y = np.log(W @ V2) if average == "mean" else W @ np.log(V2)

    failed = 0
    if refit_window:
        reps = []
        for row in Y:
            b = analyse(row, lnk, rule)
            reps.append(b.z if b.status == "ok" else math.nan)
        reps = np.asarray(reps)
        failed = int(np.isnan(reps).sum())
        reps = reps[np.isfinite(reps)]
    else:
        xb = _binned(lnk, a.starts)[a.lo:a.hi]
        reps = _ols(xb, _binned(Y, a.starts)[:, a.lo:a.hi])[0]
    n = reps.size
    if n < 2:
        err = math.nan
    elif error == "jackknife":
        err = math.sqrt((n - 1) / n * float(((reps - reps.mean()) ** 2).sum()))
    else:
        err = float(np.std(reps, ddof=1))

    xb = _binned(lnk, a.starts)[a.lo:a.hi]
    z_runs = _ols(xb, _binned(np.log(V2), a.starts)[:, a.lo:a.hi])[0]
    fit = _fit(a, y, k, rule, error, R, err, z_runs=z_runs, z_reps=np.asarray(reps))
    if failed:
        fit = replace(fit, note=f"{fit.note}; {failed} of {failed + n} resamples had no window "
                                f"and were left out of the error bar")
    return fit


def find_crossovers(V: Any, k: Any = None, *, rule: WindowRule | None = None,
                    average: str = "mean") -> Crossovers:
    """Onset and saturation of a curve (rules 3, 4, 8, 9 of the package's docstring).

    V is 1-D (one run) or 2-D (runs, taps; the ensemble curve is used), or a history or
    metrics table with no k (``curves``). ``onset`` and
    ``saturation`` are sample indices into k, None when the curve never takes off or
    never saturates within the run (see ``took_off`` and ``saturated``).
    """
    rule = rule_or_default(rule)
    V2, k = check_curves(V, k, (1, 2), rule.min_taps)
    lnk = np.log(k)
    return _crossovers(analyse(log_average(V2, average), lnk, rule), lnk)
