"""Each deterministic kernel against its NumPy twin, on the CPU backend."""
import math

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import reference as ref
from taichi_heaplets.kernels import tap as tapk

from helpers import EXPLICIT, SHAPES, one_iteration, random_field

th.init(arch="cpu")


def make(shape, initial, **model):
    """A Simulation under the explicit scheme, whose kernels these tests hold against their
    twins (the super steps': tests/test_rkl.py)."""
    model.setdefault("tapping_intensity", 10.0)
    return th.Simulation(shape, th.ModelParams(**model), EXPLICIT, initial=initial)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("kind", ["uniform", "plateaus", "smooth"])
@pytest.mark.parametrize("rule", ["nearest", "window", "ascent"])
def test_peak_heights_match_reference(rng, shape, kind, rule):
    n = random_field(rng, shape, kind)
    sim = make(shape, n, peak_rule=rule, peak_radius=2 if rule == "window" else 1)
    got = sim.peak_heights()
    want = ref.peak_heights(n, rule, 2 if rule == "window" else 1)
    np.testing.assert_array_equal(got, want)
    assert (got >= n).all()


@pytest.mark.parametrize("shape", [(5, 12), (9, 4)])
def test_a_window_wider_than_the_lattice_is_the_whole_lattice(rng, shape):
    """peak_radius past half a side wraps the window onto itself: n_T is the largest n of
    the sites it reaches, the same for every radius past half of both sides (the kernel
    stops there; a window of radius 1000 took (2001)^2 reads a site)."""
    n = random_field(rng, shape, "uniform")
    whole = max(shape) // 2
    want = np.full(shape, n.max(), np.float32)
    for radius in (whole, whole + 1, 1000):
        sim = make(shape, n, peak_rule="window", peak_radius=radius)
        np.testing.assert_array_equal(sim.peak_heights(), want)
        np.testing.assert_array_equal(ref.peak_heights(n, "window", radius), want)
    short = min(shape) // 2 + 1              # whole along the short side alone: the twin's own loops
    np.testing.assert_array_equal(make(shape, n, peak_rule="window", peak_radius=short).peak_heights(),
                                  ref.peak_heights(n, "window", short))


def test_nearest_peak_is_really_the_nearest():
    n = np.zeros((9, 11), np.float32)
    n[2, 2] = 5.0          # a peak
    n[6, 8] = 3.0          # another, lower one
    n[n == 0] = 0.0
    sim = make(n.shape, n)
    top = sim.peak_heights()
    # on the zero plateau every site is a local maximum of its own (n >= neighbours)
    # except the neighbours of the two peaks, which look to their nearest peak
    assert top[2, 3] == 5.0 and top[6, 7] == 3.0 and top[0, 0] == 0.0


def cones(shape, tops):
    """Cones of slope 1 on the torus, one per (i, j, height): their tips are the only maxima."""
    N, M = shape
    ii, jj = np.indices(shape)
    n = np.zeros(shape)
    for i, j, h in tops:
        di = np.minimum(np.abs(ii - i), N - np.abs(ii - i))
        dj = np.minimum(np.abs(jj - j), M - np.abs(jj - j))
        n = np.maximum(n, h - np.sqrt(di ** 2 + dj ** 2))
    return n.astype(np.float32)


@pytest.mark.parametrize("tops", [
    [(3, 4, 40.0)],                                      # one peak: most columns hold none
    [(0, 0, 30.0), (20, 30, 28.0), (47, 39, 25.0)],      # tips on the edges: gaps wrap both ways
    [(10, 10, 30.0), (10, 20, 29.0), (30, 15, 29.5)],    # a column of sites equidistant from two tips
])
def test_nearest_peak_of_sparse_peaks_matches_reference(tops):
    """Few peaks far apart (late heaps): the column gaps and the row search must reach
    across most of the lattice, wrap on the torus, and break ties by height."""
    n = cones((48, 40), tops)
    sim = make(n.shape, n)
    np.testing.assert_array_equal(sim.peak_heights(), ref.peak_heights(n, "nearest"))


