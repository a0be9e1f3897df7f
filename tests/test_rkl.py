"""The relaxations by super time steps (kernels.rkl: schemes "rkl2" and "rkl1"): their
NumPy twin bit for bit, the relaxed-field invariants, identity across loop layouts,
lanes, thread counts and batches, and fewer stencil passes than the explicit scheme."""
import math

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import reference as ref
from taichi_heaplets.kernels import rkl

from helpers import EXPLICIT, diagonal_over_axis_radius, python_child

RKL2 = th.SolverParams(scheme="rkl2")
#: every scheme of super steps; the tests that take ``scheme`` run each
SUPER = rkl.SUPER_STEP_SCHEMES


def tapped_state(shape=(24, 24), A=12.0, taps=6, seed=4):
    """A field right after a tap, with heaps, as every relaxation of a run starts (taps
    relaxed by the explicit scheme, so the fields do not move with the default scheme)."""
    sim = th.Simulation(shape, th.ModelParams(tapping_intensity=A), EXPLICIT, seed=seed)
    for _ in range(taps):
        sim.step()
    sim.tap()
    return sim.heights()


def test_scheme_is_validated():
    with pytest.raises(ValueError, match="scheme = 'implicit' is not allowed"):
        th.SolverParams(scheme="implicit")
    assert th.SolverParams().scheme == "rkl1"


@pytest.mark.parametrize("scheme", SUPER)
def test_stage_table_is_rkl2_or_rkl1(scheme):
    """The weights of each stage add up to one (mass), and the super step's stability
    polynomial is second order for RKL2 rows, first order for RKL1 ones (rkl1's tail): on
    a linear mode L y = -lam y, one super step of the table's recurrence multiplies y by
    1 - z + z^2/2 + O(z^3), z = lam tau, or by RKL1's Legendre polynomial P_s(1 - w1 z) =
    1 - z + (s - 1)(s + 2) / (4 s (s + 1)) z^2 + O(z^3), an RKL1 row taking half the stable
    length of ROW_STAGES' stages in fewer (row_stages); stable over the super step's range,
    and over the upper three quarters of the range (modes the flow damps by e^-2 or more) an
    RKL1 row keeps 0.45 of a mode at most, where an RKL2 row keeps nearly all of some."""
    t = rkl.stage_table(scheme)
    stages = rkl.row_stages(scheme)
    assert t.shape[0] == len(stages) and stages[rkl.START_ROW] == rkl.START_STAGES
    assert [t[k, 0, rkl.STAGE_COUNT] for k in range(len(stages))] == list(stages)

    def amplification(k, s, z):
        """The recurrence as the kernels and the twin run it: stage 2 reads D_1 where D_0 would
        be (the table's nu_2 = 0 stands for D_0 = 0)."""
        mt1 = t[k, 1, 0]
        d = -mt1 * z                              # increments of y0 = 1, tau = 1
        d_prev = d
        for j in range(2, s + 1):
            mt, mu, nu, g = t[k, j]
            d_prev, d = d, (mu * d + nu * d_prev) + g * (-mt1 * z) + mt * (-z * (1 + d))
        return 1 + d

    for k, s in enumerate(stages):
        first_order = t[k, 0, rkl.FIRST_ORDER] == 1.0
        assert first_order == (scheme == "rkl1" and k != rkl.START_ROW)
        if first_order:     # half the stable length of the row's former stages, in fewer
            q = rkl.ROW_STAGES[k]
            assert s < q and t[k, 0, 0] == (q * q + q) / 4 <= (s * s + s) / 2
        z = 1e-3
        second = (s - 1) * (s + 2) / (4 * s * (s + 1)) if first_order else 0.5
        assert amplification(k, s, z) == pytest.approx(1 - z + second * z * z, abs=1e-8)
        # stable wherever the explicit step (z = lam dt <= 2) is: z up to 2 x the length
        amp = [abs(amplification(k, s, z)) for z in np.linspace(0, 2 * t[k, 0, 0], 400)]
        assert max(amp) <= 1.0 + 1e-12
        stiff = max(amp[100:])
        if first_order:
            assert stiff <= 0.45
        elif s >= 4:
            assert stiff >= 0.9


