"""Per-replica measures, summed in float64: mass, sum of n^2, largest face slope,
number of peaks (8-neighbour local maxima above the replica's mean thickness),
smallest and largest height, non-finite heights. One thread per row on every arch,
and rows added in a fixed order, so the figures are the same on any thread count."""
import taichi as ti

from .avalanche import window_slope2
from .lattice import ARR1, ARR2, ARR3, SITES, any_higher, down, each_row, is_finite, rows_at, up
from .prepared import prepared

# columns of the ``out`` field
MASS, SUM_SQ, SLOPE2, PEAKS, MIN, MAX, NONFINITE = range(7)
NCOLS = 7


@ti.func
def row_measures(r, i, n: ti.template(), mean: ti.template(), rows_out: ti.template()):
    """The sums, extremes and counts of row i of replica r into rows_out[r, i]: n and n^2
    in f64, the largest face g^2 (each site's east and north faces,
    avalanche.window_slope2), the peaks above the mean (8-neighbour local maxima,
    lattice.any_higher) and the non-finite heights, with a sliding window of three
    columns (three loads a site)."""
    N, M = n.shape[1], n.shape[2]
    a, b = down(i, N), up(i, N)
    mass = ti.f64(0.0)
    sq = ti.f64(0.0)
    s2 = 0.0
    peaks = 0
    bad = 0
    lo = ti.cast(n[r, i, 0], ti.f64)
    hi = lo
    um, cm, dm = rows_at(n, r, a, i, b, M - 1)
    u0, c0, d0 = rows_at(n, r, a, i, b, 0)
    for j in range(M):
        u1, c1, d1 = rows_at(n, r, a, i, b, up(j, M))
        hd = ti.cast(c0, ti.f64)
        mass += hd
        sq += hd * hd
        s2 = ti.max(s2, window_slope2(u0, c0, d0, cm, dm, u1, c1, d1, 1.0, 0.0))
        if c0 > mean[r] and not any_higher(c0, um, u0, u1, cm, c1, dm, d0, d1):
            peaks += 1
        if not is_finite(c0):
            bad += 1
        lo = ti.min(lo, hd)
        hi = ti.max(hi, hd)
        um, cm, dm = u0, c0, d0
        u0, c0, d0 = u1, c1, d1
    rows_out[r, i, MASS] = mass
    rows_out[r, i, SUM_SQ] = sq
    rows_out[r, i, SLOPE2] = ti.cast(s2, ti.f64)
    rows_out[r, i, PEAKS] = ti.cast(peaks, ti.f64)
    rows_out[r, i, NONFINITE] = ti.cast(bad, ti.f64)
    rows_out[r, i, MIN] = lo
    rows_out[r, i, MAX] = hi


@prepared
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
