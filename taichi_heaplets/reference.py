"""NumPy twins of the Taichi kernels: the tests' oracle and the benchmarks' baseline.

Each function works on one lattice ``n`` of shape (N, M) (no replica axis) and
follows its kernel operation for operation, in the dtype of ``n``, so the two agree
to round-off (bit for bit where no transcendental function is involved).
"""
from __future__ import annotations

import math

import numpy as np

NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
GOLDEN = np.uint32(0x9E3779B9)
FIXED_ONE = 2 ** 32
FIXED_UNIT = 2.0 ** -32


# ---------------------------------------------------------------- random numbers
def hash32(x) -> np.ndarray:
    """lowbias32, the twin of ``kernels.rng.hash32``."""
    x = np.asarray(x).astype(np.uint32, copy=True)
    with np.errstate(over="ignore"):
        x ^= x >> np.uint32(16)
        x *= np.uint32(0x7FEB352D)
        x ^= x >> np.uint32(15)
        x *= np.uint32(0x846CA68B)
        x ^= x >> np.uint32(16)
    return x


def stream_key(seed: int, tap: int) -> np.uint32:
    with np.errstate(over="ignore"):
        return hash32(np.uint32(seed) ^ hash32(np.uint32(tap & 0xFFFFFFFF) + GOLDEN))


def site_key(key, site) -> np.ndarray:
    return hash32(np.uint32(key) ^ hash32(site))


def bits24(key, counter) -> np.ndarray:
    return hash32(np.asarray(key, dtype=np.uint32) ^ hash32(counter)) >> np.uint32(8)


def uniform(key, counter, dtype=np.float32) -> np.ndarray:
    return bits24(key, counter).astype(dtype) * dtype(1.0 / 16777216.0)


def _horner(z, coefficients, dtype):
    p = dtype(coefficients[0])
    for c in coefficients[1:]:
        p = p * z + dtype(c)
    return p