def test_the_start_is_two_stage_super_steps_where_no_face_is_far_above_s_c():
    """The first START_PASSES passes are START_STAGES-stage super steps, explicit steps
    where a face is steeper than s_c + START_BELOW (a column far above its neighbours);
    after them the excess table's super steps (of 4 stages or more) and explicit ones."""
    assert rkl.START_STAGES == 2 and rkl.START_STAGES not in [s for _e, s in rkl.STAGE_TABLE]
    model = th.ModelParams(tapping_intensity=12.0)
    stats = {}
    _n, passes = ref.relax_rkl2(tapped_state().astype(np.float64), model, RKL2, stats)
    done, start, later = 0, [], []
    for s in stats["stages"]:
        (start if done < rkl.START_PASSES else later).append(s)
        done += s
    assert passes > rkl.START_PASSES and done == passes
    explicit = start.index(rkl.START_STAGES)            # the spikes of landed grains first
    assert set(start[:explicit]) <= {1} and set(start[explicit:]) == {rkl.START_STAGES}
    assert sum(start) in (rkl.START_PASSES, rkl.START_PASSES + 1)     # the last may end one pass after
    assert rkl.START_STAGES not in later and max(later) >= 4
    column = np.ones((16, 16))
    column[8, 8] = 1.0 + model.critical_slope + rkl.START_BELOW + 1.0     # one face steeper than s_c + 3
    stats = {}
    ref.relax_rkl2(column, model, RKL2, stats)
    first = stats["stages"][:stats["stages"].index(rkl.START_STAGES)]
    assert first and set(first) == {1}
    sim = th.Simulation(column.shape, model, RKL2, initial=column.astype(np.float32))
    twin, twin_passes = ref.relax_rkl2(column.astype(np.float32), model, RKL2)
    assert sim.relax() == twin_passes
    np.testing.assert_array_equal(sim.heights(), twin)


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("cap", [None, 1, 9, 40])
@pytest.mark.parametrize("scheme", SUPER)
def test_matches_the_numpy_twin_bit_for_bit(precision, cap, scheme):
    n = tapped_state()
    solver = th.SolverParams(scheme=scheme, max_iterations=cap or 200_000)
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=12.0), solver, initial=n)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", th.RelaxationWarning)
            iterations = sim.relax()
    twin, twin_iterations = ref.relax(n.copy(), sim.model, solver)
    assert iterations == twin_iterations
    np.testing.assert_array_equal(sim.heights(), twin)
    if cap is not None:
        assert iterations == cap


@pytest.mark.parametrize("precision, drift", [("f32", 1e-7), ("f64", 1e-13)])
@pytest.mark.parametrize("scheme", SUPER)
def test_relaxed_field_invariants(precision, drift, scheme):
    """Mass to round-off, n >= 0, no face above s_c + tolerance, the maximum not raised,
    and fewer stencil passes than the explicit scheme from the same tapped field."""
    n = tapped_state((40, 40), A=12.0, taps=10)
    model = th.ModelParams(tapping_intensity=12.0)
    solver = th.SolverParams(scheme=scheme)
    sim = th.Simulation(n.shape, model, solver, initial=n)
    passes = sim.relax()
    h = sim.heights()
    assert ref.max_slope(h) <= model.critical_slope + solver.slope_tolerance
    assert h.min() >= 0 and h.max() <= n.max()
    m0 = n.astype(np.float64).sum()
    assert abs(h.astype(np.float64).sum() - m0) / m0 < drift
    explicit = th.Simulation(n.shape, model, EXPLICIT, initial=n).relax()
    assert passes < explicit / 2


