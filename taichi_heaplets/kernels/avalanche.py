"""The relaxation dn/dt = -div J, J = -eta (beta |grad n|^2 - 1) grad n where
|grad n| > s_c (the paper's Eq. J, ``current``), as a conservative face-flux stencil,
double-buffered.

Faces. Fluxes live on the faces between two sites. The gradient on a face is the
normal difference plus the transverse gradient averaged over the face's two sites
(without it heaps relax into diamonds). Each site gathers its four faces; a face
computed from either side is the same expression on the same values, so no atomics
are needed and mass is conserved to round-off.

Step. eta*dt = c / (4 max(3 beta s^2 - 1, 2)) with s the steepest face of the
previous iteration's field (of the field itself on the first iteration). Each face
also caps its own weight w dt = eta (beta g^2 - 1) dt at 1/4, so every update is a
convex combination of a site and its neighbours: n stays >= 0 and the maximum never
rises even if slopes steepened since s was measured. With c <= 3 the cap never
binds unless they did, in exact arithmetic; in float32 a face far above s_c at c = 3
rounds to it, and a checkerboard of such faces then alternates undamped. eta only
sets the time unit: the kernels step by eta*dt, and each replica's relaxation time
in units where eta = 1 (the sum of its eta*dt) is kept in ``elapsed``.

Stop. An iteration reads n_t, writes n_{t+1} and measures the steepest face of n_t
on the way. A replica whose n_t has no face steeper than s_c + tolerance is relaxed:
n_t is its result and the replica is skipped from then on, so when it stops does not
depend on how many iterations are fused into one launch or on the other replicas of
a batch. A launch returns how many replicas are still running; the host reads nothing
else between launches.

Per-replica state. What a relaxation keeps per replica travels as one bundle of three
arrays (``launch.Replicas``): ``reals`` (R, NREALS) in the field's dtype, columns
S2NOW (the steepest face g^2 of the sweep under way), STEEPEST (that of the last field
swept, at the start of the field itself: the super steps plan the next from it), STEP
(eta*dt of the next sweep) and the super steps' TAU, LOW and three WEIGHTS; ``counts`` (R, NCOUNTS)
int32, columns DONE, ITERS, WHERE (the buffer holding the latest field, 0: a, 1: b)
and the super steps' STAGES, ROW, STAGE, FALLBACK, START; ``elapsed`` (R,) float64.

Loops (``layout``, see kernels.lattice). Every row is walked with a sliding window of
three columns, so each site loads three values and computes three faces (its face to the
row before as well), except on GPUs (``SITES``), where a thread takes one site and
computes its four faces. Where a replica's rows are walked in order on one thread
(``walk_rows``), a row takes its faces to the row before from the row before, which
computed them as its own (a row of them carried in ``carry``): two faces a site.
``relax_block`` runs K sweeps, each a loop of its own (``ROWS``: a row per thread;
``SITES``). ``relax_in_thread`` runs each replica's iterations on one thread, all
replicas on the launching thread (``SERIAL``) or a replica per thread (``REPLICAS``),
so the thread pool is dispatched once per launch instead of once per sweep. All give
the same field bit for bit. The per-replica bookkeeping between sweeps runs serially
on CPUs: as a parallel loop it would cost a thread-pool dispatch per iteration.

Lanes. Taichi's CPU code is scalar unless it computes on vectors, so on CPUs the
relaxation runs on a lifted copy of the field: with W lanes dividing the N rows into
W stripes of H = N / W rows, element (r, h, j) of the lifted array is a vector whose
lane k holds site (k H + h, j) (``lift``, ``unlift``). Walking row h of the lifted
array walks row h of every stripe at once with the very same scalar expressions, one
lane each; only the first and last row of a stripe find a neighbour row in the next
stripe, which is the lane beside (``lattice.rotate``). Each lane computes exactly what the
plain walk computes for its site, so the field is the same bit for bit (fast-math is
off). What the lanes and the other choices here gain: docs/PERFORMANCE.md.
"""
import taichi as ti

