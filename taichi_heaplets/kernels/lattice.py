"""Small lattice helpers shared by the kernels: array types, loop layouts, periodic
neighbours, local maxima, a NaN-proof finiteness test.

Loop layouts (every kernel takes one as ``layout``): ``SITES`` (GPUs) gives each
thread one site; ``ROWS`` (CPUs) gives each thread a whole row; ``SERIAL`` (CPUs,
small lattices) runs every loop on the launching thread. On a CPU each parallel loop
is a dispatch to Taichi's thread pool, which costs about 0.1 ms on the two-core
machine of docs/PERFORMANCE.md (about a whole 80 x 80 relaxation iteration), so loops
over replicas run serially on CPUs in every layout, and small lattices run serially
throughout. All layouts give the same results bit for bit.
"""
import taichi as ti

SITES, ROWS, SERIAL = 0, 1, 2
LAYOUT_NAMES = {SITES: "sites", ROWS: "rows", SERIAL: "serial"}

# Kernels take Taichi ndarrays: compiled once per dtype, whatever the lattice size, so
# a new Simulation does not recompile its kernels.
ARR1 = ti.types.ndarray(ndim=1)
ARR2 = ti.types.ndarray(ndim=2)
ARR3 = ti.types.ndarray(ndim=3)

NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@ti.func
def up(i, n):
    """i + 1 on a ring of n sites."""
    return i + 1 if i + 1 < n else 0


@ti.func
def down(i, n):
    """i - 1 on a ring of n sites."""
    return i - 1 if i > 0 else n - 1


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
    """n[r, i, j] >= each of its 8 neighbours (periodic). Plateaus count as maxima."""
    N = n.shape[1]
    M = n.shape[2]
    h = n[r, i, j]
    ok = True
    for di, dj in ti.static(NEIGHBOURS):
        if n[r, wrap(i + di, N), wrap(j + dj, M)] > h:
            ok = False
    return ok


@ti.func
def is_finite(h):
    """Bit test of the exponent (fast-math may drop NaN comparisons)."""
    bits = ti.bit_cast(ti.cast(h, ti.f64), ti.u64)
    return (bits & ti.u64(0x7FF0000000000000)) != ti.u64(0x7FF0000000000000)
