"""Small lattice helpers shared by the kernels: array types, loop layouts and the one
loop over rows or sites, periodic neighbours, local maxima, a NaN-proof finiteness test.

Loop layouts (every kernel takes one as ``layout``; ``kernels.launch`` picks them):
``SITES`` (GPUs) gives each thread one site; ``ROWS`` (CPUs) gives each thread a whole
row; ``SERIAL`` (CPUs, small lattices) runs every loop on the launching thread;
``REPLICAS`` (CPUs, batches of small lattices) is ``ROWS`` except in the relaxation,
where each thread takes whole replicas through all the iterations of a launch. On a
CPU each parallel loop is a dispatch to Taichi's thread pool, which costs about as much
as a whole relaxation iteration of a small lattice, so loops over replicas run
serially on CPUs in every layout, and small lattices run serially throughout. All
layouts give the same results bit for bit. ``each_row_or_site`` is the loop of every
stencil, scatter and reduction kernel: a row per loop index on CPUs, a site per thread
on GPUs.

Chunks and spread. Taichi 1.7 cuts a parallel CPU loop into as many chunks as the
loop's ``parallelize`` (default: the threads), each of at least 512 indices, which the
pool's threads take in turn: a loop over 256 rows (or 10 replicas) would run on one
thread. CPU loops are therefore cut into ``CHUNKS_PER_THREAD`` chunks per thread (a
thread that wakes late, which on a virtual machine can take milliseconds, then still
finds work), the relaxation's loop over replicas into one chunk per thread, and the
loops over rows or replicas run over ``spread`` indices per row (replica), only the
first of which does the work (``spread_out``, ``spread_row``). The timings behind these
choices: docs/PERFORMANCE.md.
"""
import taichi as ti

from .. import backend as _backend
from .prepared import prepared

SITES, ROWS, SERIAL, REPLICAS = 0, 1, 2, 3
LAYOUT_NAMES = {SITES: "sites", ROWS: "rows", SERIAL: "serial", REPLICAS: "replicas"}

CHUNKS_PER_THREAD = 4
TAICHI_MIN_CHUNK = 512      # loop indices per chunk, at least (seen in Taichi 1.7's generated code)


def loop_chunks(layout: int, replicas: bool = False):
    """The ``parallelize`` of a loop in this layout (``replicas``: the relaxation's loop
    over replicas), read when a kernel compiles: 1 (on the launching thread) for SERIAL,
    None (Taichi's default) for GPUs."""
    if layout == SERIAL:
        return 1
    if layout == SITES:
        return None
    return (1 if replicas and layout == REPLICAS else CHUNKS_PER_THREAD) * _backend.current().cpu_threads


#: columns per loop index of the loops that walk down columns (the peak search's column
#: scan) on CPUs, where a block walks its rows' contiguous stretches; one on GPUs, where
#: the threads of a warp take neighbouring columns
COLUMN_BLOCK = 64


def column_block(layout: int) -> int:
    """The columns per loop index of a column loop in this layout (``COLUMN_BLOCK``)."""
    return 1 if layout == SITES else COLUMN_BLOCK