from .lattice import (ARR1, ARR2, ARR3, LAYOUT_NAMES, REPLICAS, ROWS, SERIAL, SITES, column, copy_2d,  # noqa: F401
                      down, each_row_or_site, lanes_of, lift, loop_chunks, rows_at, spread_out, up)
from .prepared import prepared

#: columns of the per-replica ``reals`` (module docstring); WEIGHTS takes three
S2NOW, STEEPEST, STEP, TAU, LOW, WEIGHTS = range(6)
NREALS = WEIGHTS + 3
#: columns of the per-replica ``counts``
DONE, ITERS, WHERE, STAGES, ROW, STAGE, FALLBACK, START = range(8)
NCOUNTS = 8


@ti.func
def larger(a, b):
    """max(a, b) as a compare and select: ti.max lowers to LLVM's maxnum, whose NaN rules
    cost several instructions on x86 without fast-math (the same values; a NaN b gives
    a, as maxnum does)."""
    return ti.select(b > a, b, a)


@ti.func
def current(gn, g2, beta, sc2, c):
    """The current of the paper's Eq. J across one face times the step, c = eta*dt:
    J dt = c (beta g^2 - 1) gn where g^2 > s_c^2, else 0, from the face's normal
    difference gn and squared gradient g^2; the weight c (beta g^2 - 1) capped at 1/4
    (module docstring). The one place of Eq. J: every stencil (explicit, super steps, on lanes
    or not) takes its fluxes from here."""
    x = c * (beta * g2 - 1.0)
    # selects, not branches: both sides are cheap and the loop stays branch-free
    return ti.select(g2 > sc2, ti.select(x < 0.25, x, 0.25) * gn, 0.0)


@ti.func
def face(gn, ta, tb, beta, sc2, c):
    """The flux-times-step of one face (``current``), from its normal difference gn and
    the two central transverse differences ta, tb of its sites; and g^2."""
    gt = 0.25 * (ta + tb)
    g2 = gn * gn + gt * gt
    return current(gn, g2, beta, sc2, c), g2


@ti.func
def site_slope2(n: ti.template(), r, i, j, beta, sc2):
    """The larger g^2 of the site's east (i+1) and north (j+1) faces: each face once."""
    N = n.shape[1]
    M = n.shape[2]
    ip = up(i, N)
    im = down(i, N)
    jp = up(j, M)
    jm = down(j, M)
    return window_slope2(n[r, im, j], n[r, i, j], n[r, ip, j], n[r, i, jm], n[r, ip, jm], n[r, im, jp], n[r, i, jp],
                         n[r, ip, jp], beta, sc2)


@ti.func
def window_slope2(u0, c0, d0, cm, dm, u1, c1, d1, beta, sc2):
    """``site_slope2`` from the site's window: rows u (i-1), c (i), d (i+1) of columns
    m (j-1), 0 (j), 1 (j+1), as the row loops that slide one along a row hold it."""
    _fx, gx = face(d0 - c0, c1 - cm, d1 - dm, beta, sc2, 0.0)
    _fy, gy = face(c1 - c0, d0 - u0, d1 - u1, beta, sc2, 0.0)
    return larger(gx, gy)


@ti.func
def store(dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(), r, i, j, h, d,
          compensated: ti.template()):
    """dst = h + d; compensated: Fast2Sum, carrying what the sum loses to rounding."""
    if ti.static(compensated):
        y = lo_src[r, i, j] + d
        s = h + y
        lo_dst[r, i, j] = y - (s - h)
        dst[r, i, j] = s
    else:
        dst[r, i, j] = h + d


def _increment(mix) -> bool:
    """Whether ``mix`` is a first stage's, ("increment",) or ("increment", copy, counts)
    (``put``)."""
    return len(mix) in (1, 3) and isinstance(mix[0], str)


@ti.func
def weights(r, mix: ti.template()):
    """The replica's stage weights (w0, w1, w2) of a later stage of kernels.rkl (``put``),
    read once per row: inside the row's loop every read of ``reals`` is a load of its own."""
    w = ti.Vector([0.0, 0.0, 0.0])
    if ti.static(len(mix) >= 5):
        for q in ti.static(range(3)):
            w[q] = mix[4][r, WEIGHTS + q]
    return w


