"""n_T, "the altitude of the nearest peak" (Eq. mass): the kernels of the peak rules of
``peak_rules.PEAK_RULES``, which launches them (the rule "none" needs none).

nearest  the height of the nearest local maximum (8-neighbour, plateaus included) by
         Euclidean distance on the torus; ties go to the higher peak; n_T >= n.
         Found exactly in two passes: each column's scan (row by row across a block
         of columns, ``column_gaps``) gives every site the vertical gap g to the
         nearest maximum in its column (and that maximum's height, the higher of two
         at the same gap), then each site looks along its row, columns at |dx| = 0,
         1, 2, ..., for the least dx^2 + g^2, stopping once dx^2 alone exceeds the
         best found. The nearest maximum in 2-D is the
         vertically nearest of its own column, so nothing nearer is missed, ties
         included. The cost per site grows with its distance d to a peak as d (the
         search of square rings it replaces grew as d^2).
window   the largest n in the square of half-width r around the site.
ascent   each site points to its highest strictly higher neighbour (ties: the first in
         row-major neighbour order); pointer jumping p <- p[p] gives every site its top.
Loops over sites take a row per loop index on CPUs and a site on GPUs
(``lattice.each_site``), the column scan a block of columns (``lattice.column_block``);
``layout`` (kernels.lattice) says whether a loop runs on the thread pool.
"""
import taichi as ti

from .lattice import (ARR3, NEIGHBOURS, any_higher, column_block, down, each_row_or_site, each_site, is_local_max,
                      loop_chunks, rows_at, spread_out, up, wrap)
from .prepared import prepared

NO_PEAK = 2 ** 15       # the gap of a column without a maximum: g^2 + dx^2 stays < 2^31 (N, M <= 2^15)


@ti.func
def mark_site(r, i, j, n: ti.template(), peak: ti.template()):
    peak[r, i, j] = ti.i8(1) if is_local_max(n, r, i, j) else ti.i8(0)


@ti.func
def mark_row(r, i, n: ti.template(), peak: ti.template()):
    """``mark_site`` along row i, with a sliding window of three columns: three loads a
    site instead of nine, the same comparisons (``lattice.any_higher``)."""
    N, M = n.shape[1], n.shape[2]
    a, b = down(i, N), up(i, N)
    um, cm, dm = rows_at(n, r, a, i, b, M - 1)
    u0, c0, d0 = rows_at(n, r, a, i, b, 0)
    for j in range(M):
        u1, c1, d1 = rows_at(n, r, a, i, b, up(j, M))
        peak[r, i, j] = ti.i8(0) if any_higher(c0, um, u0, u1, cm, c1, dm, d0, d1) else ti.i8(1)
        um, cm, dm = u0, c0, d0
        u0, c0, d0 = u1, c1, d1


@ti.func
def column_gaps(r, j0, n: ti.template(), peak: ti.template(), gap: ti.template(), gtop: ti.template(),
                width: ti.template()):
    """Each site of columns j0 ... j0 + width - 1 (a block): its gap to the nearest local
    maximum of its column (rows on a ring), and that maximum's height (the higher of the
    two at the same gap); NO_PEAK where the column has none. Row by row across the block,
    twice round the ring each way: down, each site takes the gap of the site above plus one
    (0 at a maximum), the gap to the nearest maximum at or above; then up, each takes the
    site below's plus one where that is nearer, or as near and higher. Going up, the site
    below already holds the nearer of its two, and where that is the maximum above, one
    more step is never nearer than this site's own, so each site ends with the nearer of
    the maxima above and below. A block reads its rows' contiguous stretches, and on GPUs
    (width 1) the threads of a warp read neighbouring columns."""
    N = n.shape[1]
    j1 = ti.min(j0 + width, n.shape[2])
    for s in range(2 * N):              # down: the nearest maximum at or above
        i = wrap(s, N)
        a = down(i, N)
        changed = False
        for j in range(j0, j1):
            g = NO_PEAK
            h = 0.0
            if peak[r, i, j] == 1:
                g = 0
                h = n[r, i, j]
            elif s > 0 and gap[r, a, j] != NO_PEAK:
                g = gap[r, a, j] + 1
                h = gtop[r, a, j]
            if s < N or g != gap[r, i, j] or h != gtop[r, i, j]:
                gap[r, i, j] = g
                gtop[r, i, j] = h
                changed = True
        if not changed:                 # the second time round: the rows below would not change either
            break
    for u in range(2 * N):              # up: the nearest maximum at or below, where nearer
        i = wrap(2 * N - 1 - u, N)
        b = up(i, N)
        changed = False
        for j in range(j0, j1):
            g = gap[r, b, j]
            if g != NO_PEAK:
                g += 1
                h = gtop[r, b, j]
                if g < gap[r, i, j] or (g == gap[r, i, j] and h > gtop[r, i, j]):
                    gap[r, i, j] = g
                    gtop[r, i, j] = h
                    changed = True
        if u >= N and not changed:
            break


