"""Per-replica measures, summed in float64: mass, sum of n^2, largest face slope,
number of peaks (8-neighbour local maxima above the replica's mean thickness)."""
import taichi as ti

from .avalanche import site_slope2
from .lattice import ARR1, ARR2, ARR3, is_finite, is_local_max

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
def accumulate(out: ti.template(), r, mass, sq, s2, peaks, bad, lo, hi):
    ti.atomic_add(out[r, MASS], mass)
    ti.atomic_add(out[r, SUM_SQ], sq)
    ti.atomic_max(out[r, SLOPE2], ti.cast(s2, ti.f64))
    ti.atomic_add(out[r, PEAKS], ti.cast(peaks, ti.f64))
    ti.atomic_add(out[r, NONFINITE], ti.cast(bad, ti.f64))
    ti.atomic_min(out[r, MIN], lo)
    ti.atomic_max(out[r, MAX], hi)


@ti.kernel
def measures(n: ARR3, mean: ARR1, out: ARR2, rows: ti.template()):
    R, N, M = n.shape[0], n.shape[1], n.shape[2]
    for r in range(R):
        for c in ti.static(range(NCOLS)):
            out[r, c] = 0.0
        out[r, MIN] = ti.cast(n[r, 0, 0], ti.f64)
        out[r, MAX] = ti.cast(n[r, 0, 0], ti.f64)
    if ti.static(rows):
        for r, i in ti.ndrange(R, N):
            mass = ti.f64(0.0)
            sq = ti.f64(0.0)
            s2 = 0.0
            peaks = 0
            bad = 0
            lo = ti.cast(n[r, i, 0], ti.f64)
            hi = lo
            for j in range(M):
                a, b, c, d, e = site_measures(n, mean, r, i, j)
                mass += a
                sq += b
                s2 = ti.max(s2, c)
                peaks += d
                bad += e
                lo = ti.min(lo, a)
                hi = ti.max(hi, a)
            accumulate(out, r, mass, sq, s2, peaks, bad, lo, hi)
    else:
        for r, i, j in ti.ndrange(R, N, M):
            a, b, c, d, e = site_measures(n, mean, r, i, j)
            accumulate(out, r, a, b, c, d, e, a, a)