@ti.func
def put(dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(), r, i, j, h, b, d,
        compensated: ti.template(), mix: ti.template(), w):
    """``store``, or a stage of kernels.rkl: ``mix`` = ("increment",) writes dst = d, and
    ("increment", copy, counts) copy = d as well where the replica's super step has more
    than one stage (counts[r, STAGES]);
    ``mix`` = (base, src, older, first, reals) writes dst = ((w0 src + w1 older) + w2 first) + d
    (w: the replica's WEIGHTS in ``reals``; the stencil then reads base + src, see ``load``).
    older is read at the site only, so dst may be older itself. Returns, for a stage, the
    field that its increment would make, b + dst with b the field at the site (``load``; for the first
    stage b = h, its src being the field itself), whose least value decides whether the
    super step may be added (kernels.rkl.refused); for ``store``, h."""
    v = h
    if ti.static(_increment(mix)):
        dst[r, i, j] = d
        if ti.static(len(mix) == 3):
            if mix[2][r, STAGES] > 1:
                mix[1][r, i, j] = d
        v = h + d
    elif ti.static(len(mix) >= 5):
        inc = w[0] * mix[1][r, i, j] + w[1] * mix[2][r, i, j]
        g = w[2]
        if g != 0.0:            # RKL1 stages (g = 0) need not read first at all
            inc = inc + g * mix[3][r, i, j]
        inc = inc + d
        dst[r, i, j] = inc
        v = b + inc
    else:
        store(dst, lo_src, lo_dst, r, i, j, h, d, compensated)
    return v


@ti.func
def load(src: ti.template(), r, i, j, edge: ti.template(), mix: ti.template()):
    """``column`` of src, or of base + src for a later stage of kernels.rkl (see ``put``);
    and the field at (i, j): src's value there, or base's for a later stage."""
    u, c, d = column(src, r, i, j, edge)
    b = c
    if ti.static(len(mix) >= 5):
        bu, bc, bd = column(mix[0], r, i, j, edge)
        b = bc
        u, c, d = bu + u, bc + c, bd + d
    return u, c, d, b


@ti.func
def value(src: ti.template(), r, i, j, mix: ti.template()):
    """src[r, i, j], or base + src for a later stage of kernels.rkl (see ``put``)."""
    v = src[r, i, j]
    if ti.static(len(mix) >= 5):
        v = mix[0][r, i, j] + v
    return v


@ti.func
def walk_row(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(), r, i, c,
             beta, sc2, compensated: ti.template(), edge: ti.template(), mix: ti.template(),
             carry: ti.template()):
    """Row i of replica r, src -> dst, with a sliding window of three columns; returns
    the steepest face g^2 of src met on the way and, for a stage of kernels.rkl (``mix``),
    the least value of the field its increment would make, if below 0 (else 0; ``put``).
    On a lifted array (``lanes_of``) the row is a row of every stripe at once, one lane
    each."""
    M = src.shape[2]
    # columns j-1 (m), j (0), j+1 (1) of rows i-1 (u), i (c), i+1 (d)
    um, cm, dm, _bm = load(src, r, i, M - 1, edge, mix)
    u0, c0, d0, b0 = load(src, r, i, 0, edge, mix)
    fs, _gs = face(c0 - cm, dm - um, d0 - u0, beta, sc2, c)   # the face (j-1, j) for j = 0
    local = ti.zero(c0)
    low = ti.zero(c0)
    w = weights(r, mix)
    for j in range(M):
        u1, c1, d1, b1 = load(src, r, i, up(j, M), edge, mix)
        fe, ge = face(d0 - c0, c1 - cm, d1 - dm, beta, sc2, c)
        fw = ti.zero(fe)
        if ti.static(len(carry)):       # the face (i-1, i): row i-1's (i, i+1) face, carried
            fw = carry[0][r, j]
            carry[0][r, j] = fe
        else:
            fw, _gw = face(c0 - u0, u1 - um, c1 - cm, beta, sc2, c)
        fn, gn = face(c1 - c0, d0 - u0, d1 - u1, beta, sc2, c)
        v = put(dst, lo_src, lo_dst, r, i, j, c0, b0, (fe - fw) + (fn - fs), compensated, mix, w)
        local = larger(local, larger(ge, gn))
        if ti.static(len(mix) > 0):
            low = smaller(low, v)
        um, cm, dm = u0, c0, d0
        u0, c0, d0, b0 = u1, c1, d1, b1
        fs = fn
    W = ti.static(lanes_of(src))
    return across(local, larger, W), across(low, smaller, W)


