"""Counter-based random numbers: a hash of (seed, tap, site, grain).

No state is carried between threads, so a tap gives the same field on any thread
count and on any backend whose float arithmetic agrees. ``reference.hash32`` is the
NumPy twin, bit for bit.
"""
import taichi as ti

GOLDEN = 0x9E3779B9
INV_2_24 = 1.0 / 16777216.0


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
def uniform(key, counter):
    """A uniform number in [0, 1) with 24 random bits, from a key and a counter."""
    h = hash32(key ^ hash32(ti.cast(counter, ti.u32)))
    return ti.cast(h >> ti.u32(8), float) * INV_2_24