def column_blocks(layout: int, columns: int) -> int:
    """How many blocks of ``column_block(layout)`` columns a lattice's columns make."""
    return -(-columns // column_block(layout))


def spread(layout: int, units: int, replicas: bool = False) -> int:
    """Loop indices per row or replica so that a CPU loop over ``units`` of them is cut
    into ``loop_chunks(layout, replicas)`` chunks."""
    chunks = loop_chunks(layout, replicas)
    if chunks is None or chunks == 1:
        return 1
    return max(1, -(-TAICHI_MIN_CHUNK * chunks // units))

# Kernels take Taichi ndarrays: compiled once per dtype, whatever the lattice size, so
# a new Simulation does not recompile its kernels.
ARR1 = ti.types.ndarray(ndim=1)
ARR2 = ti.types.ndarray(ndim=2)
ARR3 = ti.types.ndarray(ndim=3)

NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@prepared
@ti.kernel
def copy_out_1d(src: ARR1, dst: ARR1):
    """src -> dst (a NumPy array of the same shape) on the launching thread: for arrays
    of a few values per replica, where ``to_numpy`` would cost a thread-pool dispatch."""
    ti.loop_config(serialize=True)
    for i in range(src.shape[0]):
        dst[i] = src[i]


@prepared
@ti.kernel
def copy_out_2d(src: ARR2, dst: ARR2):
    """As ``copy_out_1d``, for (replicas, columns) arrays."""
    copy_2d(src, dst)


@ti.func
def copy_2d(src: ti.template(), dst: ti.template()):
    """src -> dst, (replicas, columns) arrays, on one thread: ``copy_out_2d``'s loop, also
    run at the end of a kernel that runs anyway (the relaxation's last launch)."""
    ti.loop_config(serialize=True)
    for i, j in ti.ndrange(src.shape[0], src.shape[1]):
        dst[i, j] = src[i, j]


@ti.func
def spread_out(t, spread):
    """The unit (row or replica) of loop index t when each has ``spread`` indices, or -1
    for the indices that only pad the loop."""
    return t // spread if t % spread == 0 else -1


@ti.func
def spread_row(t, spread, N):
    """(replica, row) of loop index t over R * N rows of ``spread`` indices each;
    replica -1 for the indices that only pad the loop."""
    q = spread_out(t, spread)
    r, i = -1, 0
    if q >= 0:
        r, i = q // N, q % N
    return r, i


@ti.func
def each_row(R, N, layout: ti.template(), spread, row: ti.template(), args: ti.template()):
    """``row(r, i, *args)`` for every row i of every replica r: one loop of ``spread``
    indices per row, cut into ``loop_chunks(layout)`` chunks (a row per thread on CPUs)."""
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for t in range(R * N * spread):
        r, i = spread_row(t, spread, N)
        if r >= 0:
            row(r, i, *args)


@ti.func
def each_column_block(R, M, layout: ti.template(), spread, block: ti.template(), args: ti.template()):
    """``block(r, j0, width, *args)`` for every block of ``width`` = ``column_block(layout)``
    columns j0 ... j0 + width - 1 (the last one may be short) of every replica r: one loop of
    ``spread`` indices per block, cut into ``loop_chunks(layout)`` chunks."""
    W = ti.static(column_block(layout))
    B = (M + W - 1) // W
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for t in range(R * B * spread):
        q = spread_out(t, spread)
        if q >= 0:
            block(q // B, (q % B) * W, W, *args)


@ti.func
def each_site(R, N, M, layout: ti.template(), spread, site: ti.template(), args: ti.template()):
    """``site(r, i, j, *args)`` for every site: on CPUs a row per loop index (``each_row``'s
    loop), its M sites in order on one thread; on GPUs (``SITES``) a site per thread. A
    loop over rows finds (r, i) once per row, where ``ti.ndrange`` over sites divides
    for every site (1.5-2x the time of the n_T search's loops on a CPU)."""
    if ti.static(layout != SITES):
        each_row(R, N, layout, spread, _sites_of_row, (M, site, args))
    else:
        for r, i, j in ti.ndrange(R, N, M):
            site(r, i, j, *args)


@ti.func
def _sites_of_row(r, i, M, site: ti.template(), args: ti.template()):
    for j in range(M):
        site(r, i, j, *args)


@ti.func
def each_row_or_site(R, N, M, layout: ti.template(), spread, row: ti.template(), site: ti.template(),
                     args: ti.template()):
    """The loop of a kernel over R replicas of N x M sites: ``each_row`` on CPUs (every
    layout but ``SITES``), where ``row`` walks its row's M sites; on GPUs (``SITES``)
    ``site(r, i, j, *args)`` for every site, one per thread."""
    if ti.static(layout != SITES):
        each_row(R, N, layout, spread, row, args)
    else:
        for r, i, j in ti.ndrange(R, N, M):
            site(r, i, j, *args)


@ti.func
def up(i, n):
    """i + 1 on a ring of n sites."""
    return i + 1 if i + 1 < n else 0


@ti.func
def down(i, n):
    """i - 1 on a ring of n sites."""
    return i - 1 if i > 0 else n - 1


# ---- lanes: a lifted array (R, N / W, M) of W-vectors, lane k of row h holding row k N / W + h
def lanes_of(a) -> int:
    """Inside a kernel (``ti.static``): the lanes of a lifted array's elements, 0 for a
    plain array of heights."""
    shape = a.element_shape()
    return shape[0] if shape else 0


@ti.func
def rotate(v, by: ti.template(), W: ti.template()):
    """The W lanes of v moved by ``by`` (+1: lane k takes lane k + 1's value), cyclically."""
    return ti.Vector([v[(k + by) % W] for k in ti.static(range(W))])


@ti.func
def column(src: ti.template(), r, i, j, edge: ti.template()):
    """Sites (i - 1, j), (i, j), (i + 1, j) of replica r: values for a plain array; for a
    lifted one, row i of the stripes and its neighbours (``edge``: i may be the first or
    last row of a stripe, whose neighbour row lies in the previous or the next stripe's
    lane)."""
    N = src.shape[1]
    u, c, d = src[r, down(i, N), j], src[r, i, j], src[r, up(i, N), j]
    if ti.static(edge):
        if i == 0:
            u = rotate(u, -1, ti.static(lanes_of(src)))
        if i == N - 1:
            d = rotate(d, 1, ti.static(lanes_of(src)))
    return u, c, d


@ti.func
def lift(n: ti.template(), a: ti.template(), layout: ti.template()):
    """n (R, N, M) -> a (R, N / W, M) of W lanes: lane k of a[r, h, j] is n[r, k N / W + h, j],
    so that each lane holds a stripe of N / W whole rows."""
    W = ti.static(lanes_of(a))
    H = a.shape[1]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, h, j in ti.ndrange(a.shape[0], H, a.shape[2]):
        a[r, h, j] = ti.Vector([n[r, k * H + h, j] for k in ti.static(range(W))])


@ti.func
def wrap(i, n):
    """Any integer index onto [0, n): one add or subtract for i in [-n, 2n), else a modulo."""
    a = i
    if a < 0:
        a += n
    elif a >= n:
        a -= n
    if a < 0 or a >= n:
        a = a % n  # Taichi's % on integers follows Python: the result has the sign of n
    return a


@ti.func
def is_local_max(n: ti.template(), r, i, j):
    """n[r, i, j] >= each of its 8 neighbours (periodic). Plateaus count as maxima.
    ``any_higher`` of the site's window (the comparisons the row loops make)."""
    N = n.shape[1]
    M = n.shape[2]
    a, b = down(i, N), up(i, N)
    um, cm, dm = rows_at(n, r, a, i, b, down(j, M))
    u0, c0, d0 = rows_at(n, r, a, i, b, j)
    u1, c1, d1 = rows_at(n, r, a, i, b, up(j, M))
    return not any_higher(c0, um, u0, u1, cm, c1, dm, d0, d1)


@ti.func
def rows_at(n: ti.template(), r, a, i, b, j):
    """n at column j of rows a, i, b of replica r: a column of the window of three rows
    that the row loops slide along (peaks.mark_row, reductions.row_measures,
    avalanche.steepest_row)."""
    return n[r, a, j], n[r, i, j], n[r, b, j]


@ti.func
def any_higher(c0, um, u0, u1, cm, c1, dm, d0, d1):
    """Whether any of the 8 neighbours (rows u, c, d; columns m, 0, 1) is higher than c0:
    the comparisons of ``is_local_max`` and of the loops that slide a window of three
    columns along a row (peaks.mark_row, reductions.row_measures); lane by lane for the
    vectors of a lifted array (peaks.mark_lifted_row)."""
    return (um > c0) | (u0 > c0) | (u1 > c0) | (cm > c0) | (c1 > c0) | (dm > c0) | (d0 > c0) | (d1 > c0)


@ti.func
def is_finite(h):
    """Bit test of the exponent (fast-math may drop NaN comparisons)."""
    bits = ti.bit_cast(ti.cast(h, ti.f64), ti.u64)
    return (bits & ti.u64(0x7FF0000000000000)) != ti.u64(0x7FF0000000000000)