@ti.func
def smaller(a, b):
    """min(a, b) as a compare and select (see ``larger``)."""
    return ti.select(b < a, b, a)


@ti.func
def across(v, pick: ti.template(), lanes: ti.template()):
    """The lanes of v reduced by ``pick`` (``larger``, ``smaller``); v itself where there
    are none (lanes = 0)."""
    out = 0.0
    if ti.static(lanes):
        out = v[0]
        for k in ti.static(range(1, lanes)):
            out = pick(out, v[k])
    else:
        out = v
    return out


@ti.func
def walk(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(), r, i, c,
         beta, sc2, compensated: ti.template(), mix: ti.template(), carry: ti.template()):
    """``walk_row``; on a lifted array, the stripes' first and last rows (whose neighbours
    lie in other lanes) take the general path, every other row the plain one. ``carry``:
    () or (the carried row of faces,) (``walk_rows``)."""
    steepest = 0.0
    low = 0.0
    if ti.static(lanes_of(src)):
        if i == 0 or i == src.shape[1] - 1:
            steepest, low = walk_row(src, dst, lo_src, lo_dst, r, i, c, beta, sc2, compensated, True, mix, carry)
        else:
            steepest, low = walk_row(src, dst, lo_src, lo_dst, r, i, c, beta, sc2, compensated, False, mix, carry)
    else:
        steepest, low = walk_row(src, dst, lo_src, lo_dst, r, i, c, beta, sc2, compensated, False, mix, carry)
    return steepest, low


@ti.func
def first_faces(src: ti.template(), carry: ti.template(), r, c, beta, sc2, mix: ti.template()):
    """The faces (-1, 0) of row 0 of replica r into ``carry`` (R, M): what ``walk_rows``
    reads as row 0's faces to the row before, with ``walk_row``'s expression."""
    M = src.shape[2]
    edge = ti.static(lanes_of(src) > 0)     # row 0's neighbour row on lanes: the lane beside
    um, cm, _dm, _bm = load(src, r, 0, M - 1, edge, mix)
    u0, c0, _d0, _b0 = load(src, r, 0, 0, edge, mix)
    for j in range(M):
        u1, c1, _d1, _b1 = load(src, r, 0, up(j, M), edge, mix)
        fw, _gw = face(c0 - u0, u1 - um, c1 - cm, beta, sc2, c)
        carry[r, j] = fw
        um, cm = u0, c0
        u0, c0 = u1, c1


@ti.func
def walk_rows(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
              carry: ti.template(), r, c, beta, sc2, compensated: ti.template(), mix: ti.template()):
    """``walk`` of every row of replica r in order, on the calling thread, each row's faces
    to the row before carried from that row (``carry``, (R, M)): two faces a site computed
    instead of three, the same values bit for bit (a face is one expression from either
    side). Returns the steepest face g^2 and the least value (``walk_row``)."""
    steepest = 0.0
    low = 0.0
    first_faces(src, carry, r, c, beta, sc2, mix)
    for i in range(src.shape[1]):
        s, lw = walk(src, dst, lo_src, lo_dst, r, i, c, beta, sc2, compensated, mix, (carry,))
        steepest = larger(steepest, s)
        low = smaller(low, lw)
    return steepest, low