@pytest.mark.parametrize("layout", ["SERIAL", "ROWS", "SITES"])
def test_nearest_peak_column_scan_in_blocks_and_layouts(layout):
    """The column scan walks blocks of columns row by row (lattice.COLUMN_BLOCK of them on
    CPUs, one on GPUs): 150 columns make two whole blocks and a part; tips in one column,
    equidistant above and below a row (the higher wins, whichever side it is on), across
    the ring's seam, and columns without a maximum, in every loop layout."""
    from taichi_heaplets.kernels import lattice
    assert 150 > 2 * lattice.COLUMN_BLOCK
    tops = [(4, 70, 90.0), (24, 70, 91.0),     # row 14 of column 70: 10 from each, the lower above
            (30, 140, 93.0), (10, 140, 92.0),  # row 20 of column 140: 10 from each, the higher below
            (2, 3, 95.0), (45, 3, 96.0)]       # gaps across the seam (rows 47, 0, 1)
    n = cones((48, 150), tops)                 # tall enough that the tips are the only maxima
    assert (ref.peak_heights(n, "nearest") == n).sum() == len(tops)
    sim = make(n.shape, n)
    sim.set_layout(getattr(lattice, layout))
    np.testing.assert_array_equal(sim.peak_heights(), ref.peak_heights(n, "nearest"))


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_nearest_peak_on_lanes_is_the_plain_kernels_and_the_twins(rng, precision):
    """n_T by "nearest" on the relaxation's lifted buffers (16, 8, 4 and 2 lanes: stripes of
    3 to 24 rows), in the serial and the row layout, in a batch: one tip, whose column
    gaps cross every stripe and the ring's seam, most columns holding no maximum; tips on
    the edges; plateaus; a smooth field. The same as the plain kernel's and the twin's,
    bit for bit."""
    from taichi_heaplets.kernels import lattice
    if th.backend.current().is_gpu:
        pytest.skip("GPU: no lanes")
    shape = (48, 40)
    fields = np.stack([cones(shape, [(3, 4, 40.0)]), cones(shape, [(0, 0, 30.0), (20, 30, 28.0), (47, 39, 25.0)]),
                       random_field(rng, shape, "plateaus"), random_field(rng, shape, "smooth")])
    for layout, lanes in [(lattice.SERIAL, 16), (lattice.SERIAL, 8), (lattice.SERIAL, 4), (lattice.SERIAL, 2),
                          (lattice.SERIAL, 0), (lattice.ROWS, 16)]:
        sim = th.Simulation(shape, th.ModelParams(tapping_intensity=10.0), EXPLICIT, replicas=4, initial=fields)
        sim.set_layout(layout, layout, lanes)
        assert sim.plan.lifted_tap == (lanes > 0)
        assert len(sim._peak_scratch) == 0        # built on lanes: no scratch of its own until a plain search
        got = sim.peak_heights()
        assert len(sim._peak_scratch) == (0 if lanes else 3)
        for r in range(4):
            n = sim.heights()[r]
            np.testing.assert_array_equal(got[r], ref.peak_heights(n, "nearest"), err_msg=f"{layout} {lanes} {r}")


def test_nearest_peak_of_a_batch_matches_reference(rng):
    fields = np.stack([cones((24, 30), [(5, 5, 20.0), (18, 22, 19.0)]), random_field(rng, (24, 30), "smooth"),
                       cones((24, 30), [(12, 29, 15.0)])])
    sim = th.Simulation((24, 30), th.ModelParams(tapping_intensity=10.0), replicas=3, initial=fields)
    got = sim.peak_heights()
    for r in range(3):
        np.testing.assert_array_equal(got[r], ref.peak_heights(fields[r], "nearest"))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("reading", ["figures", "printed"])
