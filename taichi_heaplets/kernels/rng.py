"""Counter-based random numbers: a hash of (seed, tap, site, grain).

No state is carried between threads, so a tap gives the same field on any thread
count and on any backend whose float arithmetic agrees. ``reference.hash32`` is the
NumPy twin, bit for bit, and ``reference.direction`` that of a hop's direction.
``uniform_lanes`` and ``direction_lanes`` draw the same numbers for a vector of keys, one
lane each (the scatter's blocks, kernels.tap).
"""
import math

import taichi as ti
from taichi.lang import impl as _impl

GOLDEN = 0x9E3779B9
INV_2_24 = 1.0 / 16777216.0
TURN_UNIT = 2.0 * math.pi / 16777216.0      # the angle of one step of 24-bit direction

# sin x = x + x z S(z) and cos x = 1 - z/2 + z**2 C(z), z = x**2, for |x| <= pi/4: Cephes'
# coefficients of sinf/cosf (float32) and sin/cos (float64), highest power first. Largest
# error over the 2**24 directions against the exact cos and sin: 1.1e-7 in float32 (the
# library's cos of a float32 angle 2 pi u: 3.8e-7, the angle's own rounding) and 7.2e-16 in
# float64 (tests/test_kernels.py).
DIRECTION_POLYNOMIALS = {
    "f32": ((-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1),
            (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)),
    "f64": ((1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
             -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1),
            (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
             2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)),
}


@ti.func
def hash32(x):
    """lowbias32 (Chris Wellons): a well-mixing 32-bit integer hash."""
    x = ti.cast(x, ti.u32)
    x ^= x >> ti.u32(16)
    x *= ti.u32(0x7FEB352D)
    x ^= x >> ti.u32(15)
    x *= ti.u32(0x846CA68B)
    x ^= x >> ti.u32(16)
    return x


@ti.func
def stream_key(seed, tap):
    """The key of one tap of one replica."""
    return hash32(ti.cast(seed, ti.u32) ^ hash32(ti.cast(tap, ti.u32) + ti.u32(GOLDEN)))


@ti.func
def site_key(key, site):
    return hash32(key ^ hash32(ti.cast(site, ti.u32)))


@ti.func
def bits24(key, counter):
    """24 random bits (a u32 below 2**24) from a key and a counter."""
    return hash32(key ^ hash32(ti.cast(counter, ti.u32))) >> ti.u32(8)


@ti.func
def uniform(key, counter):
    """A uniform number in [0, 1) with 24 random bits, from a key and a counter."""
    return ti.cast(bits24(key, counter), float) * INV_2_24


@ti.func
def uniform_lanes(keys, counter):
    """``uniform`` for a vector of keys, one lane each: the same numbers. (Taichi 1.7.4 cannot
    cast a vector of integers from arithmetic into floats, so each lane converts its own.)"""
    bits = bits24(keys, counter)
    return ti.Vector([ti.cast(bits[k], float) for k in ti.static(range(keys.n))]) * INV_2_24


@ti.func
def direction_lanes(keys, counter):
    """``direction`` for a vector of keys, one lane each: the same (cos, sin), lane by lane
    (the integer part per lane, as ``uniform_lanes``; the polynomials on the vector)."""
    bits = bits24(keys, counter)
    x = ti.Vector([0.0 for _k in ti.static(range(keys.n))])
    q = ti.Vector([0.0 for _k in ti.static(range(keys.n))])
    for k in ti.static(range(keys.n)):
        x[k], q[k] = quarter_turns(ti.cast(bits[k], ti.i32))
    return turn_rest(x, q)


@ti.func
def _horner(z, coefficients: ti.template()):
    p = ti.zero(z) + ti.cast(coefficients[0], float)     # z's shape: a scalar, or a vector of lanes
    for k in ti.static(range(1, len(coefficients))):
        p = p * z + coefficients[k]
    return p


@ti.func
def direction(key, counter):
    """(cos phi, sin phi) of a uniform direction phi = 2 pi k / 2**24 with 24 random bits k
    (``turn``); the twin: ``reference.direction``."""
    return turn(ti.cast(bits24(key, counter), ti.i32))


@ti.func
def turn(k):
    """(cos, sin) of 2 pi k / 2**24 for an integer 0 <= k < 2**24: the nearest quarter turn
    m is taken off exactly in integers, and the rest, |x| <= pi/4, goes through Cephes'
    polynomials (``DIRECTION_POLYNOMIALS``) of the precision in use. No library call, and
    the same bits as its NumPy twin ``reference.direction_of``: +, -, * in one order."""
    x, q = quarter_turns(k)
    return turn_rest(x, q)


@ti.func
def quarter_turns(k):
    """``turn``'s first step, in integers: the rest x = 2 pi (k - 2**22 m) / 2**24, |x| <= pi/4,
    and the quarter turn m mod 4 (as a float), for one integer k."""
    m = (k + (1 << 21)) >> 22
    return ti.cast(k - (m << 22), float) * TURN_UNIT, ti.cast(m & 3, float)


@ti.func
def turn_rest(x, q):
    """``turn`` from ``quarter_turns``: the polynomials and the quarter turn, for one value or
    for a vector of them (the scatter's lanes) alike."""
    z = x * x
    sines, cosines = ti.static(DIRECTION_POLYNOMIALS["f64" if _impl.get_runtime().default_fp == ti.f64 else "f32"])
    sn = x + x * z * _horner(z, sines)
    cs = 1.0 - 0.5 * z + z * z * _horner(z, cosines)
    nsn = sn * -1.0                # -x exactly: Taichi 1.7.4 cannot negate a vector
    ncs = cs * -1.0
    c = ti.select(q == 0.0, cs, ti.select(q == 1.0, nsn, ti.select(q == 2.0, ncs, sn)))
    s = ti.select(q == 0.0, sn, ti.select(q == 1.0, cs, ti.select(q == 2.0, nsn, ncs)))
    return c, s
