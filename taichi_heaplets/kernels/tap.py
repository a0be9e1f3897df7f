"""One tap: the take-off velocity dv (Eq. dv) and the hop scatter (Eq. R_max).

A site with dv > 0 sends all its grains away: floor(n) unit grains and one parcel
of the fractional rest. Each hops in a uniform direction phi with a range R uniform
in [0, R_max), R_max = xi*dv**2, and lands on the nearest site, wrapped periodically
(for any R_max, also one many times the lattice). cos phi and sin phi come from
polynomials (``rng.direction``), not the library's cos and sin, so the NumPy twin lands
every grain on the same site and the hop costs a fifth less. Landings are added into an int64
fixed-point buffer in units of 2**-32 grain: integer adds commute, so a tap is
bitwise reproducible on any thread count and mass is exact. The parcel is rounded
down to that unit; the remainder (< 2**-32 grain) stays on its site.

``scatter`` reads n, keeps what stays in ``out`` (scratch), then writes the new
field back into n, so n stays the one buffer that holds the state.

Loops follow ``layout`` (``lattice.each_row_or_site``): on CPUs a thread takes a whole
row and reduces its count of unstable sites before one atomic add; on GPUs one site each.
On CPUs a row goes in blocks of ``block_width`` sites (``redistribute_block``): a block's
take-off velocities, and the random numbers, directions and landings of its sites' g-th
grains, are vectors of one lane a site, which Taichi's CPU code keeps as SIMD instructions
(the relaxation's lanes, kernels.avalanche), so the scatter takes about half the time it
takes site by site (docs/PERFORMANCE.md); each lane computes what ``redistribute`` computes
for its site, so every grain lands where it did, bit for bit.
"""
import taichi as ti

from .lattice import ARR1, ARR3, SITES, each_row_or_site, each_site
from .rng import direction, direction_lanes, site_key, stream_key, uniform, uniform_lanes
from .prepared import prepared

FIXED_ONE = 2 ** 32
FIXED_UNIT = 2.0 ** -32
FIXED_ONE_F = 2.0 ** 32


def block_width(backend) -> int:
    """The sites of ``scatter``'s blocks along a row: the CPU relaxation's lanes (512 bits
    of reals; ``Backend.lanes``), 0 (site by site) on GPUs."""
    return backend.lanes


@ti.func
def take_off_velocity(h, n_top, a_eff, p_sin):
    """The paper's Eq. dv: dv = A_eff/n - (n_T - n) p sin(theta_c) for n > 1, A_eff - (...)
    for n <= 1 (A_eff: ModelParams.effective_intensity, p sin(theta_c): screening_weight)."""
    kick = ti.select(h > 1.0, a_eff / h, a_eff)      # a select: h may be one site or a block's lanes
    return kick - (n_top - h) * p_sin


@ti.func
def hop_range(hop_scale, dv):
    """The paper's Eq. R_max: R_max = xi dv^2."""
    return hop_scale * dv * dv


@ti.func
def land(i, dx, N):
    """Index of the site nearest to i + dx on a ring of N sites, always in [0, N)
    (``ring``, then ``landing``).

    Where |i + dx| is beyond the float's integer resolution (float32: past 2**24) the
    reduction t - N floor(t/N) rounds and can fall outside [0, N) by more than N; the
    final modulo keeps the landing on the lattice (the landing site itself is then only
    as random as the float's last bits allow)."""
    return landing(ring(ti.cast(i, float), dx, N), N)


@ti.func
def ring(x, dx, N):
    """The nearest site to x + dx, t = floor(x + dx + 1/2), reduced to t - N floor(t/N): the
    float part of ``land``, for one value or for a block's lanes alike."""
    t = ti.floor(x + dx + 0.5)
    return t - N * ti.floor(t / N)


@ti.func
def landing(t, N):
    """The site index of ``ring``'s t, in [0, N) however t rounded."""
    a = ti.cast(t, ti.i32)
    if a >= N:
        a -= N
    if a < 0:
        a += N
    if a < 0 or a >= N:
        a = a % N       # Taichi's % on integers follows Python: the result lies in [0, N)
    return a


