"""Simulation: the quickstart, relaxation invariants, batched replicas, state."""

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import reference as ref

from helpers import EXPLICIT, diagonal_over_axis_radius, python_child, random_field

# the loop-layout, lane, cap and check-interval tests below hold the explicit scheme's kernels
# (EXPLICIT; the super steps' own: tests/test_rkl.py); the rest run the default scheme


def test_quickstart():
    sim = th.Simulation((80, 80), th.ModelParams(tapping_intensity=16.8), seed=1)
    n0 = sim.heights()
    assert n0.shape == (80, 80) and n0.dtype == np.float32
    # the paper's initial state: uniform [0, 5], relaxed
    assert ref.max_slope(n0) <= sim.model.critical_slope + sim.solver.slope_tolerance + 1e-6
    history = sim.run(taps=30)
    assert set(th.simulation.MEASURES) <= set(history)
    assert all(v.shape == (30,) for v in history.values())
    np.testing.assert_array_equal(history["k"], np.arange(1, 31))
    assert history["V"][-1] > 3 * history["V"][0]                   # it coarsens
    mass = history["mass"]
    assert np.abs(mass - n0.astype(np.float64).sum()).max() < 1e-5 * mass[0]
    n = sim.heights()
    assert n.shape == (80, 80) and n.min() >= 0


def test_tap_relax_step_on_their_own(rng):
    sim = th.Simulation((24, 24), th.ModelParams(tapping_intensity=16.8), seed=2)
    assert sim.k == 0
    sim.tap()
    assert sim.k == 1
    iters = sim.relax()
    assert isinstance(iters, int) and iters > 0
    assert sim.relax() == 0              # relaxed already
    assert isinstance(sim.step(), int) and sim.k == 2
    field = random_field(rng, (24, 24))
    sim.set_heights(field)
    np.testing.assert_array_equal(sim.heights(), field)


@pytest.mark.parametrize("kind", ["uniform", "smooth"])
def test_relaxed_field_invariants(rng, kind):
    n = random_field(rng, (40, 30), kind, scale=20.0)
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=10.0), initial=n)
    sim.relax()
    h = sim.heights()
    sc, tol = sim.model.critical_slope, sim.solver.slope_tolerance
    assert ref.max_slope(h) <= sc + tol
    assert h.astype(np.float64).sum() == pytest.approx(n.astype(np.float64).sum(), rel=1e-6)
    assert h.max() <= n.max() and h.min() >= 0


def test_relaxed_lone_column_is_round_not_a_diamond():
    N = 121
    n = np.zeros((N, N), np.float32)
    n[60, 60] = 3000.0
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0), initial=n)
    sim.relax()
    assert diagonal_over_axis_radius(sim.heights(), 60) == pytest.approx(1.0, abs=0.10)


def test_iteration_cap_warns_and_keeps_mass():
    n = np.zeros((32, 32), np.float32)
    n[16, 16] = 500.0
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0),
                        th.SolverParams(max_iterations=20, check_interval=4), initial=n)
    with pytest.warns(th.RelaxationWarning, match="max_iterations = 20"):
        iterations = sim.relax()
    assert iterations == 20
    assert sim.heights().astype(np.float64).sum() == pytest.approx(500.0, rel=1e-6)


@pytest.mark.parametrize("scheme", ["explicit", "rkl1"])
def test_a_cap_met_by_the_last_pass_is_no_warning(scheme):
    """max_iterations exactly the passes a relaxation needs: the last pass met the stop
    rule, though no check followed it, so nothing is said; half of them is said."""
    import warnings
    n = np.zeros((32, 32), np.float32)
    n[16, 16] = 200.0
    solver = th.SolverParams(scheme=scheme, check_interval=16)
    need = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0), solver, initial=n).relax()
    with warnings.catch_warnings():
        warnings.simplefilter("error", th.RelaxationWarning)
        sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0), solver.replace(max_iterations=need),
                            initial=n)
        assert sim.relax() == need
    cut = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0), solver.replace(max_iterations=need // 2),
                        initial=n)
    with pytest.warns(th.RelaxationWarning, match=f"max_iterations = {need // 2}"):
        cut.relax()