def direction(key, counter, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """(cos phi, sin phi) of a hop's direction; the twin of ``kernels.rng.direction``, bit
    for bit (``direction_of`` from the 24 bits)."""
    return direction_of(bits24(key, counter), dtype)


def direction_of(k, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """(cos, sin) of 2 pi k / 2**24 for integers 0 <= k < 2**24; the twin of ``kernels.rng.turn``."""
    from .kernels.rng import DIRECTION_POLYNOMIALS, TURN_UNIT
    k = np.asarray(k).astype(np.int64)
    m = (k + (1 << 21)) >> 22
    x = (k - (m << 22)).astype(dtype) * dtype(TURN_UNIT)
    z = x * x
    sines, cosines = DIRECTION_POLYNOMIALS["f64" if dtype == np.float64 else "f32"]
    sn = x + x * z * _horner(z, sines, dtype)
    cs = dtype(1.0) - dtype(0.5) * z + z * z * _horner(z, cosines, dtype)
    q = m & 3
    return (np.select([q == 0, q == 1, q == 2], [cs, -sn, -cs], sn),
            np.select([q == 0, q == 1, q == 2], [sn, cs, -sn], -cs))


INITIAL_TAP = 0xFFFFFFFF  # the stream of the initial random state


def initial_heights(shape, seed: int, dtype=np.float32, high: float = 5.0) -> np.ndarray:
    """The paper's initial state before relaxation: n uniform in [0, high] per site."""
    N, M = shape
    key = stream_key(seed, INITIAL_TAP)
    u = uniform(site_key(key, np.arange(N * M, dtype=np.uint32)), 0, dtype=np.float64)
    return (high * u).reshape(N, M).astype(dtype)


# ---------------------------------------------------------------- peaks
def local_maxima(n: np.ndarray) -> np.ndarray:
    """n >= each of its 8 periodic neighbours."""
    ok = np.ones(n.shape, dtype=bool)
    for di, dj in NEIGHBOURS:
        ok &= np.roll(n, (-di, -dj), axis=(0, 1)) <= n
    return ok


def peak_nearest(n: np.ndarray) -> np.ndarray:
    """Height of the nearest local maximum (min-image distance; ties: the higher)."""
    N, M = n.shape
    pi, pj = np.nonzero(local_maxima(n))
    ph = n[pi, pj]
    out = np.empty_like(n)
    ii, jj = np.indices((N, M))
    for a in range(N):
        di = np.abs(pi[None, :] - ii[a][:, None]) % N
        di = np.minimum(di, N - di)
        dj = np.abs(pj[None, :] - jj[a][:, None]) % M
        dj = np.minimum(dj, M - dj)
        d2 = di * di + dj * dj
        dmin = d2.min(axis=1, keepdims=True)
        h = np.where(d2 == dmin, ph[None, :], -np.inf).max(axis=1)
        out[a] = np.maximum(h.astype(n.dtype), n[a])
    return out


def peak_window(n: np.ndarray, radius: int = 1) -> np.ndarray:
    """The highest n within ``radius`` sites along each axis (a square window; on a side
    of 2 radius + 1 sites or fewer, the whole periodic axis)."""
    out = n.copy()
    ri, rj = min(radius, n.shape[0] // 2), min(radius, n.shape[1] // 2)
    for di in range(-ri, ri + 1):
        for dj in range(-rj, rj + 1):
            out = np.maximum(out, np.roll(n, (-di, -dj), axis=(0, 1)))
    return out


def ascent_pointers(n: np.ndarray) -> np.ndarray:
    """Flat index of each site's highest strictly higher neighbour (itself if none)."""
    N, M = n.shape
    ii, jj = np.indices((N, M))
    best = (ii * M + jj).ravel().copy()
    h = n.ravel().copy()
    for di, dj in NEIGHBOURS:
        a = (ii + di) % N
        b = (jj + dj) % M
        hn = n[a, b].ravel()
        better = hn > h
        h = np.where(better, hn, h)
        best = np.where(better, (a * M + b).ravel(), best)
    return best.reshape(N, M)


def pointer_rounds(size: int) -> int:
    """Jumps p <- p[p] needed for chains of up to ``size`` sites."""
    return max(1, math.ceil(math.log2(max(size, 2)))) + 1


def peak_ascent(n: np.ndarray) -> np.ndarray:
    p = ascent_pointers(n).ravel()
    for _ in range(pointer_rounds(n.size)):
        p = p[p]
    return n.ravel()[p].reshape(n.shape)


def peak_heights(n: np.ndarray, rule: str = "nearest", radius: int = 1) -> np.ndarray:
    """n_T of one lattice under the peak rule ``rule`` (peak_rules.PEAK_RULES)."""
    from .params import ModelParams
    from .peak_rules import PEAK_RULES
    model = ModelParams(tapping_intensity=0.0, peak_rule=rule, peak_radius=radius)
    return PEAK_RULES[rule].reference(n, model)


# ---------------------------------------------------------------- tap
def take_off_velocity(n: np.ndarray, n_top: np.ndarray, a_eff: float, p_sin: float) -> np.ndarray:
    """The take-off velocity, the paper's Eq. dv: A_eff/n - (n_T - n) p sin(theta_c) where
    n > 1, A_eff - (n_T - n) p sin(theta_c) where n <= 1 (A_eff: ModelParams.effective_intensity,
    p sin(theta_c): ModelParams.screening_weight); the twin of ``kernels.tap.take_off_velocity``."""
    dt = n.dtype.type
    a = dt(a_eff)
    safe = np.where(n > 1, n, dt(1))
    kick = np.where(n > 1, a / safe, a)
    return kick - (n_top - n) * dt(p_sin)


def hop_range(hop_scale: float, dv: np.ndarray) -> np.ndarray:
    """The largest hop, the paper's Eq. R_max: R_max = xi dv^2, in the dtype of ``dv``;
    the twin of ``kernels.tap.hop_range``."""
    return dv.dtype.type(hop_scale) * dv * dv


def _land(i, dx, size, dtype):
    t = np.floor(i.astype(dtype) + dx + dtype(0.5))
    t = t - dtype(size) * np.floor(t / dtype(size))
    a = t.astype(np.int64)
    a = np.where(a >= size, a - size, a)
    a = np.where(a < 0, a + size, a)
    return a % size     # past the float's integer resolution the reduction above can leave [0, size)


def scatter(n: np.ndarray, dv: np.ndarray, hop_scale: float, seed: int, tap: int) -> tuple[np.ndarray, int]:
    """Redistribute every grain of the sites with dv > 0. Returns (new n, unstable count)."""
    N, M = n.shape
    dtype = n.dtype.type
    unstable = (dv > 0) & (n > 0)
    out = n.copy()
    acc = np.zeros((N, M), dtype=np.int64)
    si, sj = np.nonzero(unstable)
    if si.size:
        h = n[si, sj]
        whole = np.floor(h).astype(np.int64)
        frac = h.astype(np.float64) - whole.astype(np.float64)
        q = np.floor(frac * FIXED_ONE).astype(np.int64)
        out[si, sj] = (frac - q.astype(np.float64) * FIXED_UNIT).astype(dtype)
        grains = whole + (q > 0)
        site = np.repeat(np.arange(si.size), grains)
        g = np.arange(grains.sum()) - np.repeat(np.cumsum(grains) - grains, grains)
        keys = site_key(stream_key(seed, tap), (si * M + sj).astype(np.uint32))[site]
        dvs = dv[si, sj][site]
        rmax = hop_range(hop_scale, dvs)
        cos, sin = direction(keys, (2 * g).astype(np.uint32), dtype)
        hop = rmax * uniform(keys, (2 * g + 1).astype(np.uint32), dtype)
        a = _land(si[site], hop * cos, N, dtype)
        b = _land(sj[site], hop * sin, M, dtype)
        amount = np.where(g < whole[site], np.int64(FIXED_ONE), q[site])
        np.add.at(acc, (a, b), amount)
    new = (out.astype(np.float64) + acc.astype(np.float64) * FIXED_UNIT).astype(dtype)
    return new, int(si.size)


def tap(n: np.ndarray, model, seed: int, tap_index: int, mean: float | None = None) -> tuple[np.ndarray, int]:
    """One whole tap of one lattice under ``model`` (a ModelParams)."""
    from .peak_rules import PEAK_RULES
    mean = float(n.astype(np.float64).mean()) if mean is None else mean
    top = PEAK_RULES[model.peak_rule].reference(n, model) if model.screening > 0 else n
    dv = take_off_velocity(n, top, model.effective_intensity(mean), model.screening_weight)
    return scatter(n, dv, model.hop_scale, seed, tap_index)


# ---------------------------------------------------------------- avalanche
def _face_gradients(n):
    """(normal difference, g^2) on every x-face (i+1/2, j) and every y-face (i, j+1/2)."""
    dt = n.dtype.type
    cy = np.roll(n, -1, axis=1) - np.roll(n, 1, axis=1)        # n[i, j+1] - n[i, j-1]
    cx = np.roll(n, -1, axis=0) - np.roll(n, 1, axis=0)        # n[i+1, j] - n[i-1, j]
    out = []
    for gn, ta, tb in ((np.roll(n, -1, axis=0) - n, cy, np.roll(cy, -1, axis=0)),
                       (np.roll(n, -1, axis=1) - n, cx, np.roll(cx, -1, axis=1))):
        gt = dt(0.25) * (ta + tb)
        out.append((gn, gn * gn + gt * gt))
    return out


def _face_fluxes(gradients, beta, sc2, c, dt):
    """Flux-times-step of each face; a face's weight w = beta g^2 - 1 times the step is
    capped at 1/4 (see kernels.avalanche)."""
    fluxes = []
    for gn, g2 in gradients:
        w = dt(beta) * g2 - dt(1)
        fluxes.append(np.where(g2 > dt(sc2), np.minimum(dt(c) * w, dt(0.25)) * gn, dt(0)))
    return fluxes


def max_slope(n: np.ndarray) -> float:
    """Largest face slope |grad n| (normal difference with the averaged transverse part)."""
    return float(np.sqrt(_steepest(n)))


def step_factor(s2, beta: float, safety: float, dtype=np.float32):
    """eta*dt = c / (4 max(3 beta s^2 - 1, 2))."""
    dt = np.dtype(dtype).type
    return dt(safety) / (dt(4.0) * max(dt(3.0) * dt(beta) * dt(s2) - dt(1.0), dt(2.0)))


def _explicit_increment(n: np.ndarray, beta: float, sc2: float, thr2: float, safety: float, s2_step=None):
    """(the increment of one explicit step, relaxed-before-step, steepest g^2 of n)."""
    dt = n.dtype.type
    gradients = _face_gradients(n)
    s2 = max(g2.max() for _, g2 in gradients)
    if s2 <= dt(thr2):
        return None, True, s2
    c = step_factor(s2 if s2_step is None else s2_step, beta, safety, n.dtype)
    fx, fy = _face_fluxes(gradients, beta, sc2, c, dt)
    return (fx - np.roll(fx, 1, axis=0)) + (fy - np.roll(fy, 1, axis=1)), False, s2


def avalanche_iteration(n: np.ndarray, beta: float, sc2: float, thr2: float, safety: float, s2_step=None):
    """One explicit step with eta*dt from ``s2_step`` (default: n's own steepest face).
    Returns (new n, relaxed-before-step, steepest g^2 of n)."""
    d, done, s2 = _explicit_increment(n, beta, sc2, thr2, safety, s2_step)
    return (n.copy(), True, s2) if done else (n + d, False, s2)


def _add(n: np.ndarray, lo: np.ndarray | None, d: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """n + d; with the remainders ``lo`` (float32, as the kernels), by Fast2Sum, carrying
    what the sum loses to rounding into the next."""
    if lo is None:
        return n + d, None
    y = lo + d
    s = n + y
    return s, y - (s - n)


def relax(n: np.ndarray, model, solver, stats: dict | None = None) -> tuple[np.ndarray, int]:
    """Relax until no face slope exceeds s_c + tolerance. Returns (field, iterations).
    Each step takes eta*dt from the steepest face of the field before (as the kernel);
    ``stats``, if given, gets the relaxation time in units where eta = 1, the sum of the
    steps' eta*dt (key "time"); ``solver.scheme`` "rkl2" or "rkl1": see ``relax_rkl2``."""
    from .params import SUPER_STEP_SCHEMES
    if getattr(solver, "scheme", "explicit") in SUPER_STEP_SCHEMES:
        return relax_rkl2(n, model, solver, stats)
    sc = model.critical_slope
    args = (model.beta, sc * sc, (sc + solver.slope_tolerance) ** 2, solver.dt_safety)
    iterations = 0
    s2_step = None
    time = 0.0
    lo = np.zeros_like(n) if n.dtype == np.float32 else None     # as the kernels: float32 carries its remainders
    while iterations < solver.max_iterations:
        d, done, s2 = _explicit_increment(n, *args, s2_step=s2_step)
        if done:
            break
        time += float(step_factor(s2 if s2_step is None else s2_step, model.beta, solver.dt_safety, n.dtype))
        s2_step = s2
        n, lo = _add(n, lo, d)
        iterations += 1
    if stats is not None:
        stats["time"] = time
    return n, iterations


def _steepest(n: np.ndarray):
    return max(g2.max() for _, g2 in _face_gradients(n))


def _pass(n: np.ndarray, beta: float, sc2: float, c):
    """One stencil pass: (c * div of the capped face fluxes of n, steepest g^2 of n)."""
    dt = n.dtype.type
    gradients = _face_gradients(n)
    fx, fy = _face_fluxes(gradients, beta, sc2, c, dt)
    return (fx - np.roll(fx, 1, axis=0)) + (fy - np.roll(fy, 1, axis=1)), max(g2.max() for _, g2 in gradients)


def relax_rkl2(n: np.ndarray, model, solver, stats: dict | None = None) -> tuple[np.ndarray, int]:
    """The super-time-step relaxation of kernels.rkl ("rkl2", or "rkl1" by
    ``solver.scheme``: its stage table), operation for operation: returns
    (field, stencil passes); ``stats``, if given, counts the super steps refused because
    they would have left a negative n (key "refused") and gets the relaxation time in
    units where eta = 1 (key "time": the tau of the super steps added, c_j tau of one cut
    short at stage j, the eta*dt of the explicit steps; kernels.rkl) and the stages of
    every step begun, in order (key "stages"; 1: an explicit step)."""
    from .kernels import rkl
    dt = n.dtype.type
    sc = model.critical_slope
    beta, sc2, thr2 = model.beta, sc * sc, dt((sc + solver.slope_tolerance) ** 2)
    bounds = [dt(b) for b in rkl.excess_bounds(sc)]
    table = rkl.stage_table(getattr(solver, "scheme", "rkl2")).astype(n.dtype)
    explicit_safety = solver.dt_safety * rkl.EXPLICIT_SHARE
    sts_safety = solver.dt_safety * 2 * rkl.STS_SAFETY
    compensated = n.dtype == np.float32          # as the kernels: float32 carries its rounding remainders
    lo = np.zeros_like(n)
    lag2 = _steepest(n)
    start = rkl.start_length(lag2, bounds)
    passes = fallback = 0
    time = 0.0
    while passes < solver.max_iterations:
        k = rkl.stage_row(lag2, bounds, passes, start) if fallback == 0 else -1
        fallback = max(0, fallback - 1)
        if k < 0:
            stages, c = 1, step_factor(lag2, beta, explicit_safety, n.dtype)
        else:
            stages = int(table[k, 0, rkl.STAGE_COUNT])
            tau = step_factor(lag2, beta, sts_safety, n.dtype) * table[k, 0, 0]
            c = table[k, 1, 0] * tau
        d1, s2 = _pass(n, beta, sc2, c)
        if s2 <= thr2:
            break
        passes += 1
        if stats is not None:
            stats.setdefault("stages", []).append(stages)
        lag2 = s2
        older = last = d1
        reached = 1
        for j in range(2, stages + 1):
            if passes >= solver.max_iterations:
                break
            mt, mu, nu, g = table[k, j]
            d, s2 = _pass(n + last, beta, sc2, mt * tau)
            older, last = last, ((mu * last + nu * older) + g * d1) + d
            passes += 1
            lag2 = s2
            reached = j
        if stages > 1 and (n + last).min() < 0:
            fallback = rkl.FALLBACK_STEPS
            if stats is not None:
                stats["refused"] = stats.get("refused", 0) + 1
            continue
        first_order = k >= 0 and table[k, 0, rkl.FIRST_ORDER] > 0.5
        time += float(c if k < 0 else tau) * rkl.stage_share(reached, stages, first_order)
        n, lo = _add(n, lo if compensated else None, last)
    if stats is not None:
        stats["time"] = time
    return n, passes


# ---------------------------------------------------------------- measures
def heap_size(mass, squares) -> tuple[np.ndarray, np.ndarray]:
    """The size of the heaps, the paper's Eq. length: l = sum n^2 / sum n and V = l^3,
    from the sums ``mass`` = sum n and ``squares`` = sum n^2 (numbers or one per replica,
    in float64); l = 0 where there is no mass. Simulation.measure and ``measures`` both
    take l and V from here."""
    mass = np.asarray(mass, dtype=np.float64)
    squares = np.asarray(squares, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        l = np.where(mass > 0, squares / np.where(mass > 0, mass, 1), 0.0)
    return l, l ** 3


def measures(n: np.ndarray, mean: float | None = None) -> dict[str, float]:
    """mass, l and V (``heap_size``), the largest face slope, peaks above ``mean``."""
    d = n.astype(np.float64)
    mass = float(d.sum())
    l, V = heap_size(mass, (d * d).sum())
    mean = n.dtype.type(mass / n.size if mean is None else mean)
    peaks = int((local_maxima(n) & (n > mean)).sum())
    return {"mass": mass, "l": float(l), "V": float(V), "max_slope": max_slope(n), "peaks": peaks}