def test_take_off_velocity_matches_reference(rng, shape, reading):
    n = random_field(rng, shape, "uniform")
    n.flat[0] = 0.5   # a thin site, n <= 1
    model = th.ModelParams(tapping_intensity=12.0, intensity_reading=reading)
    sim = th.Simulation(shape, model, initial=n)
    top = sim.peak_heights()
    import taichi as ti

    def device(a):
        d = ti.ndarray(ti.f32, shape=a.shape)
        d.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
        return d
    dv = ti.ndarray(ti.f32, shape=sim.shape)
    p_sin = model.screening * math.sin(model.angle_of_repose)
    mean = float(n.astype(np.float64).mean())
    tapk.dv_field(device(n[None]), device(top[None]), device(np.array([model.effective_intensity(mean)])), dv, p_sin)
    want = ref.take_off_velocity(n, top, model.effective_intensity(mean), p_sin)
    np.testing.assert_allclose(dv.to_numpy()[0], want, rtol=2e-6, atol=2e-5)
    peaks = top == n
    assert (dv.to_numpy()[0][peaks] > 0).all() or model.tapping_intensity == 0


def test_intensity_readings_differ_by_mean_thickness():
    m = th.ModelParams(tapping_intensity=6.0)
    assert m.effective_intensity(2.5) == pytest.approx(15.0)
    assert m.replace(intensity_reading="printed").effective_intensity(2.5) == pytest.approx(6.0)


