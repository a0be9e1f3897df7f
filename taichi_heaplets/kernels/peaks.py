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
         search of square rings it replaces grew as d^2). Where the relaxation runs on
         lanes (CPUs), the same two passes run on its lifted buffers, a lane a stripe of
         rows (``nearest_on_lanes``): the same n_T in a third to a half of the time
         (docs/PERFORMANCE.md, "n_T on lanes").
window   the largest n in the square of half-width r around the site.
ascent   each site points to its highest strictly higher neighbour (ties: the first in
         row-major neighbour order); pointer jumping p <- p[p] gives every site its top.
Loops over sites take a row per loop index on CPUs and a site on GPUs
(``lattice.each_site``), the column scan a block of columns (``lattice.column_block``);
``layout`` (kernels.lattice) says whether a loop runs on the thread pool.
"""
import taichi as ti

from .lattice import (ARR3, NEIGHBOURS, any_higher, column, down, each_column_block, each_row, each_row_or_site,
                      each_site, is_local_max, lanes_of, lift, rotate, rows_at, up, wrap)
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
def column_gaps(r, j0, width: ti.template(), n: ti.template(), peak: ti.template(), gap: ti.template(),
                gtop: ti.template()):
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
    each_column_block(R, M, layout, column_spread, column_gaps, (n, peak, gap, gtop))
    each_site(R, N, M, layout, row_spread, nearest_site, (n, gap, gtop, nT))


# ---------------------------------------------------------------- "nearest" on lanes
# The field lifted as the relaxation lifts it (lattice.lanes_of: lane k of row h of a
# stripe array holds row k H + h, H = N / W): the marks of the maxima and the row search
# then work on W rows at once, and each column's gaps run down and up every stripe at
# once and are settled across the stripes by a scan over the W lanes of each column.
# The gaps are kept as reals (whole numbers below 2^17, exact in float32), in the
# relaxation's own lifted buffers, which a tap leaves free.

@ti.func
def _better(g, t, cg, ct):
    """Whether a candidate (gap cg, height ct) beats (g, t): nearer, or as near and higher
    (NO_PEAK: none)."""
    return (cg != NO_PEAK) & ((cg < g) | ((cg == g) & (ct > t)))


@ti.func
def _keep(gap: ti.template(), top: ti.template(), r, h, j, cg, ct):
    """The better of (gap, top) at (r, h, j) and the candidate (cg, ct)."""
    g = gap[r, h, j]
    t = top[r, h, j]
    take = _better(g, t, cg, ct)
    gap[r, h, j] = ti.select(take, cg, g)
    top[r, h, j] = ti.select(take, ct, t)


@ti.func
def _next(g, by):
    """A gap one or more rows on (``by``), NO_PEAK staying NO_PEAK."""
    return ti.select(g != NO_PEAK, g + by, ti.zero(g) + NO_PEAK)


@ti.func
def _mark_lifted(r, h, top: ti.template(), gap: ti.template(), edge: ti.template()):
    M = top.shape[2]
    um, cm, dm = column(top, r, h, M - 1, edge)
    u0, c0, d0 = column(top, r, h, 0, edge)
    for j in range(M):
        u1, c1, d1 = column(top, r, h, up(j, M), edge)
        higher = any_higher(c0, um, u0, u1, cm, c1, dm, d0, d1)
        gap[r, h, j] = ti.select(higher, ti.zero(c0) + NO_PEAK, ti.zero(c0))
        um, cm, dm = u0, c0, d0
        u0, c0, d0 = u1, c1, d1


@ti.func
def mark_lifted_row(r, h, top: ti.template(), gap: ti.template()):
    """Gap 0 at the local maxima of lifted row h (the comparisons of ``is_local_max``),
    NO_PEAK elsewhere; a stripe's first and last rows take their neighbour rows from the
    lane beside (one loop for every row: a second one for the inner rows, as the sweeps
    have, compiled 0.1 s longer for no gain measurable in n_T)."""
    _mark_lifted(r, h, top, gap, True)


@ti.func
def _rotate_to(v, down, by: ti.template(), W: ti.template()):
    """v's lanes moved ``by`` lanes back (lane k takes lane k - by) going ``down``, ``by``
    on going up (``lattice.rotate``), the direction known at run time."""
    return ti.select(down, rotate(v, -by, W), rotate(v, by, W))


@ti.func
def _settle(r, j, down, gap: ti.template(), top: ti.template()):
    """Column j across the stripes: each lane's input from the stripe beside (``down``: the
    stripe above, whose last row's best reaches this stripe's row h at h + 1 rows; else
    the stripe below, whose first row's best reaches row h at H - h rows). The best of
    each stripe's edge row, e_k, becomes out_k = best(e_k, out_{k -+ 1} + H), the best of
    e_{k -+ m} + m H over m = 0 ... W - 1: by doubling, each step taking the best of a
    lane and the lane 2^s further (plus 2^s H), for m < 2^(s + 1) (log2 W steps; m past
    W - 1 adds N, never better). Returns (gap, height) of each lane's input, out_{k -+ 1}."""
    W = ti.static(lanes_of(gap))
    H = gap.shape[1]
    edge = H - 1 if down else 0
    og = gap[r, edge, j]
    ot = top[r, edge, j]
    for s in ti.static(range(max(1, (W - 1).bit_length()))):
        cg = _next(_rotate_to(og, down, 2 ** s, W), H * 2 ** s)
        ct = _rotate_to(ot, down, 2 ** s, W)
        take = _better(og, ot, cg, ct)
        og = ti.select(take, cg, og)
        ot = ti.select(take, ct, ot)
    return _rotate_to(og, down, 1, W), _rotate_to(ot, down, 1, W)