@ti.func
def parcels(h):
    """What an unstable site of height h sends: its whole grains, the fixed-point parcel q
    of its fractional rest, what stays (below one fixed-point unit), and the hops
    (whole, and one more for a parcel)."""
    whole = ti.cast(ti.floor(h), ti.i32)
    frac = ti.cast(h, ti.f64) - ti.cast(whole, ti.f64)
    q = ti.cast(ti.floor(frac * ti.f64(FIXED_ONE_F)), ti.i64)
    stays = ti.cast(frac - ti.cast(q, ti.f64) * FIXED_UNIT, float)
    return whole, q, stays, whole + (1 if q > 0 else 0)


@prepared
@ti.kernel
def dv_field(n: ARR3, nT: ARR3, a_eff: ARR1, dv: ARR3, p_sin: float):
    for r, i, j in ti.ndrange(n.shape[0], n.shape[1], n.shape[2]):
        dv[r, i, j] = take_off_velocity(n[r, i, j], nT[r, i, j], a_eff[r], p_sin)


@ti.func
def redistribute(r, i, j, n: ti.template(), nT: ti.template(), out: ti.template(), acc: ti.template(),
                 a_eff: ti.template(), seed: ti.template(), tap_index, hop_scale, p_sin, screened: ti.template()):
    """Send away the grains of site (i, j) if it is unstable; 1 if it was, else 0."""
    N = n.shape[1]
    M = n.shape[2]
    h = n[r, i, j]
    top = nT[r, i, j] if ti.static(screened) else h
    dv = take_off_velocity(h, top, a_eff[r], p_sin)
    base = h
    moved = 0
    if dv > 0.0 and h > 0.0:
        moved = 1
        rmax = hop_range(hop_scale, dv)
        key = site_key(stream_key(seed[r], tap_index), i * M + j)
        whole, q, base, grains = parcels(h)
        for g in range(grains):
            c, s = direction(key, 2 * g)
            hop = rmax * uniform(key, 2 * g + 1)
            a = land(i, hop * c, N)
            b = land(j, hop * s, M)
            amount = ti.i64(FIXED_ONE) if g < whole else q
            ti.atomic_add(acc[r, a, b], amount)
    out[r, i, j] = base
    return moved


@ti.func
def redistribute_block(r, i, j0, n: ti.template(), nT: ti.template(), out: ti.template(), acc: ti.template(),
                       a_eff: ti.template(), seed: ti.template(), tap_index, hop_scale, p_sin,
                       screened: ti.template(), width: ti.template()):
    """``redistribute`` of the ``width`` sites j0 ... j0 + width - 1 of row i at once, one lane
    each: the take-off velocities, and for every hop g the random numbers, directions and
    landings of the block's g-th grains, as vectors (SIMD instructions on CPUs); the parcels,
    the last steps of the landings and the adds per lane. The same numbers as ``redistribute``
    site by site, bit for bit. Returns how many of the sites were unstable."""
    N = n.shape[1]
    M = n.shape[2]
    h = ti.Vector([n[r, i, j0 + k] for k in ti.static(range(width))])
    top = h
    if ti.static(screened):
        top = ti.Vector([nT[r, i, j0 + k] for k in ti.static(range(width))])
    dv = take_off_velocity(h, top, a_eff[r], p_sin)
    rmax = hop_range(hop_scale, dv)
    tap_key = stream_key(seed[r], tap_index)
    keys = ti.Vector([ti.u32(0) for _k in ti.static(range(width))])
    whole = ti.Vector([0 for _k in ti.static(range(width))])
    grains = ti.Vector([0 for _k in ti.static(range(width))])
    qs = ti.Vector([ti.i64(0) for _k in ti.static(range(width))])
    moved = 0
    most = 0
    for k in ti.static(range(width)):
        base = h[k]
        if dv[k] > 0.0 and h[k] > 0.0:
            moved += 1
            keys[k] = site_key(tap_key, i * M + j0 + k)
            whole[k], qs[k], base, grains[k] = parcels(h[k])
            most = ti.max(most, grains[k])
        out[r, i, j0 + k] = base
    x = ti.cast(i, float)
    y = ti.Vector([ti.cast(j0 + k, float) for k in ti.static(range(width))])
    for g in range(most):
        c, s = direction_lanes(keys, 2 * g)
        hop = rmax * uniform_lanes(keys, 2 * g + 1)
        ta = ring(x, hop * c, N)
        tb = ring(y, hop * s, M)
        for k in ti.static(range(width)):
            if g < grains[k]:
                amount = ti.i64(FIXED_ONE) if g < whole[k] else qs[k]
                ti.atomic_add(acc[r, landing(ta[k], N), landing(tb[k], M)], amount)
    return moved


