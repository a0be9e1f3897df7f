"""Per-replica measures, summed in float64: mass, sum of n^2, largest face slope,
number of peaks (8-neighbour local maxima above the replica's mean thickness)."""
import taichi as ti

from .avalanche import face_x, face_y
from .lattice import down, is_finite, is_local_max, up

# columns of the ``out`` field
MASS, SUM_SQ, SLOPE2, PEAKS, MIN, MAX, NONFINITE = range(7)
NCOLS = 7


@ti.kernel
def measures(n: ti.template(), mean: ti.template(), out: ti.template(), rows: ti.template()):
    R, N, M = n.shape
    W = ti.static(n.shape[2] if rows else 1)
    for r, c in out:
        out[r, c] = 0.0
    for r in mean:
        out[r, MIN] = ti.cast(n[r, 0, 0], ti.f64)
        out[r, MAX] = ti.cast(n[r, 0, 0], ti.f64)
    for r, i, jb in ti.ndrange(R, N, M // W):
        mass = ti.f64(0.0)
        sq = ti.f64(0.0)
        s2 = 0.0
        peaks = 0
        bad = 0
        lo = n[r, i, jb * W]
        hi = lo
        ip = up(i, N)
        im = down(i, N)
        for jj in range(W):
            j = jb * W + jj
            h = n[r, i, j]
            hd = ti.cast(h, ti.f64)
            mass += hd
            sq += hd * hd
            lo = ti.min(lo, h)
            hi = ti.max(hi, h)
            if not is_finite(h):
                bad += 1
            jp = up(j, M)
            jm = down(j, M)
            _fe, ge = face_x(n, r, i, j, ip, jp, jm, 1.0, 0.0)
            _fn, gn = face_y(n, r, i, j, jp, ip, im, 1.0, 0.0)
            s2 = ti.max(s2, ti.max(ge, gn))
            if h > mean[r] and is_local_max(n, r, i, j):
                peaks += 1
        ti.atomic_add(out[r, MASS], mass)
        ti.atomic_add(out[r, SUM_SQ], sq)
        ti.atomic_max(out[r, SLOPE2], ti.cast(s2, ti.f64))
        ti.atomic_add(out[r, PEAKS], ti.cast(peaks, ti.f64))
        ti.atomic_add(out[r, NONFINITE], ti.cast(bad, ti.f64))
        ti.atomic_min(out[r, MIN], ti.cast(lo, ti.f64))
        ti.atomic_max(out[r, MAX], ti.cast(hi, ti.f64))