@pytest.mark.parametrize("scheme", SUPER)
def test_lone_column_relaxes_round(scheme):
    N = 121
    n = np.zeros((N, N), np.float32)
    n[60, 60] = 3000.0
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0), th.SolverParams(scheme=scheme), initial=n)
    sim.relax()
    h = sim.heights()
    assert diagonal_over_axis_radius(h, 60) == pytest.approx(1.0, abs=0.10)
    assert ref.max_slope(h) <= sim.model.critical_slope + RKL2.slope_tolerance
    assert h.astype(np.float64).sum() == pytest.approx(3000.0, rel=1e-6)


def cut_stages(n, model, scheme="rkl2") -> dict[str, int]:
    """max_iterations that stop the twin's relaxation of n in an explicit step, and right
    after stage 2, stage 3, an even and an odd stage >= 4 of a super step, with stages
    left (the in-thread launches keep these increments in different buffers)."""
    stats = {}
    ref.relax_rkl2(n.copy(), model, th.SolverParams(scheme=scheme), stats)
    caps, done = {"explicit": 45}, 0
    for s in stats["stages"]:
        for j in range(2, s):
            name = {2: "stage 2", 3: "stage 3"}.get(j, "odd stage" if j % 2 else "even stage")
            caps.setdefault(name, done + j)
        done += s
    assert len(caps) == 5, caps
    return caps


@pytest.mark.parametrize("scheme", SUPER)
def test_capped_relaxation_is_the_same_in_every_layout(scheme):
    """max_iterations in the middle of a super step: every layout (in-thread launches of
    many passes, and launches of one stage) stops at the twin's field after exactly cap
    passes."""
    from taichi_heaplets.kernels import avalanche as av
    n = tapped_state((32, 20))
    model = th.ModelParams(tapping_intensity=12.0)
    for where, cap in cut_stages(n, model, scheme).items():
        solver = th.SolverParams(scheme=scheme, max_iterations=cap)
        twin, twin_passes = ref.relax(n.copy(), model, solver)
        assert twin_passes == cap
        for relax, lanes in [(av.SERIAL, None), (av.ROWS, 0), (av.ROWS, None), (av.SITES, None)]:
            sim = th.Simulation(n.shape, model, solver, initial=n)
            sim.set_layout(sim.plan.layout, relax, lanes)
            with pytest.warns(th.RelaxationWarning, match=f"max_iterations = {cap}"):
                assert sim.relax() == cap
            np.testing.assert_array_equal(sim.heights(), twin, err_msg=f"cut after {where} (pass {cap}), {relax}")


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("scheme", SUPER)
def test_layouts_lanes_and_batches_give_the_same_field(precision, scheme):
    """Every loop layout, with and without lanes, gives the same fields and pass counts bit
    for bit; a batch of replicas with different A (so different super steps) gives each
    replica what it gets alone."""
    from taichi_heaplets.kernels import avalanche as av
    models = [th.ModelParams(tapping_intensity=a) for a in (6.0, 12.0, 16.8)]
    seeds = [3, 8, 21]
    runs = []
    for relax, lanes in [(av.SERIAL, 0), (av.SERIAL, None), (av.ROWS, 0), (av.ROWS, None), (av.REPLICAS, None),
                         (av.SITES, None)]:
        sim = th.Simulation((32, 20), models, th.SolverParams(scheme=scheme), seed=seeds)
        sim.set_layout(sim.plan.layout, relax, lanes)
        h = sim.run(taps=3)
        runs.append((sim.heights(), h["iterations"], h["mass"]))
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            np.testing.assert_array_equal(a, b)
    for r, (m, s) in enumerate(zip(models, seeds)):
        alone = th.Simulation((32, 20), m, th.SolverParams(scheme=scheme), seed=s)
        ha = alone.run(taps=3)
        np.testing.assert_array_equal(runs[0][0][r], alone.heights())
        np.testing.assert_array_equal(runs[0][1][:, r], ha["iterations"])