@pytest.mark.parametrize("cap", [1, 3, 7])
def test_iteration_cap_is_exact_in_every_layout(cap):
    """A relaxation capped at max_iterations runs exactly that many iterations, odd caps
    included, and stops at the same field in every loop layout, with and without lanes."""
    from taichi_heaplets.kernels import avalanche as av
    n = np.zeros((3, 32, 20), np.float32)
    n[:, 16, 10] = [500.0, 300.0, 200.0]
    fields = []
    for relax, lanes in [(av.SERIAL, 0), (av.SERIAL, None), (av.ROWS, 0), (av.ROWS, None), (av.REPLICAS, None),
                         (av.SITES, None)]:
        sim = th.Simulation((32, 20), th.ModelParams(tapping_intensity=1.0),
                            EXPLICIT.replace(max_iterations=cap, check_interval=4), replicas=3, initial=n)
        sim.set_layout(sim.plan.layout, relax, lanes)
        with pytest.warns(th.RelaxationWarning, match=f"max_iterations = {cap}"):
            np.testing.assert_array_equal(sim.relax(), [cap] * 3)
        fields.append(sim.heights())
    for other in fields[1:]:
        np.testing.assert_array_equal(fields[0], other)


def test_result_does_not_depend_on_the_check_interval(rng):
    n = random_field(rng, (20, 20), "uniform", scale=10)
    out = []
    for k in (1, 4, 16):
        sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=5.0), EXPLICIT.replace(check_interval=k),
                            initial=n)
        out.append((sim.relax(), sim.heights()))
    for iters, h in out[1:]:
        assert iters == out[0][0]
        np.testing.assert_array_equal(h, out[0][1])


def test_batched_replicas_match_separate_runs():
    models = [th.ModelParams(tapping_intensity=a) for a in (6.0, 16.8, 14.4)]
    seeds = [3, 8, 21]
    batch = th.Simulation((24, 20), models, seed=seeds)
    assert batch.batched and batch.heights().shape == (3, 24, 20)
    hb = batch.run(taps=4)
    assert hb["V"].shape == (4, 3)
    for r, (m, s) in enumerate(zip(models, seeds)):
        alone = th.Simulation((24, 20), m, seed=s)
        ha = alone.run(taps=4)
        np.testing.assert_array_equal(batch.heights(r), alone.heights())
        np.testing.assert_array_equal(hb["iterations"][:, r], ha["iterations"])


def test_replicas_argument_gives_consecutive_seeds():
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=3.0), seed=5, replicas=3)
    assert sim.seeds == [5, 6, 7] and sim.heights().shape == (3, 8, 8)
    with pytest.raises(ValueError, match="may differ only in tapping_intensity"):
        th.Simulation((8, 8), [th.ModelParams(tapping_intensity=3.0), th.ModelParams(3.0, hop_scale=1.0)])


def test_state_round_trip_continues_identically():
    sim = th.Simulation((20, 20), th.ModelParams(tapping_intensity=16.8), seed=4)
    sim.run(taps=2)
    copy = th.Simulation.from_state(sim.state())
    sim.run(taps=3)
    copy.run(taps=3)
    assert copy.k == sim.k == 5
    np.testing.assert_array_equal(copy.heights(), sim.heights())


@pytest.mark.parametrize("shape, message", [
    ((0, 5), "shape[0] (N) = 0 is out of range; allowed: integers in [1, 32768]"),
    ((5, -1), "shape[1] (M) = -1 is out of range; allowed: integers in [1, 32768]"),
    ("big", "shape = 'big' is not allowed; give (N, M) or N, with N, M >= 1"),
])
def test_bad_shapes(shape, message):
    with pytest.raises(ValueError) as e:
        th.Simulation(shape, th.ModelParams(tapping_intensity=1.0))
    assert str(e.value) == message


@pytest.mark.parametrize("field, message", [
    (np.full((4, 4), np.nan), "heights: 16 non-finite value(s), first nan at (0, 0); heights must be finite and >= 0"),
    (np.full((4, 4), -1.0), "heights: 16 negative value(s), first -1.0 at (0, 0); heights must be >= 0"),
    (np.ones((4, 5)), "heights: shape (4, 5) does not match the lattice; expected (4, 4)"),
    (np.ones((4, 4), dtype=complex), "heights: dtype complex128 is not allowed; give float32, float64 or an integer array"),
])
def test_bad_heights(field, message):
    with pytest.raises(ValueError) as e:
        th.Simulation((4, 4), th.ModelParams(tapping_intensity=1.0), initial=field)
    assert str(e.value) == message