@ti.func
def column_gaps_lifted(r, j0, width: ti.template(), gap: ti.template(), top: ti.template()):
    """``column_gaps`` for columns j0 ... j0 + width - 1 of the lifted gaps: each site's
    best (gap, height) of the maxima of its column, down every stripe at once from the
    row above, then across the stripes (``_settle``); then the same upwards (one code
    path for both directions: two took 0.06 s longer to load in each new process)."""
    H = gap.shape[1]
    j1 = ti.min(j0 + width, gap.shape[2])
    for d in range(2):
        down = d == 0
        for q in range(1, H):                       # within the stripes
            h = q if down else H - 1 - q
            h_from = h - 1 if down else h + 1
            for j in range(j0, j1):
                _keep(gap, top, r, h, j, _next(gap[r, h_from, j], 1), top[r, h_from, j])
        for j in range(j0, j1):                     # from the stripe beside
            ig, it = _settle(r, j, down, gap, top)
            for h in range(H):
                _keep(gap, top, r, h, j, _next(ig, h + 1 if down else H - h), it)


@ti.func
def search_lifted_row(r, h, n: ti.template(), gap: ti.template(), top: ti.template(), nT: ti.template()):
    """``nearest_site`` for lifted row h, W rows at once: columns |dx| = 0, 1, ... until
    dx^2 alone exceeds every lane's best; n_T into the plain nT."""
    W = ti.static(lanes_of(gap))
    H, M = gap.shape[1], gap.shape[2]
    for j in range(M):
        best_d2 = ti.Vector([2 ** 31 - 1] * W)
        best_h = top[r, h, j]       # replaced by the first candidate: every row meets a maximum
        for k in range(M // 2 + 1):
            most = best_d2[0]
            for q in ti.static(range(1, W)):
                most = ti.max(most, best_d2[q])
            if k * k > most:
                break
            for side in ti.static((1, -1)):
                b = wrap(j + side * k, M)
                g = gap[r, h, b]
                gi = ti.Vector([ti.cast(g[q], ti.i32) for q in ti.static(range(W))])   # (no vector casts)
                d2 = k * k + gi * gi
                t = top[r, h, b]
                take = (g != NO_PEAK) & ((d2 < best_d2) | ((d2 == best_d2) & (t > best_h)))
                best_d2 = ti.select(take, d2, best_d2)
                best_h = ti.select(take, t, best_h)
        for q in ti.static(range(W)):
            i = q * H + h
            nT[r, i, j] = ti.max(best_h[q], n[r, i, j])


@prepared
@ti.kernel
def nearest_on_lanes(n: ARR3, top: ARR3, gap: ARR3, nT: ARR3, layout: ti.template(), row_spread: ti.i32,
                     column_spread: ti.i32):
    """The rule "nearest" as ``nearest``, on lifted buffers ``top`` and ``gap`` (R, N / W,
    M) of W lanes (the relaxation's): n lifted into top, the maxima marked, each column's
    gaps, then n_T along the rows into nT. ``row_spread`` is for the N / W lifted rows."""
    R, H, M = top.shape[0], top.shape[1], top.shape[2]
    lift(n, top, layout)
    each_row(R, H, layout, row_spread, mark_lifted_row, (top, gap))
    each_column_block(R, M, layout, column_spread, column_gaps_lifted, (gap, top))
    each_row(R, H, layout, row_spread, search_lifted_row, (n, gap, top, nT))


@ti.func
def window_site(r, i, j, n: ti.template(), nT: ti.template(), radius):
    N, M = n.shape[1], n.shape[2]
    ri, rj = ti.min(radius, N // 2), ti.min(radius, M // 2)     # a wider window wraps onto itself
    h = n[r, i, j]
    for di in range(-ri, ri + 1):
        for dj in range(-rj, rj + 1):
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
