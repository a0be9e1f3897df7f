"""Per-replica measures, summed in float64: mass, sum of n^2, largest face slope,
number of peaks (8-neighbour local maxima above the replica's mean thickness),
smallest and largest height, non-finite heights. One thread per row on every arch,
and rows added in a fixed order, so the figures are the same on any thread count."""
import taichi as ti

from .avalanche import site_slope2
from .lattice import ARR1, ARR2, ARR3, SITES, each_row, is_finite, is_local_max

# columns of the ``out`` field
MASS, SUM_SQ, SLOPE2, PEAKS, MIN, MAX, NONFINITE = range(7)
NCOLS = 7


@ti.func
def site_measures(n: ti.template(), mean: ti.template(), r, i, j):
    """(n, n^2 in f64, the site's largest face g^2, 1 if a peak above the mean, 1 if not finite)."""
    h = n[r, i, j]
    hd = ti.cast(h, ti.f64)
    peak = 1 if h > mean[r] and is_local_max(n, r, i, j) else 0
    bad = 0 if is_finite(h) else 1
    return hd, hd * hd, site_slope2(n, r, i, j, 1.0, 0.0), peak, bad


@ti.func
def row_measures(r, i, n: ti.template(), mean: ti.template(), rows_out: ti.template()):
    """The sums, extremes and counts of row i of replica r into rows_out[r, i]."""
    mass = ti.f64(0.0)
    sq = ti.f64(0.0)
    s2 = 0.0
    peaks = 0
    bad = 0
    lo = ti.cast(n[r, i, 0], ti.f64)
    hi = lo
    for j in range(n.shape[2]):
        a, b, c, d, e = site_measures(n, mean, r, i, j)
        mass += a
        sq += b
        s2 = ti.max(s2, c)
        peaks += d
        bad += e
        lo = ti.min(lo, a)
        hi = ti.max(hi, a)
    rows_out[r, i, MASS] = mass
    rows_out[r, i, SUM_SQ] = sq
    rows_out[r, i, SLOPE2] = ti.cast(s2, ti.f64)
    rows_out[r, i, PEAKS] = ti.cast(peaks, ti.f64)
    rows_out[r, i, NONFINITE] = ti.cast(bad, ti.f64)
    rows_out[r, i, MIN] = lo
    rows_out[r, i, MAX] = hi


@ti.kernel
def measures(n: ARR3, mean: ARR1, rows_out: ARR3, out: ARR2, layout: ti.template(), spread: ti.i32):
    """Row by row into ``rows_out`` (R, N, NCOLS), then each replica's rows in order: the
    sums do not depend on the thread schedule, so the measures are reproducible."""
    R, N = n.shape[0], n.shape[1]
    each_row(R, N, layout, spread, row_measures, (n, mean, rows_out))
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        for c in ti.static(range(NCOLS)):
            out[r, c] = rows_out[r, 0, c]
        for i in range(1, N):
            for c in ti.static((MASS, SUM_SQ, PEAKS, NONFINITE)):
                out[r, c] += rows_out[r, i, c]
            out[r, SLOPE2] = ti.max(out[r, SLOPE2], rows_out[r, i, SLOPE2])
            out[r, MIN] = ti.min(out[r, MIN], rows_out[r, i, MIN])
            out[r, MAX] = ti.max(out[r, MAX], rows_out[r, i, MAX])