def test_a_wrong_solver_or_replica_is_named():
    with pytest.raises(ValueError) as e:
        th.Simulation((4, 4), th.ModelParams(tapping_intensity=1.0), {"dt_safety": 1})
    assert str(e.value) == "solver must be a SolverParams, got dict {'dt_safety': 1}"
    sim = th.Simulation((4, 4), [th.ModelParams(tapping_intensity=a) for a in (1.0, 2.0)])
    np.testing.assert_array_equal(sim.heights(1), sim.heights()[1])
    for bad, message in ((2, "replica = 2 is out of range; allowed: integers in [0, 1]"),
                         (-1, "replica = -1 is out of range; allowed: integers in [0, 1]"),
                         (0.5, "replica must be an integer, got 0.5")):
        with pytest.raises(ValueError) as e:
            sim.heights(bad)
        assert str(e.value) == message


def test_float64_relaxation_conserves_mass_to_round_off(f64, rng):
    n = random_field(rng, (30, 30), "uniform", dtype=np.float64, scale=20)
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=10.0), initial=n)
    assert sim.heights().dtype == np.float64
    sim.relax()
    assert sim.heights().sum() == pytest.approx(n.sum(), rel=1e-13)


@pytest.mark.parametrize("shape, rule, replicas", [((20, 18), "nearest", None), ((1, 7), "nearest", None),
                                                   ((12, 10), "window", 3), ((12, 10), "ascent", 3)])
def test_loop_layouts_give_the_same_field(shape, rule, replicas):
    """Kernels run one site per thread on GPUs, one row per thread on CPUs, and every
    loop on one thread for small CPU lattices; all are run here on the CPU and must
    give the same field bit for bit, for every peak rule and for a batch."""
    from taichi_heaplets.kernels import avalanche as av
    fields = []
    for layout in (av.ROWS, av.SERIAL, av.SITES, av.REPLICAS):
        sim = th.Simulation(shape, th.ModelParams(tapping_intensity=16.8, peak_rule=rule), EXPLICIT, seed=6,
                            replicas=replicas)
        sim.set_layout(layout)
        h = sim.run(taps=3)
        fields.append((sim.heights(), h["iterations"], h["unstable_fraction"], h["peaks"]))
    for other in fields[1:]:
        np.testing.assert_array_equal(fields[0][0], other[0])
        for a, b in zip(fields[0][1:], other[1:]):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("shape, replicas", [((16, 12), None), ((32, 20), None), ((6, 5), None), ((12, 10), 3),
                                             ((80, 16), 4)])
def test_lanes_give_the_same_field(shape, replicas, precision):
    """The relaxation on lanes (stripes of rows side by side in vectors; here 16, 8, 4 and
    2 lanes, stripes of one row to ten, a batch, every in-thread and row layout) gives
    the plain relaxation's field and iteration counts bit for bit, in both precisions
    (f32 with its rounding remainders)."""
    from taichi_heaplets.kernels import avalanche as av
    if th.backend.current().is_gpu:
        pytest.skip("GPU: no lanes")
    runs = []
    for relax, lanes in [(av.SERIAL, 0), (av.SERIAL, None), (av.ROWS, None), (av.REPLICAS, None)]:
        sim = th.Simulation(shape, th.ModelParams(tapping_intensity=16.8), EXPLICIT, seed=2, replicas=replicas)
        sim.set_layout(sim.plan.layout, relax, lanes)
        assert (sim.plan.lanes > 0) == (lanes is None)
        h = sim.run(taps=3)
        runs.append((sim.heights(), h["iterations"], h["mass"]))
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            np.testing.assert_array_equal(a, b)


def test_lanes_follow_the_rows():
    """The most lanes (up to the backend's) that divide the rows; none when no two do."""
    from taichi_heaplets.kernels.launch import lanes_for
    b = th.backend.current()
    if b.is_gpu:
        pytest.skip("GPU: no lanes")
    assert b.lanes == 16
    assert [lanes_for(b, N) for N in (80, 96, 20, 6, 7, 1, 1024)] == [16, 16, 4, 2, 0, 0, 16]
    # a CPU that Taichi fell back to from a GPU arch runs without vectors: no lanes
    assert th.backend.Backend(arch="x64", precision="f32", threads=None, requested="gpu").lanes == 0
    sim = th.Simulation((32, 20), th.ModelParams(tapping_intensity=1.0), initial=np.ones((32, 20)))
    for lanes in (3, 64, 1):           # no divisor of the rows; a power of two past them; one lane
        with pytest.raises(ValueError) as e:
            sim.set_layout(sim.plan.layout, sim.plan.relax_layout, lanes)
        assert str(e.value) == (f"lanes = {lanes} must be a power of two from 2 that divides N = 32, "
                                "and needs a CPU layout")
    sim = th.Simulation((48, 20), th.ModelParams(tapping_intensity=1.0), initial=np.ones((48, 20)))
    with pytest.raises(ValueError, match="lanes = 6 must be a power of two from 2 that divides N = 48"):
        sim.set_layout(sim.plan.layout, sim.plan.relax_layout, 6)