@ti.func
def scatter_row(r, i, unstable: ti.template(), n: ti.template(), nT: ti.template(), out: ti.template(),
                acc: ti.template(), a_eff: ti.template(), seed: ti.template(), tap_index, hop_scale, p_sin,
                screened: ti.template(), width: ti.template()):
    """``redistribute`` along row i of replica r (in blocks of ``width`` sites,
    ``redistribute_block``, where width > 0; the columns left over site by site), then one
    add of its unstable sites."""
    count = 0
    M = n.shape[2]
    rest = 0
    if ti.static(width):
        for b in range(M // width):
            count += redistribute_block(r, i, b * width, n, nT, out, acc, a_eff, seed, tap_index, hop_scale, p_sin,
                                        screened, width)
        rest = M - M % width
    for j in range(rest, M):
        count += redistribute(r, i, j, n, nT, out, acc, a_eff, seed, tap_index, hop_scale, p_sin, screened)
    ti.atomic_add(unstable[r], count)


@ti.func
def scatter_site(r, i, j, unstable: ti.template(), n: ti.template(), nT: ti.template(), out: ti.template(),
                 acc: ti.template(), a_eff: ti.template(), seed: ti.template(), tap_index, hop_scale, p_sin,
                 screened: ti.template(), width: ti.template()):
    """``redistribute`` at one site (a thread of its own; ``width`` is ``scatter_row``'s)."""
    ti.atomic_add(unstable[r], redistribute(r, i, j, n, nT, out, acc, a_eff, seed, tap_index, hop_scale, p_sin,
                                            screened))


@ti.func
def clear_site(r, i, j, acc: ti.template()):
    acc[r, i, j] = ti.i64(0)


@ti.func
def land_site(r, i, j, n: ti.template(), out: ti.template(), acc: ti.template()):
    """The new n: what stayed plus what landed (fixed point)."""
    n[r, i, j] = ti.cast(ti.cast(out[r, i, j], ti.f64) + ti.cast(acc[r, i, j], ti.f64) * FIXED_UNIT, float)


@prepared
@ti.kernel
def scatter(n: ARR3, nT: ARR3, out: ARR3, acc: ARR3, a_eff: ARR1, seed: ARR1, unstable: ARR1,
            tap_index: ti.u32, hop_scale: float, p_sin: float, screened: ti.template(), layout: ti.template(),
            spread: ti.i32, width: ti.template()):
    """The hops of one tap (module docstring): n in place, ``out`` and ``acc`` its scratch,
    ``unstable[r]`` the sites of replica r that sent their grains; ``width``: the sites of a
    row's blocks on CPUs (``block_width``; 0: site by site; the SITES layout, a site per
    thread, has none)."""
    R, N, M = n.shape[0], n.shape[1], n.shape[2]
    each_site(R, N, M, layout, spread, clear_site, (acc,))
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        unstable[r] = 0
    each_row_or_site(R, N, M, layout, spread, scatter_row, scatter_site,
                     (unstable, n, nT, out, acc, a_eff, seed, tap_index, hop_scale, p_sin, screened, width))
    each_site(R, N, M, layout, spread, land_site, (n, out, acc))