@pytest.mark.parametrize("shape", SHAPES)
def test_one_avalanche_iteration_matches_reference(rng, shape):
    n = random_field(rng, shape, "uniform")
    sim = make(shape, n)
    sc = sim.model.critical_slope
    want, done, _ = ref.avalanche_iteration(n, sim.model.beta, sc * sc, (sc + sim.solver.slope_tolerance) ** 2,
                                            sim.solver.dt_safety)
    assert one_iteration(sim) == done
    np.testing.assert_allclose(sim.heights(), want, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("kind", ["smooth", "thick"])
def test_relaxation_matches_reference(rng, shape, kind):
    """The explicit relaxation and its twin, bit for bit and pass for pass, float32's
    rounding remainders carried in both: on a layer of 1e6 grains a site, where a twin
    without them never met the stop rule in 200 000 passes (the kernels: about 1000)."""
    n = random_field(rng, shape, "smooth") if kind == "smooth" else \
        (1e6 * (1 + 1e-3 * rng.random(shape))).astype(np.float32)
    sim = make(shape, n)
    iters = sim.relax()
    want, want_iters = ref.relax(n, sim.model, sim.solver)
    np.testing.assert_array_equal(sim.heights(), want)
    assert iters == want_iters


@pytest.mark.parametrize("shape", SHAPES)
def test_measures_match_reference(rng, shape):
    n = random_field(rng, shape, "plateaus")
    sim = make(shape, n)
    got = {k: v[0] for k, v in sim.measure().items()}
    want = ref.measures(n, sim.mean_thickness[0])
    for key in ("mass", "l", "V", "max_slope"):
        assert got[key] == pytest.approx(want[key], rel=1e-6, abs=1e-9), key
    assert got["peaks"] == want["peaks"]
    assert got["min"] == n.min() and got["max"] == n.max() and got["nonfinite"] == 0


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("shape", [(2, 3), (16, 16), (12, 20), (64, 48)])
@pytest.mark.parametrize("A", [4.0, 16.8, 1000.0])
def test_scatter_matches_reference(rng, shape, A, precision):
    """Grain for grain, bit for bit: a hop's direction is a polynomial (no library cos/sin),
    so kernel and twin land every grain on the same site."""
    dtype = np.float64 if precision == "f64" else np.float32
    n = random_field(rng, shape, "smooth", dtype=dtype)
    model = th.ModelParams(tapping_intensity=A)
    sim = th.Simulation(shape, model, initial=n, seed=7)
    sim.tap()
    want, unstable = ref.tap(n, model, seed=7, tap_index=1, mean=float(sim.mean_thickness[0]))
    assert sim.unstable_sites()[0] == unstable > 0
    np.testing.assert_array_equal(sim.heights(), want)


@pytest.mark.filterwarnings("ignore:the next tap's hops")      # A = 1e7: hops past float32's resolution, on purpose
@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("shape, A", [((16, 16), 12.0), ((12, 37), 16.8), ((24, 64), 1e7), ((3, 5), 12.0)])
def test_the_scatter_in_blocks_of_lanes_is_the_scatter_site_by_site(monkeypatch, rng, shape, A, precision):
    """A row's sites in blocks of ``tap.block_width`` lanes (the random numbers, directions
    and landings of a block's grains as vectors) land every grain where the site-by-site
    scatter does: the same field and count bit for bit, with blocks and a rest of columns
    (37 = 2 x 16 + 5 in float32), none (3 x 5), and hops of some 10^13 sites (A = 1e7),
    whose landings pass 2**24 and take the landing's rounding paths."""
    from taichi_heaplets.kernels import tap as tapk
    if th.backend.current().is_gpu:
        pytest.skip("GPU: a site per thread, no blocks")
    dtype = np.float64 if precision == "f64" else np.float32
    n = random_field(rng, shape, "smooth", dtype=dtype)
    model = th.ModelParams(tapping_intensity=A)
    fields = []
    for width in (None, 0):
        if width is not None:
            monkeypatch.setattr(tapk, "block_width", lambda backend: width)
        sim = th.Simulation(shape, model, initial=n, seed=11)
        assert (tapk.block_width(sim.backend) > 0) == (width is None)
        for _ in range(3):
            sim.tap()
        fields.append((sim.heights(), sim.unstable_sites()[0]))
    np.testing.assert_array_equal(fields[0][0], fields[1][0])
    assert fields[0][1] == fields[1][1] > 0


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_a_hops_direction_is_its_twins_bit_for_bit_and_near_the_exact_cos_and_sin(precision):
    """``rng.direction`` against ``reference.direction`` bit for bit over hashed keys and
    counters, and ``rng.turn`` against ``reference.direction_of`` at all 2**24 directions,
    the quarter turns' edges included; the twin against the exact cos and sin there
    (float32: 1.1e-7, below the 3.8e-7 of the library's cos of a rounded float32 angle;
    float64: 7e-16), and cos² + sin² = 1 as closely."""
    import taichi as ti
    from taichi_heaplets.kernels import rng as rngk
    dtype = np.float64 if precision == "f64" else np.float32
    real = ti.f64 if precision == "f64" else ti.f32
    keys = np.arange(4096, dtype=np.uint32) * np.uint32(2654435761)
    counters = np.arange(4096, dtype=np.uint32) % np.uint32(7)

    @ti.kernel
    def draw(key: ti.types.ndarray(), counter: ti.types.ndarray(), c: ti.types.ndarray(), s: ti.types.ndarray()):
        for i in key:
            c[i], s[i] = rngk.direction(key[i], counter[i])

    arrays = [ti.ndarray(ti.u32, 4096), ti.ndarray(ti.u32, 4096), ti.ndarray(real, 4096), ti.ndarray(real, 4096)]
    arrays[0].from_numpy(keys)
    arrays[1].from_numpy(counters)
    draw(*arrays)
    want_c, want_s = ref.direction(keys, counters, dtype)
    np.testing.assert_array_equal(arrays[2].to_numpy(), want_c)
    np.testing.assert_array_equal(arrays[3].to_numpy(), want_s)
    quarters = (ref.bits24(keys, counters).astype(np.int64) + (1 << 21)) >> 22
    assert set(quarters.tolist()) == {0, 1, 2, 3, 4}

    @ti.kernel
    def turns(c: ti.types.ndarray(), s: ti.types.ndarray()):
        for k in c:
            c[k], s[k] = rngk.turn(k)

    k = np.arange(1 << 24)
    c, s = ref.direction_of(k, dtype)
    got = ti.ndarray(real, 1 << 24), ti.ndarray(real, 1 << 24)
    turns(*got)
    np.testing.assert_array_equal(got[0].to_numpy(), c)
    np.testing.assert_array_equal(got[1].to_numpy(), s)
    angle = 2 * np.pi * k / 2 ** 24
    bound = 1.2e-7 if precision == "f32" else 1e-15
    assert np.abs(c - np.cos(angle)).max() < bound and np.abs(s - np.sin(angle)).max() < bound
    assert np.abs(c.astype(np.float64) ** 2 + s.astype(np.float64) ** 2 - 1).max() < 2 * bound