def test_cpu_loop_layouts_follow_the_size():
    """Small lattices run on one thread, large ones a row per thread, batches of small
    lattices a replica per thread; the loops over rows or replicas are padded so that
    Taichi cuts them into a chunk per thread at least."""
    from taichi_heaplets.kernels import avalanche as av
    from taichi_heaplets.kernels.lattice import TAICHI_MIN_CHUNK, loop_chunks
    from taichi_heaplets.kernels.launch import (LANES_REPLICA_MIN_SITES, LANES_SERIAL_MAX_SITES, REPLICA_MIN_SITES,
                                                SERIAL_MAX_SITES, loop_layout)
    if th.backend.current().is_gpu:
        pytest.skip("GPU: one site per thread at every size")
    if th.backend.current().cpu_threads < 2:
        pytest.skip("one CPU thread: every layout is serial")
    flat = th.ModelParams(tapping_intensity=1.0)

    def layout(shape, replicas=None):
        n = np.ones(shape if replicas is None else (replicas, *shape), dtype=np.float32)
        return th.Simulation(shape, flat, replicas=replicas, initial=n).plan

    assert layout((16, 16)).layout == av.SERIAL
    n = 2 * (int(SERIAL_MAX_SITES ** 0.5) // 2 + 1)     # just above, and even: lanes for the relaxation
    large = layout((n, n))
    assert large.layout == av.ROWS
    assert n * large.row_spread >= TAICHI_MIN_CHUNK * loop_chunks(av.ROWS)
    assert layout((16, 16), replicas=4).layout == av.SERIAL
    side = int((REPLICA_MIN_SITES / 4) ** 0.5) + 1
    batch = layout((side, side), replicas=4)
    assert batch.layout == av.REPLICAS
    assert 4 * batch.relax_spread >= TAICHI_MIN_CHUNK * loop_chunks(av.REPLICAS, replicas=True)
    assert layout((n, n), replicas=1).layout == av.ROWS
    # the relaxation on lanes: in-thread up to far larger lattices, a replica per thread
    # for smaller batches
    assert large.lanes and large.relax_layout == av.SERIAL
    side = 16 * (int(LANES_SERIAL_MAX_SITES ** 0.5) // 16 + 1)
    assert loop_layout(th.backend.current(), 1, side * side, 16) == av.ROWS
    side = int((LANES_REPLICA_MIN_SITES / 4) ** 0.5) + 1
    assert layout((side, side), replicas=4).relax_layout == av.REPLICAS
    assert layout((16, 16), replicas=4).relax_layout == av.SERIAL


def test_measures_do_not_depend_on_the_thread_count():
    code = """
import json, sys, taichi_heaplets as th
th.init(arch="cpu", threads={threads})
sim = th.Simulation((48, 40), th.ModelParams(tapping_intensity=16.8), seed=3)
h = sim.run(taps=2)
sys.stdout.write(json.dumps({{k: v.tolist() for k, v in h.items() if k != "seconds"}}))
"""
    import json
    out = [json.loads(python_child(code.format(threads=t)).stdout.strip().splitlines()[-1]) for t in (1, 2)]
    assert out[0] == out[1]


def test_replicas_that_are_one_run_twice_are_said():
    """Two replicas of the same seed, model and initial state are the same run: said once,
    naming them; replicas that differ in any of the three are not."""
    import warnings
    with pytest.warns(UserWarning, match=r"^replicas 0 and 2 have the same seed \(1\), model and initial state: "
                                         r"they are one run twice") as said:
        th.Simulation(12, th.ModelParams(tapping_intensity=12.0), seed=[1, 2, 1])
    assert len(said) == 1 and said[0].filename == __file__
    own = np.random.default_rng(0).uniform(0, 5, (2, 12, 12))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        th.Simulation(12, th.ModelParams(tapping_intensity=12.0), seed=[1, 2, 3])
        th.Simulation(12, [th.ModelParams(tapping_intensity=12.0), th.ModelParams(tapping_intensity=8.0)], seed=[1, 1])
        th.Simulation(12, th.ModelParams(tapping_intensity=12.0), seed=[5, 5], initial=own)
