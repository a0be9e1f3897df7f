"""Analysis of coarsening curves: power-law fits of V(k) with error bars, onset and
saturation, the no-pattern test, and the structure-factor length of a field.

Pure NumPy: this package imports neither Taichi nor matplotlib (nor anything else of
taichi_heaplets), so it can analyse saved histories anywhere. Its modules: ``fits``
(the window rule, the fits, the crossovers), ``pattern`` (the no-pattern test),
``structure`` (the structure-factor length) and ``checks`` (the checks of the inputs).

Notation (Goh & Jacobs): after k taps the layer has thickness n(x, k); its length
l = sum n^2 / sum n and the heaplet volume V = l^3. For a batched ``Simulation`` the
history is laid out (taps, replicas); the functions here take runs first, so pass
``history["V"].T`` (with ``history["k"]`` as it is, or one 1-D k), or the history
itself with no k: ``fit_ensemble(history)``. A metrics table (``recorders.read_metrics``
of metrics.csv, one row a tap and a replica) may be passed the same way; ``curves``
gives the (V, k) arrays of either, without the initial state's k = 0. Any positive
coarsening measure may be passed in place of V (l, or L_S^3 from
``structure_factor_length``); the exponent is then that measure's.

The rule for the fit window
---------------------------
A curve V(k) has three regions: an early plateau (the layer is still close to its
random initial state), an intermediate region where V grows roughly like k^z, and a
late plateau (one heap holds nearly all the grains). The exponent z is measured as
follows; every threshold is a field of ``WindowRule`` and the defaults are given.

1. **Ensemble curve.** For several runs, the curve analysed is ln <V>, the logarithm
   of the mean over runs of V at each tap (``average="geometric"`` takes <ln V>
   instead).
2. **Log-binning.** ln V is averaged over bins of equal width in log10 k
   (``bins_per_decade`` = 20); each bin's abscissa is the mean of ln k over its taps.
   The first bins hold single taps, later bins average many, so every decade of k
   weighs the same in the fit.
3. **Plateau levels.** The early level e is the median of the binned ln V over the
   first ``early_bins`` = 3 bins (for a curve sampled at every tap: taps 1, 2, 3; a
   curve that rises from the first tap has its early level, and so its onset, there).
   The late level s is the median over the bins of the
   last factor ``late_span`` = 2 in k (at least ``late_bins`` = 3 bins).
   The rise is D = s - e.
4. **Take-off.** The curve takes off (a pattern forms) if the growth exp(D) is at
   least ``min_growth`` = 2, i.e. V at the end of the run is at least twice its early
   value (l has grown by at least 2^(1/3), 26 %). Otherwise there is no
   intermediate region: z is not defined (status ``"no_takeoff"``).
5. **Window.** After a running median over 3 bins (against single-bin spikes), the
   window is the run of bins that lies between ``low`` = 20 % and ``high`` = 80 % of the
   way from e to s in ln V: it ends just before the first bin at or above
   e + high*D, and starts just after the last bin, before that, that lies below
   e + low*D (a "20-80 % rise" rule, as rise times are defined in signal processing).
   If the window holds fewer than ``min_bins`` = 4 bins (a steep, sudden rise), the
   bins are made finer (bins per decade doubled) until it holds ``min_bins`` or every
   bin is a single tap; if it is still too short, status is ``"window_too_short"``.
6. **Fit.** z is the slope of the ordinary least-squares line through the binned
   (ln k, ln V) points of the window; the prefactor gives V ~ amplitude * k^z there.
   ``local_slope`` gives d ln V / d ln k on the same bins, to check by eye that it has
   a plateau over the window.
7. **Error bar.** For one curve, the regression standard error of the slope (it assumes
   independent scatter of the binned points about the line, so it is a lower bound
   when the noise along one run is correlated). For an ensemble, the spread over runs:
   the jackknife (leave one run out, default) or the bootstrap (resample runs with
   replacement) of the whole estimate, with the window kept as found on the full
   ensemble (``refit_window=True`` re-finds it in every resample, so the error bar also
   holds the uncertainty of the window). ``z_sys`` is the largest change of z when one
   end of the window is moved by one bin either way: a systematic error from the rule.

   What the error bars hold, measured on synthetic curves V = 3 g(k)^z with lognormal
   noise (300 curves or ensembles a case, k = 1 ... 200 or 1000):

   - an ensemble of 10 runs of a pure power law (10 % noise, independent from tap to
     tap): z within ±z_err in 68 % of ensembles, and the spread of z over ensembles 0.95
     times the rms z_err;
   - one curve, the same noise: 57 %, 1.03 times; but one curve whose ln V wanders as a
     random walk along the run (as a run's own history does) 16 %, 5.3 times: the
     regression error understates the scatter about five-fold there. Fit an ensemble;
   - the window is found on the noisy curve itself, which pulls z low where the noise is
     large: z = 0.5 fitted as 0.470 ± 0.079 (mean ± spread) on one curve of 30 % noise,
     0.483 on ensembles of 3 runs, 0.499 on 10 runs of 10 % noise;
   - z is the mean local slope over the window, not an asymptotic exponent. Where the
     crossovers are smooth, g = (5^4 + k^4)^(1/4) capped at 200 the same way, the fits of
     10 runs give z = 0.993 for a true 1 (z_err 0.007 at 10 % noise, 0.001 at 1 %), so
     ±z_err covers 1 in 46 % and 0 % of ensembles; z_sys (one bin) does not measure that
     bias. ``local_slope`` shows whether the window has a plateau.
8. **Saturation.** The curve has saturated if the least-squares slope of ln V over the
   late bins (the last factor ``late_span`` in k) is below ``saturation_slope`` = 0.25
   times z (or, without a fit, times the mean slope of the rise): the late plateau then
   spans at least the last factor of 2 in k.
9. **Onset and saturation taps** are crossovers: the taps where the fitted power law
   meets the early level (onset, k_on = exp((e - a)/z) with a the intercept) and the
   late level (saturation, only if the curve has saturated), clipped to the taps
   sampled. Without a fit they are the first and last taps of the window.

The no-pattern rule
-------------------
``detect_pattern`` applies the take-off rule (4): no pattern forms within the run if
V at the end (the late level) is less than ``min_growth`` = 2 times the reference, the
early level by default. A flat layer has l = n_mean exactly and any roughness raises l,
so n_mean^3 is a lower bound of V; pass ``reference=n_mean**3`` to measure growth from
the flat-layer value instead of the first taps. A run that is still flat at its last
tap counts as no pattern: the verdict holds for the taps run.

Structure-factor length
-----------------------
``structure_factor_length(n)`` is L_S = 2 pi / <q>, with <q> the first moment of the
circularly averaged structure factor S(q) = |FFT(n - mean)|^2 / (N M) of a periodic
N x M lattice (see ``radial_structure_factor`` for the shells).
"""
from __future__ import annotations

from .checks import curves
from .fits import (STATUSES, Crossovers, PowerLawFit, WindowRule, find_crossovers, fit_ensemble, fit_power_law,
                   local_slope, log_bin)
from .pattern import PatternTest, detect_pattern
from .structure import radial_structure_factor, structure_factor_length

__all__ = [
    "WindowRule", "PowerLawFit", "Crossovers", "PatternTest",
    "fit_power_law", "fit_ensemble", "find_crossovers", "detect_pattern",
    "log_bin", "local_slope", "radial_structure_factor", "structure_factor_length", "curves", "STATUSES",
]