@ti.func
def nearest_site(r, i, j, n: ti.template(), gap: ti.template(), gtop: ti.template(), nT: ti.template()):
    """n_T from the column gaps: the least dx^2 + g^2 along the row (ties: the higher)."""
    M = n.shape[2]
    best_d2 = 2 ** 31 - 1
    best_h = n[r, i, j]
    for k in range(M // 2 + 1):
        if k * k > best_d2:
            break
        for side in ti.static((1, -1)):
            b = wrap(j + side * k, M)
            g = gap[r, i, b]
            if g != NO_PEAK:
                d2 = k * k + g * g
                h = gtop[r, i, b]
                if d2 < best_d2 or (d2 == best_d2 and h > best_h):
                    best_d2 = d2
                    best_h = h
    nT[r, i, j] = ti.max(best_h, n[r, i, j])


@prepared
@ti.kernel
def nearest(n: ARR3, peak: ARR3, gap: ARR3, gtop: ARR3, nT: ARR3, layout: ti.template(), row_spread: ti.i32,
            column_spread: ti.i32):
    """The rule "nearest" in one launch: the local maxima, each column's gaps to them (a
    block of columns per loop index, ``column_spread``: see kernels.lattice), then n_T
    along the rows."""
    R, N, M = n.shape[0], n.shape[1], n.shape[2]
    each_row_or_site(R, N, M, layout, row_spread, mark_row, mark_site, (n, peak))
    W = ti.static(column_block(layout))
    B = (M + W - 1) // W
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for t in range(R * B * column_spread):
        q = spread_out(t, column_spread)
        if q >= 0:
            column_gaps(q // B, (q % B) * W, n, peak, gap, gtop, W)
    each_site(R, N, M, layout, row_spread, nearest_site, (n, gap, gtop, nT))


@ti.func
def window_site(r, i, j, n: ti.template(), nT: ti.template(), radius):
    N, M = n.shape[1], n.shape[2]
    h = n[r, i, j]
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            h = ti.max(h, n[r, wrap(i + di, N), wrap(j + dj, M)])
    nT[r, i, j] = h


@prepared
@ti.kernel
def window_max(n: ARR3, nT: ARR3, radius: ti.i32, layout: ti.template(), spread: ti.i32):
    each_site(n.shape[0], n.shape[1], n.shape[2], layout, spread, window_site, (n, nT, radius))


@ti.func
def ascent_site(r, i, j, n: ti.template(), ptr: ti.template()):
    N, M = n.shape[1], n.shape[2]
    best = i * M + j
    h = n[r, i, j]
    for di, dj in ti.static(NEIGHBOURS):
        a = wrap(i + di, N)
        b = wrap(j + dj, M)
        if n[r, a, b] > h:
            h = n[r, a, b]
            best = a * M + b
    ptr[r, i, j] = best


@prepared
@ti.kernel
def ascent_pointers(n: ARR3, ptr: ARR3, layout: ti.template(), spread: ti.i32):
    each_site(n.shape[0], n.shape[1], n.shape[2], layout, spread, ascent_site, (n, ptr))


@ti.func
def jump_site(r, i, j, src: ti.template(), dst: ti.template()):
    M = src.shape[2]
    p = src[r, i, j]
    dst[r, i, j] = src[r, p // M, p % M]


@prepared
@ti.kernel
def jump_pointers(src: ARR3, dst: ARR3, layout: ti.template(), spread: ti.i32):
    each_site(src.shape[0], src.shape[1], src.shape[2], layout, spread, jump_site, (src, dst))


@ti.func
def gather_site(r, i, j, n: ti.template(), ptr: ti.template(), nT: ti.template()):
    M = n.shape[2]
    p = ptr[r, i, j]
    nT[r, i, j] = n[r, p // M, p % M]


@prepared
@ti.kernel
def gather_by_pointer(n: ARR3, ptr: ARR3, nT: ARR3, layout: ti.template(), spread: ti.i32):
    each_site(n.shape[0], n.shape[1], n.shape[2], layout, spread, gather_site, (n, ptr, nT))