def test_fields_do_not_depend_on_the_thread_count():
    code = """
import json, sys, taichi_heaplets as th
th.init(arch="cpu", threads={threads})
sim = th.Simulation((64, 48), th.ModelParams(tapping_intensity=12.0), th.SolverParams(scheme="rkl2"), seed=3)
h = sim.run(taps=2)
sys.stdout.write(json.dumps([float(sim.heights().astype("float64").sum()), sim.heights().tobytes().hex()[:4000],
                             h["iterations"].tolist()]))
"""
    import json
    out = [json.loads(python_child(code.format(threads=t)).stdout.strip().splitlines()[-1]) for t in (1, 2)]
    assert out[0] == out[1]


@pytest.mark.parametrize("scheme", SUPER)
def test_stiff_spike_and_flat_layer(scheme):
    """A tall spike on an empty lattice (the steepest start, explicit steps first) and a
    layer already relaxed (no pass at all)."""
    solver = th.SolverParams(scheme=scheme)
    n = np.zeros((33, 33), np.float32)
    n[16, 16] = 1e4
    sim = th.Simulation(n.shape, th.ModelParams(tapping_intensity=1.0), solver, initial=n)
    sim.relax()
    h = sim.heights()
    assert np.isfinite(h).all() and h.min() >= 0
    assert ref.max_slope(h) <= sim.model.critical_slope + solver.slope_tolerance
    assert h.astype(np.float64).sum() == pytest.approx(1e4, rel=1e-6)
    flat = np.full((16, 16), 2.5, np.float32)
    sim = th.Simulation(flat.shape, th.ModelParams(tapping_intensity=1.0), solver, initial=flat)
    assert sim.relax() == 0
    np.testing.assert_array_equal(sim.heights(), flat)


def _stiff_fields():
    N = 16
    ii, jj = np.indices((N, N))
    step = np.zeros((32, 32), np.float32)
    step[:, :16] = 1000
    col = np.full((32, 32), 1.0, np.float32)
    col[16, 16] = 1e3
    big = np.full((64, 64), 1.0, np.float32)
    big[32, 32] = 1e5
    return {"column 1e3": (col, th.ModelParams(1.0)), "column 1e5": (big, th.ModelParams(1.0)),
            "checkerboard 0/100": ((100.0 * ((ii + jj) % 2)).astype(np.float32), th.ModelParams(1.0)),
            "step 1000": (step, th.ModelParams(1.0)),
            "s_c = 1/20": (ref.initial_heights((32, 32), 1, np.float32),
                           th.ModelParams(1.0, angle_of_repose=math.atan(0.05)))}


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("case", list(_stiff_fields()))
@pytest.mark.parametrize("scheme", SUPER)
def test_stiff_set(case, precision, scheme):
    """The stiff relaxations of tests/test_stiff.py under rkl2 and rkl1: finite, n >= 0, the maximum
    not raised, mass to round-off, no face above s_c + tolerance; at most twice explicit's
    passes, one super step and the start (where the excess slope stays above 0.5 after
    the start every pass is an explicit step of half the explicit scheme's, and the last
    super step runs to its end; the start's two-stage steps damp the stiffest mode, the
    checkerboard, by 0.82 a step only, so that a relaxation made of it runs through the
    start and on: 148 passes on the checkerboard, against 13 explicit ones)."""
    n0, model = _stiff_fields()[case]
    n0 = n0.astype(np.float64 if precision == "f64" else np.float32)
    solver = th.SolverParams(scheme=scheme)
    sim = th.Simulation(n0.shape, model, solver, initial=n0)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error", th.RelaxationWarning)
        passes = sim.relax()
    h = sim.heights()
    m0 = n0.astype(np.float64).sum()
    assert np.isfinite(h).all() and h.min() >= 0 and h.max() <= n0.max()
    assert abs(h.astype(np.float64).sum() - m0) / m0 < (1e-6 if precision == "f32" else 1e-12)
    assert ref.max_slope(h) <= model.critical_slope + solver.slope_tolerance + 1e-6
    explicit = th.Simulation(n0.shape, model, EXPLICIT, initial=n0).relax()
    assert passes <= 2 * explicit + rkl.MAX_STAGES + 2 * rkl.START_PASSES