@ti.func
def sweep_row(r, i, src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
              reals: ti.template(), counts: ti.template(), beta, sc2, compensated: ti.template(), mix: ti.template()):
    """Row i of replica r, unless the replica is relaxed (``walk``); a stage of
    kernels.rkl also takes its least value into LOW."""
    if counts[r, DONE] == 0:
        steepest, low = walk(src, dst, lo_src, lo_dst, r, i, reals[r, STEP], beta, sc2, compensated, mix, ())
        ti.atomic_max(reals[r, S2NOW], steepest)
        if ti.static(len(mix) > 0):
            if low < 0.0:
                ti.atomic_min(reals[r, LOW], low)


@ti.func
def sweep_site(r, i, j, src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
               reals: ti.template(), counts: ti.template(), beta, sc2, compensated: ti.template(),
               mix: ti.template()):
    """Site (i, j) of replica r, unless the replica is relaxed: its four faces (``SITES``)."""
    if counts[r, DONE] == 0:
        N, M = src.shape[1], src.shape[2]
        c = reals[r, STEP]
        ip = up(i, N)
        im = down(i, N)
        jp = up(j, M)
        jm = down(j, M)
        h = value(src, r, i, j, mix)
        e, w, n, s = value(src, r, ip, j, mix), value(src, r, im, j, mix), value(src, r, i, jp, mix), \
            value(src, r, i, jm, mix)
        ne, se, nw, sw = value(src, r, ip, jp, mix), value(src, r, ip, jm, mix), value(src, r, im, jp, mix), \
            value(src, r, im, jm, mix)
        fe, ge = face(e - h, n - s, ne - se, beta, sc2, c)
        fw, _gw = face(h - w, nw - sw, n - s, beta, sc2, c)
        fn, gn = face(n - h, e - w, ne - nw, beta, sc2, c)
        fs, _gs = face(h - s, se - sw, e - w, beta, sc2, c)
        b = h
        if ti.static(len(mix) >= 5):
            b = mix[0][r, i, j]
        v = put(dst, lo_src, lo_dst, r, i, j, h, b, (fe - fw) + (fn - fs), compensated, mix, weights(r, mix))
        ti.atomic_max(reals[r, S2NOW], larger(ge, gn))
        if ti.static(len(mix) > 0):
            if v < 0.0:
                ti.atomic_min(reals[r, LOW], v)


@ti.func
def sweep(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
          reals: ti.template(), counts: ti.template(), layout: ti.template(), spread, beta, sc2,
          compensated: ti.template(), mix: ti.template()):
    """One iteration src -> dst for every replica not yet relaxed; the steepest face of
    src goes into S2NOW. ``mix``: () for an explicit step, else a stage of kernels.rkl
    (see ``put``)."""
    each_row_or_site(src.shape[0], src.shape[1], src.shape[2], layout, spread, sweep_row, sweep_site,
                     (src, dst, lo_src, lo_dst, reals, counts, beta, sc2, compensated, mix))


@ti.func
def step_factor(s2, beta, safety):
    """eta*dt = c / (4 max(3 beta s^2 - 1, 2))."""
    return safety / (4.0 * ti.max(3.0 * beta * s2 - 1.0, 2.0))


@ti.func
def bookkeeping(reals: ti.template(), counts: ti.template(), elapsed: ti.template(), parity: ti.template(),
                layout: ti.template(), beta, thr2, safety):
    """Per replica after a sweep of src (buffer ``parity``): relaxed? then src is the
    result; else count the iteration and set the next step from src's steepest face."""
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(reals.shape[0]):
        account(reals, counts, elapsed, parity, r, beta, thr2, safety)


@ti.func
def account(reals: ti.template(), counts: ti.template(), elapsed: ti.template(), parity, r, beta, thr2, safety):
    """The bookkeeping of replica r: an iteration that counts adds its eta*dt to ``elapsed``."""
    if counts[r, DONE] == 0:
        s2 = reals[r, S2NOW]
        if s2 <= thr2:
            counts[r, DONE] = 1
            counts[r, WHERE] = parity
        else:
            counts[r, ITERS] += 1
            elapsed[r] += ti.cast(reals[r, STEP], ti.f64)
            reals[r, STEP] = step_factor(s2, beta, safety)
            counts[r, WHERE] = 1 - parity
    reals[r, S2NOW] = 0.0


@ti.func
def relax_replica(src: ti.template(), dst: ti.template(), lo_src: ti.template(), lo_dst: ti.template(),
                  carry: ti.template(), reals: ti.template(), counts: ti.template(), elapsed: ti.template(), parity,
                  r, beta, sc2, thr2, safety, compensated: ti.template()):
    """One iteration of replica r alone, src -> dst, and its bookkeeping (``REPLICAS``)."""
    if counts[r, DONE] == 0:
        local, _low = walk_rows(src, dst, lo_src, lo_dst, carry, r, reals[r, STEP], beta, sc2, compensated, ())
        reals[r, S2NOW] = local
    account(reals, counts, elapsed, parity, r, beta, thr2, safety)


@ti.func
def steepest_row(r, i, n: ti.template(), reals: ti.template(), beta, sc2):
    """The steepest face g^2 of row i of replica r into S2NOW: ``site_slope2`` of each
    site, with a sliding window of three columns (three loads a site)."""
    N, M = n.shape[1], n.shape[2]
    a, b = down(i, N), up(i, N)
    _um, cm, dm = rows_at(n, r, a, i, b, M - 1)
    u0, c0, d0 = rows_at(n, r, a, i, b, 0)
    local = 0.0
    for j in range(M):
        u1, c1, d1 = rows_at(n, r, a, i, b, up(j, M))
        local = larger(local, window_slope2(u0, c0, d0, cm, dm, u1, c1, d1, beta, sc2))
        cm, dm = c0, d0
        u0, c0, d0 = u1, c1, d1
    ti.atomic_max(reals[r, S2NOW], local)


@ti.func
def steepest_site(r, i, j, n: ti.template(), reals: ti.template(), beta, sc2):
    """The steepest face g^2 of site (i, j) of replica r into S2NOW."""
    ti.atomic_max(reals[r, S2NOW], site_slope2(n, r, i, j, beta, sc2))


@prepared
@ti.kernel
def start(n: ARR3, a: ARR3, lo_a: ARR3, reals: ARR2, counts: ARR2, elapsed: ARR1, layout: ti.template(),
          spread: ti.i32, beta: float, sc2: float, safety: float, lifted: ti.template(),
          compensated: ti.template()):
    """Before the first iteration, in one launch: n's own steepest face g^2 into STEEPEST
    and the step from it; nothing relaxed, counted or elapsed yet; ``lifted``: n into
    the lanes of a (``lift``); ``compensated``: the rounding remainders lo_a cleared."""
    R, N, M = n.shape[0], n.shape[1], n.shape[2]
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        reals[r, S2NOW] = 0.0
        counts[r, DONE] = 0
        counts[r, ITERS] = 0
        counts[r, WHERE] = 0
        elapsed[r] = 0.0
    each_row_or_site(R, N, M, layout, spread, steepest_row, steepest_site, (n, reals, beta, sc2))
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        reals[r, STEEPEST] = reals[r, S2NOW]
        reals[r, STEP] = step_factor(reals[r, S2NOW], beta, safety)
        reals[r, S2NOW] = 0.0
    if ti.static(lifted):
        lift(n, a, layout)
    if ti.static(compensated):
        clear(lo_a, layout)