def test_accuracy_study_has_a_scheme_axis(tmp_path, capsys):
    import csv
    from taichi_heaplets import cli
    out = tmp_path / "acc"
    assert cli.main(["accuracy", "--size", "12", "--precision", "f64", "--scheme", "explicit,rkl2,rkl1", "-o", str(out),
                     "--taps", "1", "--from-tap", "2", "--dt-safety", "1", "--tolerance", "1e-3",
                     "--check-interval", "16", "--repeats", "1"]) == 0
    stdout = capsys.readouterr().out
    assert " rkl2 " in stdout
    table = list(csv.DictReader((out / "accuracy.csv").open()))
    schemes = {(r["scheme"], r["role"]) for r in table}
    assert ("explicit", "") in schemes and ("rkl2", "") in schemes and ("rkl1", "default") in schemes
    assert ("explicit", "reference") in schemes
    rkl_tap = [r for r in table if r["scheme"] == "rkl2" and r["case"] == "tap"]
    assert rkl_tap and all(float(r["L1"]) >= 0 and r["converged"] == "True" for r in rkl_tap)
    assert (out / "accuracy.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        cli.main(["accuracy", "--scheme", "implicit"])


@pytest.mark.parametrize("precision", ["f32", "f64"])
def test_a_super_step_that_would_leave_a_negative_n_is_refused(precision, monkeypatch):
    """Sparse grains below 1 on empty ground (as a strong tap leaves thin sites), with super
    steps of the excess table from the first pass: some super step would drain a site below zero; it is not
    added, explicit steps follow, and the field stays >= 0, bit for bit the twin's in every
    loop layout, mass to round-off. (rkl2's super steps: rkl1's RKL1 tail steps, at half
    their stable length, leave every n of these fields >= 0, and the refusal is the same
    code for both.)"""
    monkeypatch.setattr(rkl, "START_PASSES", 0)
    rng = np.random.default_rng(1)
    dtype = np.float64 if precision == "f64" else np.float32
    n = (rng.uniform(0, 1.0, (40, 40)) * (rng.random((40, 40)) < 0.3)).astype(dtype)
    model = th.ModelParams(tapping_intensity=1.0)
    stats = {}
    twin, twin_passes = ref.relax_rkl2(n.copy(), model, RKL2, stats)
    assert stats.get("refused", 0) >= 1
    from taichi_heaplets.kernels import avalanche as av
    for relax, lanes in [(av.SERIAL, None), (av.ROWS, 0), (av.ROWS, None), (av.SITES, None)]:
        sim = th.Simulation(n.shape, model, RKL2, initial=n)
        sim.set_layout(sim.plan.layout, relax, lanes)
        assert sim.relax() == twin_passes, relax
        np.testing.assert_array_equal(sim.heights(), twin, err_msg=relax)
    h = sim.heights()
    assert h.min() >= 0
    assert ref.max_slope(h) <= model.critical_slope + RKL2.slope_tolerance
    m0 = n.astype(np.float64).sum()
    assert abs(h.astype(np.float64).sum() - m0) / m0 < (1e-6 if precision == "f32" else 1e-12)


@pytest.mark.parametrize("scheme", SUPER)
@pytest.mark.filterwarnings("ignore:scheme 'rkl2' in float32")     # said where it may stall; here it converges
def test_heights_of_ten_million_in_float32_converge(scheme):
    """float32 resolves about 0.004 grains at the 4e4 grains per site a 10^7 column leaves
    after a tap on 16 x 16: the super steps' sums carry their rounding remainders (as the
    explicit scheme's do), so the 1e-3 slope tolerance is still reached, mass to 1e-6."""
    import warnings
    N = 16
    n0 = np.zeros((N, N), np.float32)
    n0[8, 8] = 1e7
    solver = th.SolverParams(scheme=scheme)
    sim = th.Simulation(n0.shape, th.ModelParams(tapping_intensity=16.8 * N * N * 4), solver, initial=n0, seed=5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", th.RelaxationWarning)
        history = sim.run(taps=2)
    assert np.abs(history["mass"] / 1e7 - 1).max() < 1e-6
    h = sim.heights()
    assert h.min() >= 0 and np.isfinite(h).all()
    assert ref.max_slope(h) <= sim.model.critical_slope + solver.slope_tolerance + 1e-3


def test_rkl1_stops_when_the_flow_does_on_a_flat_layer():
    """On a flat layer tapped (A = 16.8 after 3 taps) the flow meets the stop rule early;
    rkl2's super steps keep half of the fast local excess the stop rule reads and stop
    after several times the flow's relaxation time, rkl1's RKL1 tail steps within a
    quarter of it, in fewer passes than either (kernels.rkl, "The tail's polynomial")."""
    n = tapped_state((40, 40), A=16.8, taps=3, seed=1)
    model = th.ModelParams(tapping_intensity=16.8)
    runs = {}
    for scheme in ("explicit", "rkl2", "rkl1"):
        sim = th.Simulation(n.shape, model, th.SolverParams(scheme=scheme), initial=n)
        runs[scheme] = (sim.relax(), sim.last_relaxation_time)
    flow = runs["explicit"][1]
    assert runs["rkl2"][1] > 3 * flow
    assert abs(runs["rkl1"][1] - flow) < 0.25 * flow
    assert runs["rkl1"][0] < min(runs["explicit"][0], runs["rkl2"][0])


def test_a_new_scheme_between_relaxations_takes_its_own_stage_table():
    """One Simulation relaxing the same field under rkl2, then rkl1, then rkl2 again (the
    stage table refilled each time) gives each scheme's twin field."""
    n = tapped_state()
    model = th.ModelParams(tapping_intensity=12.0)
    sim = th.Simulation(n.shape, model, RKL2, initial=n)
    for scheme in ("rkl2", "rkl1", "rkl2"):
        sim.solver = th.SolverParams(scheme=scheme)
        sim.set_heights(n)
        passes = sim.relax()
        twin, twin_passes = ref.relax(n.copy(), model, sim.solver)
        assert passes == twin_passes
        np.testing.assert_array_equal(sim.heights(), twin)


@pytest.mark.parametrize("scheme", ("explicit",) + SUPER)
def test_buffers_allocated_ahead_are_the_relaxations_own(scheme):
    """``Relaxation.allocate`` (which the benchmark and the accuracy study call before their
    clocks start) takes the buffers the scheme's relaxation would take on first use: the
    relaxation then allocates nothing, and gives the field and passes it gives without."""
    n = tapped_state()
    model = th.ModelParams(tapping_intensity=12.0)
    solver = th.SolverParams(scheme=scheme)
    sim = th.Simulation(n.shape, model, solver, initial=n)
    relaxation = sim.relaxation
    relaxation.allocate()
    np.testing.assert_array_equal(sim.heights(), n)
    buffers, super_steps = relaxation.buffers(), relaxation._super
    assert (super_steps is not None) == (scheme in SUPER)
    passes = sim.relax()
    assert relaxation.buffers() is buffers and relaxation._super is super_steps
    alone = th.Simulation(n.shape, model, solver, initial=n)
    assert passes == alone.relax() > 0
    np.testing.assert_array_equal(sim.heights(), alone.heights())


def test_state_round_trip_continues_identically():
    """The state (and so a checkpoint) carries the scheme; a run continued from it gives
    the field and pass counts of the run never interrupted."""
    sim = th.Simulation((24, 20), th.ModelParams(tapping_intensity=12.0), RKL2, seed=4)
    sim.run(taps=2)
    state = sim.state()
    assert state["solver"]["scheme"] == "rkl2"
    copy = th.Simulation.from_state(state)
    assert copy.solver == RKL2
    a, b = sim.run(taps=3), copy.run(taps=3)
    np.testing.assert_array_equal(copy.heights(), sim.heights())
    np.testing.assert_array_equal(a["iterations"], b["iterations"])


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("cap", [None, 9, 40])
@pytest.mark.parametrize("scheme", SUPER)
def test_relaxation_time_matches_the_twin(precision, cap, scheme):
    """The relaxation time (the tau of the super steps added, c_j tau of one cut short at
    stage j, the dt of the explicit steps) is the twin's, bit for bit, launched in-thread
    and stage by stage, with and without lanes."""
    from taichi_heaplets.kernels import avalanche as av
    n = tapped_state()
    solver = th.SolverParams(scheme=scheme, max_iterations=cap or 200_000)
    model = th.ModelParams(tapping_intensity=12.0)
    stats = {}
    ref.relax(n.copy(), model, solver, stats)
    assert stats["time"] > 0
    for relax, lanes in [(av.SERIAL, None), (av.ROWS, 0), (av.ROWS, None)]:
        sim = th.Simulation(n.shape, model, solver, initial=n)
        sim.set_layout(sim.plan.layout, relax, lanes)
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", th.RelaxationWarning)
            sim.relax()
        assert sim.last_relaxation_time == stats["time"]


@pytest.mark.parametrize("scheme", SUPER)
def test_stage_share_is_the_stage_time(scheme):
    """c_j of the table's recurrence with L = 1 (dy/dt = 1, so D_j = c_j tau): stage_share,
    RKL1's for the rows the table marks first order."""
    t = rkl.stage_table(scheme)
    for k, s in enumerate(rkl.row_stages(scheme)):
        first_order = bool(t[k, 0, rkl.FIRST_ORDER])
        mt1 = t[k, 1, 0]
        c = [0.0, mt1]
        for j in range(2, s + 1):
            mt, mu, nu, g = t[k, j]
            c.append((mu * c[j - 1] + nu * c[j - 2]) + g * mt1 + mt)
        for j in range(1, s + 1):
            assert rkl.stage_share(j, s, first_order) == pytest.approx(c[j], rel=1e-12)
        assert rkl.stage_share(s, s, first_order) == 1.0
    assert rkl.stage_share(1, 1) == 1.0


@pytest.mark.parametrize("scheme", SUPER)
def test_a_relaxation_begun_near_its_relaxed_state_takes_no_start(scheme):
    """A relaxed mound steepened by 3 % (every face at most s_c + 0.02) begins below
    s_c + START_FROM, so it takes the tail's super steps from its first pass: relaxed 16
    passes at a time (each call a new relaxation), its maximum never rises, where the start's
    two-stage steps at the kink raised it (kernels.rkl, START_FROM); and the kernels give
    the twin's field bit for bit in the in-thread, row and site layouts."""
    import warnings
    from taichi_heaplets.kernels import avalanche as av
    N = 48
    n0 = np.full((N, N), 1.0, np.float32)
    n0[N // 2, N // 2] = 3e4
    model = th.ModelParams(tapping_intensity=1.0)
    sim = th.Simulation(n0.shape, model, EXPLICIT, initial=n0)
    sim.relax()
    mound = sim.heights() * np.float32(1.03)
    assert ref.max_slope(mound) < model.critical_slope + rkl.START_FROM
    solver = th.SolverParams(scheme=scheme, max_iterations=16)
    sim = th.Simulation(n0.shape, model, solver, initial=mound)
    tops, total = [float(mound.max())], 0
    while True:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", th.RelaxationWarning)
            done = sim.relax()
        total += done
        tops.append(float(sim.heights().max()))
        if done < 16:
            break
        assert total < 2000, "did not converge"
    assert max(np.diff(tops)) <= 0.0
    assert ref.max_slope(sim.heights()) <= model.critical_slope + solver.slope_tolerance
    twin, twin_passes = ref.relax(mound.copy(), model, th.SolverParams(scheme=scheme))
    for layout in (av.SERIAL, av.ROWS, av.SITES):
        whole = th.Simulation(n0.shape, model, th.SolverParams(scheme=scheme), initial=mound)
        whole.set_layout(whole.plan.layout, layout, 0 if layout == av.SITES else None)
        assert whole.relax() == twin_passes
        np.testing.assert_array_equal(whole.heights(), twin)