@prepared
@ti.kernel
def relax_block(a: ARR3, b: ARR3, lo_a: ARR3, lo_b: ARR3, reals: ARR2, counts: ARR2, elapsed: ARR1,
                K: ti.template(), layout: ti.template(), spread: ti.i32, beta: float, sc2: float, thr2: float,
                safety: float, compensated: ti.template()) -> ti.i32:
    """K iterations in one launch, a -> b -> a -> ... (K even, to go on; odd only in the
    last launch of a relaxation), each sweep a loop of its own (layouts ``ROWS`` and
    ``SITES``). WHERE tells which buffer holds replica r's latest field (0: a, 1: b);
    ``finish`` (``unlift`` on lanes) takes it from there. Returns how many replicas are
    not relaxed yet (a scalar return is far cheaper to read than an ndarray, whose
    ``to_numpy`` is a parallel kernel of its own). ``spread``: see kernels.lattice."""
    for t in ti.static(range(K)):
        if ti.static(t % 2 == 0):
            sweep(a, b, lo_a, lo_b, reals, counts, layout, spread, beta, sc2, compensated, ())
            bookkeeping(reals, counts, elapsed, 0, layout, beta, thr2, safety)
        else:
            sweep(b, a, lo_b, lo_a, reals, counts, layout, spread, beta, sc2, compensated, ())
            bookkeeping(reals, counts, elapsed, 1, layout, beta, thr2, safety)
    return active_replicas(counts, layout)


@prepared
@ti.kernel
def relax_in_thread(a: ARR3, b: ARR3, lo_a: ARR3, lo_b: ARR3, carry: ARR2, reals: ARR2, counts: ARR2,
                    elapsed: ARR1, count: ti.i32, layout: ti.template(), spread: ti.i32, beta: float, sc2: float,
                    thr2: float, safety: float, compensated: ti.template()) -> ti.i32:
    """Up to ``count`` iterations (even, to go on) of each replica in one launch, a replica's
    iterations all on one thread, which stops as soon as its replica is relaxed (layouts
    ``SERIAL``: every replica on the launching thread, and ``REPLICAS``: one loop over
    the replicas, so the thread pool is dispatched once per launch, not once per
    sweep). The same iterations as ``relax_block``, bit for bit; returns the same."""
    ti.loop_config(parallelize=ti.static(loop_chunks(layout, replicas=True)))
    for t in range(a.shape[0] * spread):
        r = spread_out(t, spread)
        if r < 0:
            continue
        for it in range(count):     # an odd count only in the last launch: the next would start from a
            if counts[r, DONE] != 0:
                break
            if it % 2 == 0:
                relax_replica(a, b, lo_a, lo_b, carry, reals, counts, elapsed, 0, r, beta, sc2, thr2, safety,
                              compensated)
            else:
                relax_replica(b, a, lo_b, lo_a, carry, reals, counts, elapsed, 1, r, beta, sc2, thr2, safety,
                              compensated)
    return active_replicas(counts, layout)


@ti.func
def active_replicas(counts: ti.template(), layout: ti.template()):
    """How many replicas are not relaxed yet."""
    active = 0
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(counts.shape[0]):
        active += 1 - counts[r, DONE]
    return active


@prepared
@ti.kernel
def finish(a: ARR3, b: ARR3, counts: ARR2, out: ARR2, layout: ti.template()):
    """Copy the replicas whose latest field is in b (WHERE) back into a; the counts into
    ``out`` (a NumPy array), in the same launch."""
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(a.shape[0], a.shape[1], a.shape[2]):
        if counts[r, WHERE] == 1:
            a[r, i, j] = b[r, i, j]
    copy_2d(counts, out)


@ti.func
def clear(a: ti.template(), layout: ti.template()):
    """a = 0 (the rounding remainders before a relaxation)."""
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(a.shape[0], a.shape[1], a.shape[2]):
        a[r, i, j] = ti.zero(a[r, i, j])


@prepared
@ti.kernel
def unlift(a: ARR3, b: ARR3, counts: ARR2, n: ARR3, out: ARR2, layout: ti.template()):
    """``lift`` undone, from a or b as WHERE says of each replica (0: a, 1: b); the counts
    into ``out`` (a NumPy array), in the same launch."""
    W = ti.static(lanes_of(a))
    H = a.shape[1]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, h, j in ti.ndrange(a.shape[0], H, a.shape[2]):
        v = a[r, h, j]
        if counts[r, WHERE] == 1:
            v = b[r, h, j]
        for k in ti.static(range(W)):
            n[r, k * H + h, j] = v[k]
    copy_2d(counts, out)
