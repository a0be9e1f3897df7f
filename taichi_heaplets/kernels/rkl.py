"""The relaxation by super time steps: Runge-Kutta-Legendre stages of the same
face-flux stencil (SolverParams(scheme="rkl2") and scheme="rkl1").

Why. Near the critical slope the relaxation is a slow diffusion of the excess slope
along heap flanks, and an explicit step cannot be longer than the stencil's fastest
mode allows: most of the sweeps go into that tail. An s-stage RKL2 super step
(Meyer, Balsara & Aslam, J. Comput. Phys. 257, 594, 2014) is stable for a step
(s^2 + s - 2) / 4 times the explicit bound at the cost of s stencil passes, and is
second-order accurate: the smooth modes that decide the relaxed state are followed
as the explicit scheme follows them, only the stiff ones are damped differently.

Schedule. Each super step reads the steepest face g^2 of the last pass (as the
explicit scheme takes its step from the previous iteration) and takes s stages from
the excess e = sqrt(g^2) - s_c by ``STAGE_TABLE``. The first START_PASSES passes of a
relaxation, right after a tap, with spikes of landed grains, where the path still
decides the relaxed state, are two-stage super steps (START_STAGES): second order, at
0.9 of the explicit bound per pass (explicit steps where a face is steeper than
s_c + START_BELOW); a relaxation that begins with no face above s_c + START_FROM takes
no start (START_FROM says why). After them s = 1, an explicit step at half the explicit
scheme's dt_safety, wherever e >= 0.5. The super step's length is tau = (s^2 + s - 2) / 4 *
2 * STS_SAFETY * dt_e ((s^2 + s) / 4 for rkl1's RKL1 rows, in fewer stages, below) with eta*dt_e =
c / (4 max(3 beta g^2 - 1, 2)). Every stage uses
the explicit flux with its weight cap, so no face moves more than a quarter of its
difference in one stage.

The tail's polynomial. Under "rkl2" every super step is RKL2. Its stability polynomial
is a_s + b_s P_s(1 - w1 z) (z = lambda tau) with a_s and b_s near 1/2: a mode that
decays fast (an isolated face a little above s_c, a local excess that the flow removes
in a few explicit steps) keeps about half of its amplitude at every super step, whatever
the step's length. So
the steepest face, which the stop rule reads, lags the flow: on a flat layer (96 x 96,
A = 16.8) the excess is 0.009 after the time in which the flow brought it to 0.003, and
the stop rule is met after five times the flow's time. Under "rkl1" the tail's super
steps (STAGE_TABLE's rows) are RKL1 (Meyer, Balsara & Aslam, MNRAS 422, 2102, 2012):
first order, with the Legendre polynomial P_s(1 - w1 z) itself, which is small in the
stiff range. A row of STAGE_TABLE's s stages takes (s^2 + s) / 4 times the explicit
bound, half the stable length of s RKL1 stages and about RKL2's (s^2 + s - 2) / 4, in the
fewer stages of RKL1_STAGES (3 for 4, ..., 19 for 24), 0.71-0.86 of their own stable
length, where P_s still damps every mode the flow damps fast: the relaxed layer's errors
follow the super step's length, not its stages (RKL1 rows of s stages at that length took
17 % more passes for the same errors). The start stays RKL2's two-stage steps, where the
path decides the relaxed state. Measured on eight tapped fields (docs/PERFORMANCE.md):
26 % fewer passes than rkl2, errors against the dt -> 0 limit below the explicit
scheme's. It is the default. The two share every kernel: the polynomial and the stages
are the stage table's, which is data.

Stages. Y0 is the field and D_j = Y_j - Y0 the increments: D_1 = mt1 tau L(Y0) (an
explicit sweep), and for j >= 2 D_j = ((mu_j D_{j-1} + nu_j D_{j-2}) + g_j D_1)
+ mt_j tau L(Y0 + D_{j-1}) (``stage_table``), one stencil pass over Y0 + D_{j-1} that
also reads D_{j-1}, D_{j-2} and D_1 at the site (``avalanche.put``, ``avalanche.load``).
The super step ends with Y0 += D_s (float32: with the explicit scheme's compensated sum,
so the sums keep their rounding remainders). L is a divergence of face fluxes: mass is
conserved to round-off, and the increments being small, their combinations lose none.
A super step whose Y0 + D_s would have a negative n is not added: the replica keeps Y0
and takes FALLBACK_STEPS explicit steps (convex combinations, never negative). Every
stage's pass takes the least value of Y0 + D_j on the way (LOW), so adding needs no
pass of its own to look.

Stop. Convergence is checked at the first stage of each super step, on Y0, with the
explicit scheme's rule (no face above s_c + tolerance), so the relaxed field meets
exactly the same test. ``iterations`` counts stencil passes; max_iterations may stop
a super step part way, which then adds the increment it reached.

Time. A super step added advances the replica's relaxation time (``elapsed``, in units
where eta = 1) by its tau, an explicit step by its eta*dt; one stopped at stage j by
c_j tau, the stage's own time (``stage_share``, which the table's FIRST_ORDER entry
picks for RKL1 rows); a super step not added, by nothing.
This is the integrator's time: the super steps follow the smooth modes, but damp the
stiff ones less per unit time than the flow does, so rkl2 counts more time to the stop
rule than the explicit scheme (6.7x on a tapped 32 x 32 field, where the explicit
scheme's time agrees to 1 % between dt_safety 1 and 1/4).

State. The per-replica state is the explicit scheme's bundle (kernels.avalanche:
``reals``, ``counts``, ``elapsed``), whose STEEPEST is the steepest face of the last
pass, TAU, LOW and WEIGHTS the super step's length, the smallest n it would leave and
its stage's weights, and STAGES, ROW, STAGE, FALLBACK its stages, its row of the table,
the next stage (in-thread launches) and the explicit steps left after a refusal.

Launches. Where a replica's passes run on one thread (layouts SERIAL and REPLICAS),
``relax_in_thread`` runs many passes per launch, each replica through its own super
steps, a stage writing its increment over the one two stages older. Elsewhere (ROWS,
SITES) a super step is a launch per stage (``first_stage``, ``next_stage``) and one to add the
increment (``commit``), for the most stages any replica takes; a replica with fewer
copies its increment through the remaining ones, bit for bit. Both keep three
increments: D_1, and two that the later stages write in turn, each over the one two
stages older. Either way every replica of a batch gets what it gets alone, in every
layout, bit for bit, and the NumPy twin is ``reference.relax_rkl2``.
"""
import numpy as np
import taichi as ti

from .avalanche import (DONE, FALLBACK, ITERS, LOW, ROW, S2NOW, STAGE, STAGES, START, STEEPEST, STEP, TAU,
                        WEIGHTS, active_replicas, step_factor, sweep, walk_rows)
from .lattice import ARR1, ARR2, ARR3, SITES, loop_chunks, spread_out
from ..params import SUPER_STEP_SCHEMES
from .prepared import prepared

#: super steps of s stages where the excess slope e = s - s_c is below each bound;
#: s = 1 (an explicit step) above the first
STAGE_TABLE = ((0.5, 4), (0.2, 8), (0.05, 12), (0.01, 16), (0.003, 24))
#: rkl1's stages for STAGE_TABLE's rows: each row's RKL1 super step keeps the length of
#: half the stable length of that row's s stages, (s^2 + s) / 4 units of the explicit
#: bound, but takes it in about 0.8 s stages, 0.71-0.86 of their own stable length
#: (0.64-0.77 with STS_SAFETY): the errors follow the super step's length, not its stages
#: (docs/PERFORMANCE.md: 15 % fewer passes over eight tapped fields, the same L1 and V
#: errors)
RKL1_STAGES = (3, 6, 10, 13, 19)
MAX_STAGES = max(s for _e, s in STAGE_TABLE)
#: the super step's share of the stability bound 2 dt_e of its stages
STS_SAFETY = 0.9
#: the explicit steps' dt_safety, as a share of SolverParams.dt_safety
EXPLICIT_SHARE = 0.5
#: explicit steps taken after a super step that would have made some n negative (and so
#: was not added)
FALLBACK_STEPS = 8
#: every relaxation's first START_PASSES passes are super steps of START_STAGES stages,
#: whatever the excess below START_BELOW: right after a tap most faces cross s_c, where
#: the flux has a kink, and longer super steps would lose the path there; two-stage steps
#: are second order at 0.9 of the explicit bound per pass, where the explicit steps at half
#: of it that started relaxations before were first order (docs/PERFORMANCE.md: 11-17 %
#: fewer passes than 150 such steps, and closer to the dt -> 0 limit); the super steps of
#: STAGE_TABLE then take over the long near-critical tails they are made for
START_STAGES = 2
START_PASSES = 84
#: ... except where a face is steeper than s_c + START_BELOW (a column of grains 3 or more
#: above its neighbour): an explicit step there, as the super steps' stability bound
#: assumes faces near s_c
START_BELOW = 3.0
#: ... and none at all where the relaxation begins with no face steeper than s_c + START_FROM
#: (a field already near its relaxed state: one relaxed part way, max_iterations having cut
#: it, or a near-relaxed initial state): there the start's two-stage RKL2 steps meet the
#: kink at s_c on every face, where their negative weight on L(Y0) (-1 for s = 2: D_2 =
#: -tau L(Y0)/2 + 3 tau L(Y1)/2, L(Y1) = 0 once the first stage has flattened a face below
#: s_c) pushes grains up-slope; on the flat top of a mound (a column of 1e5 on 64 x 64,
#: relaxed 16 passes at a time) the apex then grew from 38.9 to 56.6 in 48 passes. The
#: tail's RKL1 steps have no such weight. A tapped field begins far above (e = 7-17 in
#: the runs measured), so every tap takes the start as before.
START_FROM = 0.05
#: the stages of each row of ``stage_table``: STAGE_TABLE's, then the start's (START_ROW);
#: rkl2's, and the rows' lengths for both (rkl1's stages: ``row_stages``)
ROW_STAGES = tuple(s for _e, s in STAGE_TABLE) + (START_STAGES,)
START_ROW = len(STAGE_TABLE)
#: ``excess_bounds``' entry of START_FROM (START_BELOW's is START_ROW)
START_FROM_BOUND = START_ROW + 1


def excess_bounds(critical_slope: float) -> list[float]:
    """The squared slopes (s_c + e)^2 of STAGE_TABLE's bounds, then of START_BELOW (at
    START_ROW) and START_FROM (at START_FROM_BOUND), in float64."""
    return ([(critical_slope + e) ** 2 for e, _s in STAGE_TABLE]
            + [(critical_slope + START_BELOW) ** 2, (critical_slope + START_FROM) ** 2])


def start_length(s2, bounds) -> int:
    """The passes of the start of a relaxation whose field begins with steepest face g^2:
    START_PASSES, or none below START_FROM."""
    return START_PASSES if s2 >= bounds[START_FROM_BOUND] else 0


def stage_row(s2, bounds, passes: int, start: int = START_PASSES) -> int:
    """The row of the stage table for a super step from steepest face g^2 after ``passes``
    passes of a relaxation whose start is ``start`` passes (``bounds``: excess_bounds in the
    field's dtype), or -1 for an explicit step."""
    if passes < start:
        return START_ROW if s2 < bounds[START_ROW] else -1
    row = -1
    for k in range(len(STAGE_TABLE)):
        if s2 < bounds[k]:
            row = k
    return row


def _b(k: int) -> float:
    return 1.0 / 3.0 if k < 2 else (k * k + k - 2.0) / (2.0 * k * (k + 1.0))


#: [k, 0, FIRST_ORDER] of ``stage_table``: 1 where row k is a first-order (RKL1) super step
FIRST_ORDER = 1
#: [k, 0, STAGE_COUNT] of ``stage_table``: row k's stages
STAGE_COUNT = 2


def row_stages(scheme: str) -> tuple:
    """The stages of each row of ``stage_table(scheme)``: ROW_STAGES, with RKL1_STAGES in
    STAGE_TABLE's rows under "rkl1"."""
    if scheme == "rkl1":
        return RKL1_STAGES + ROW_STAGES[len(STAGE_TABLE):]
    return ROW_STAGES


def stage_table(scheme: str = "rkl2") -> np.ndarray:
    """float64 (len(ROW_STAGES), MAX_STAGES + 1, 4), a row k for each of ROW_STAGES, of s =
    ``row_stages(scheme)[k]`` stages: [k, 0, 0] the super step's length in units of 2 dt_e,
    [k, 0, FIRST_ORDER] 1 for an RKL1 row (else 0), [k, 0, STAGE_COUNT] = s, [k, 1, 0] = mt1,
    and [k, j] = (mt_j, mu_j, nu_j, g_j) for j = 2 ... s: stage
    j's increment is D_j = ((mu_j D_{j-1} + nu_j D_{j-2}) + g_j D_1) + mt_j tau L(Y0 + D_{j-1}),
    D_0 = 0 (Meyer, Balsara & Aslam 2014). D_0 = 0 is in the table: nu_2 = 0, since the kernels
    and the twin pass D_1 where D_0 would be read at stage 2.
    RKL2 (second order): length (s^2 + s - 2) / 4, its stable length, g_j = gt_j / mt1.
    RKL1 (first order, ``scheme`` "rkl1" in STAGE_TABLE's rows): length (q^2 + q) / 4, half
    the stable length of STAGE_TABLE's q stages, in s = RKL1_STAGES' fewer, 0.71-0.86 of
    their stable length; mt_j = mu_j w1 with w1 = 2 / (s^2 + s), mu_j = (2j - 1) / j,
    nu_j = -(j - 1) / j (j > 2), g_j = 0; its stability polynomial, the Legendre polynomial
    P_s(1 - w1 z), is small inside the stiff range, where RKL2's, a_s + b_s P_s with a_s and
    b_s near 1/2, stays near 1/2 (module docstring)."""
    if scheme not in SUPER_STEP_SCHEMES:
        raise ValueError(f"scheme = {scheme!r} takes no super steps; choose one of {', '.join(SUPER_STEP_SCHEMES)}")
    t = np.zeros((len(ROW_STAGES), MAX_STAGES + 1, 4))
    for k, s in enumerate(row_stages(scheme)):
        t[k, 0, STAGE_COUNT] = s
        if scheme == "rkl1" and k != START_ROW:
            q = ROW_STAGES[k]
            w1 = 2.0 / (s * s + s)
            t[k, 0, 0] = (q * q + q) / 4.0
            t[k, 0, FIRST_ORDER] = 1.0
            t[k, 1, 0] = w1
            for j in range(2, s + 1):
                mu = (2.0 * j - 1.0) / j
                nu = -(j - 1.0) / j if j > 2 else 0.0      # D_0 = 0
                t[k, j] = (mu * w1, mu, nu, 0.0)
            continue
        w1 = 4.0 / (s * s + s - 2.0)
        mt1 = _b(1) * w1
        t[k, 0, 0] = (s * s + s - 2.0) / 4.0
        t[k, 1, 0] = mt1
        for j in range(2, s + 1):
            mu = (2.0 * j - 1.0) / j * _b(j) / _b(j - 1)
            nu = -(j - 1.0) / j * _b(j) / _b(j - 2) if j > 2 else 0.0     # D_0 = 0
            mt = mu * w1
            t[k, j] = (mt, mu, nu, -(1.0 - _b(j - 1)) * mt / mt1)
    return t


def stage_share(j: int, s: int, first_order: bool = False) -> float:
    """c_j, the share of its super step's tau that stage j of an s-stage super step has
    advanced (Y_j follows the flow to time c_j tau): 1 at j = s; for RKL2 (j^2 + j - 2) /
    (s^2 + s - 2) for 2 <= j < s and mt1 = (4/3) / (s^2 + s - 2) at j = 1; for RKL1
    (``first_order``) (j^2 + j) / (s^2 + s); in float64, as ``share`` computes it."""
    if j >= s:
        return 1.0
    if first_order:
        return float(j * j + j) / float(s * s + s)
    return (float(j * j + j - 2) if j > 1 else 4.0 / 3.0) / float(s * s + s - 2)


@ti.func
def share(j, s, r, counts: ti.template(), table: ti.template()):
    """``stage_share`` inside a kernel (float64), for replica r's super step (its row of
    the table says whether it is first order)."""
    c = ti.f64(1.0)
    if j < s:
        k = counts[r, ROW]
        if table[k, 0, FIRST_ORDER] > 0.5:
            c = ti.cast(j * j + j, ti.f64) / ti.cast(s * s + s, ti.f64)
        else:
            top = ti.f64(4.0) / ti.f64(3.0)
            if j > 1:
                top = ti.cast(j * j + j - 2, ti.f64)
            c = top / ti.cast(s * s + s - 2, ti.f64)
    return c


@ti.func
def plan(r, reals: ti.template(), counts: ti.template(), bounds: ti.template(), table: ti.template(), beta,
         explicit_safety, sts_safety, start_passes):
    """Replica r's next super step from its last steepest face STEEPEST: its stages, its row
    of the table (START_ROW for the first START passes, START_PASSES or none, ``start_length``;
    -1: an explicit step, while FALLBACK counts down, in the start where the excess is
    START_BELOW or more and after it where it is 0.5 or more), TAU (an explicit step's: its
    eta*dt) and the first stage's step."""
    s2 = reals[r, STEEPEST]
    k = -1
    n_stages = 1
    if counts[r, ITERS] == 0:                 # a new relaxation (avalanche.start): STEEPEST is the field's
        counts[r, FALLBACK] = 0
        counts[r, START] = start_passes if s2 >= bounds[START_FROM_BOUND] else 0
    if counts[r, FALLBACK] > 0:
        counts[r, FALLBACK] -= 1
    elif counts[r, ITERS] >= counts[r, START]:
        for b in ti.static(range(len(STAGE_TABLE))):
            if s2 < bounds[b]:
                k = b
    elif s2 < bounds[START_ROW]:
        k = START_ROW
    if k >= 0:
        n_stages = ti.cast(table[k, 0, STAGE_COUNT], ti.i32)
    counts[r, ROW] = k
    counts[r, STAGES] = n_stages
    if k < 0:
        reals[r, STEP] = step_factor(s2, beta, explicit_safety)
        reals[r, TAU] = reals[r, STEP]
    else:
        t = step_factor(s2, beta, sts_safety) * table[k, 0, 0]
        reals[r, TAU] = t
        reals[r, STEP] = table[k, 1, 0] * t


@ti.func
def weigh(r, j, reals: ti.template(), counts: ti.template(), table: ti.template()):
    """The step and the weights of replica r's stage j >= 2."""
    k = counts[r, ROW]
    reals[r, STEP] = table[k, j, 0] * reals[r, TAU]
    for q in ti.static(range(3)):
        reals[r, WEIGHTS + q] = table[k, j, q + 1]


@prepared
@ti.kernel
def first_stage(y0: ARR3, d1: ARR3, reals: ARR2, counts: ARR2, bounds: ARR1, table: ARR3, layout: ti.template(),
                spread: ti.i32, beta: float, sc2: float, thr2: float, explicit_safety: float,
                sts_safety: float, start_passes: ti.i32) -> ti.i32:
    """Stage 1 of every running replica's next super step, planned from STEEPEST: d1 = the
    increment of y0. A replica whose y0 has no face above thr2 is relaxed. Returns the
    most stages of the super steps of the replicas still running (0: all relaxed)."""
    R = y0.shape[0]
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        if counts[r, DONE] == 0:
            plan(r, reals, counts, bounds, table, beta, explicit_safety, sts_safety, start_passes)
            reals[r, LOW] = 0.0
    sweep(y0, d1, y0, d1, reals, counts, layout, spread, beta, sc2, False, ("increment",))
    most = 0
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        if counts[r, DONE] == 0:
            s2 = reals[r, S2NOW]
            if s2 <= thr2:
                counts[r, DONE] = 1
            else:
                counts[r, ITERS] += 1
                reals[r, STEEPEST] = s2
                ti.atomic_max(most, counts[r, STAGES])     # a reduction: on GPUs this loop runs in parallel
        reals[r, S2NOW] = 0.0
    return most


@prepared
@ti.kernel
def next_stage(y0: ARR3, src: ARR3, dst: ARR3, older: ARR3, d1: ARR3, reals: ARR2, counts: ARR2, table: ARR3,
               j: ti.i32, layout: ti.template(), spread: ti.i32, beta: float, sc2: float):
    """Stage j >= 2 of every running replica's super step: dst = D_j from src = D_{j-1},
    older = D_{j-2} and d1 = D_1, the stencil reading y0 + src (``avalanche.put``; dst may
    be older itself, which is read at the site only); a replica whose super step has fewer
    stages copies src into dst."""
    R = src.shape[0]
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        if counts[r, DONE] == 0:
            reals[r, LOW] = 0.0
            if j <= counts[r, STAGES]:
                weigh(r, j, reals, counts, table)
            else:
                reals[r, STEP] = 0.0
                reals[r, WEIGHTS] = 1.0
                reals[r, WEIGHTS + 1] = 0.0
                reals[r, WEIGHTS + 2] = 0.0
    sweep(src, dst, src, dst, reals, counts, layout, spread, beta, sc2, False, (y0, src, older, d1, reals))
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        if counts[r, DONE] == 0 and j <= counts[r, STAGES]:
            counts[r, ITERS] += 1
            reals[r, STEEPEST] = reals[r, S2NOW]
        reals[r, S2NOW] = 0.0


@ti.func
def accumulate(y0: ti.template(), lo: ti.template(), d: ti.template(), r, i, j, compensated: ti.template()):
    """y0 += d; compensated (float32): Fast2Sum, carrying in lo what the sum loses to
    rounding, as the explicit scheme does (``avalanche.store``)."""
    if ti.static(compensated):
        h = y0[r, i, j]
        y = lo[r, i, j] + d[r, i, j]
        s = h + y
        lo[r, i, j] = y - (s - h)
        y0[r, i, j] = s
    else:
        y0[r, i, j] = y0[r, i, j] + d[r, i, j]


@ti.func
def refused(r, reals: ti.template(), counts: ti.template()):
    """Whether replica r's super step would leave a negative n: LOW, the least value of the
    field that its last stage's increment makes (``avalanche.put``), below 0, for a super
    step of more than one stage (an explicit step, a convex combination of neighbours, is
    always added)."""
    return counts[r, STAGES] > 1 and reals[r, LOW] < 0.0


@prepared
@ti.kernel
def commit(y0: ARR3, lo: ARR3, d: ARR3, reals: ARR2, counts: ARR2, elapsed: ARR1, table: ARR3, reached: ti.i32,
           layout: ti.template(), compensated: ti.template()):
    """The end of a super step whose launches reached stage ``reached``: y0 += d for every
    running replica (``accumulate``), and its time; unless it is ``refused``: that replica
    keeps y0 and takes FALLBACK_STEPS explicit steps next."""
    R, H, M = y0.shape[0], y0.shape[1], y0.shape[2]
    ti.loop_config(parallelize=ti.static(loop_chunks(layout)))
    for r, i, j in ti.ndrange(R, H, M):
        if counts[r, DONE] == 0 and not refused(r, reals, counts):
            accumulate(y0, lo, d, r, i, j, compensated)
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(R):
        if counts[r, DONE] == 0:
            if refused(r, reals, counts):
                counts[r, FALLBACK] = FALLBACK_STEPS
            else:
                s = counts[r, STAGES]
                elapsed[r] += ti.cast(reals[r, TAU], ti.f64) * share(ti.min(reached, s), s, r, counts, table)


@ti.func
def replica_pass(src: ti.template(), dst: ti.template(), carry: ti.template(), r, reals: ti.template(), beta, sc2,
                 mix: ti.template()):
    """One stencil pass of replica r on the calling thread: the steepest face of the field
    read; LOW, the least value of the field that the increment written makes, if below 0
    (else 0)."""
    local, low = walk_rows(src, dst, src, dst, carry, r, reals[r, STEP], beta, sc2, False, mix)
    reals[r, LOW] = low
    return local


@ti.func
def add_into(y0: ti.template(), lo: ti.template(), d: ti.template(), r, reals: ti.template(),
             counts: ti.template(), elapsed: ti.template(), table: ti.template(), j, compensated: ti.template()):
    """``commit`` for replica r, on the calling thread, its super step ending at stage j."""
    s = counts[r, STAGES]
    if not refused(r, reals, counts):
        for i, jj in ti.ndrange(y0.shape[1], y0.shape[2]):
            accumulate(y0, lo, d, r, i, jj, compensated)
        elapsed[r] += ti.cast(reals[r, TAU], ti.f64) * share(j, s, r, counts, table)
    else:
        counts[r, FALLBACK] = FALLBACK_STEPS


@prepared
@ti.kernel
def relax_in_thread(y0: ARR3, lo: ARR3, d1: ARR3, x: ARR3, y: ARR3, carry: ARR2, reals: ARR2, counts: ARR2,
                    elapsed: ARR1, bounds: ARR1, table: ARR3, count: ti.i32, layout: ti.template(), spread: ti.i32,
                    beta: float, sc2: float, thr2: float, explicit_safety: float, sts_safety: float,
                    start_passes: ti.i32, compensated: ti.template()) -> ti.i32:
    """Up to ``count`` stencil passes of each replica in one launch, a replica's passes all
    on one thread (layouts SERIAL and REPLICAS, as ``avalanche.relax_in_thread``), each
    replica through its own super steps (STAGE: the next stage of each, kept across
    launches); the same passes as ``first_stage``, ``next_stage`` and ``commit``, bit for
    bit. Stage 1 writes D_1 into d1, and into y where more stages follow; then odd stages
    write y and even ones x, each over the increment two stages older, which a stage reads
    at its own site only (``avalanche.put``); stage 2 reads x as its older increment, D_0,
    whose weight nu_2 is 0 (``stage_table``; skipping the read by a test on the weight made
    every stage 4-7 % slower). Three stencil passes in the kernel: a rotation through
    three buffers took six, and a stage 2 of its own (reading D_1 from d1, copying it into
    y) four, which took 8.5-10.3 s to compile against 7.5-7.8 s (128², float32). Returns
    how many replicas are not relaxed yet."""
    ti.loop_config(parallelize=ti.static(loop_chunks(layout, replicas=True)))
    for t in range(y0.shape[0] * spread):
        r = spread_out(t, spread)
        if r < 0:
            continue
        for _it in range(count):
            if counts[r, DONE] != 0:
                break
            j = counts[r, STAGE]
            s2 = 0.0
            if j <= 1 or counts[r, ITERS] == 0:           # a super step begins (0: never relaxed yet)
                plan(r, reals, counts, bounds, table, beta, explicit_safety, sts_safety, start_passes)
                s2 = replica_pass(y0, d1, carry, r, reals, beta, sc2, ("increment", y, counts))
                if s2 <= thr2:
                    counts[r, DONE] = 1
                else:
                    counts[r, ITERS] += 1
                    reals[r, STEEPEST] = s2
                    if counts[r, STAGES] == 1:
                        add_into(y0, lo, d1, r, reals, counts, elapsed, table, 1, compensated)
                    else:
                        counts[r, STAGE] = 2
            else:
                weigh(r, j, reals, counts, table)
                last = counts[r, STAGES] == j
                if j % 2 == 1:
                    s2 = replica_pass(x, y, carry, r, reals, beta, sc2, (y0, x, y, d1, reals))
                    if last:
                        add_into(y0, lo, y, r, reals, counts, elapsed, table, j, compensated)
                else:
                    s2 = replica_pass(y, x, carry, r, reals, beta, sc2, (y0, y, x, d1, reals))
                    if last:
                        add_into(y0, lo, x, r, reals, counts, elapsed, table, j, compensated)
                counts[r, ITERS] += 1
                reals[r, STEEPEST] = s2
                counts[r, STAGE] = 1 if last else j + 1
    return active_replicas(counts, layout)


@prepared
@ti.kernel
def commit_partial(y0: ARR3, lo: ARR3, d1: ARR3, x: ARR3, y: ARR3, reals: ARR2, counts: ARR2,
                   elapsed: ARR1, table: ARR3, layout: ti.template(), compensated: ti.template()):
    """After max_iterations in the middle of a super step: y0 += the last increment written
    (that of stage STAGE - 1, where ``relax_in_thread`` put it), as ``commit`` ends a super
    step cut short in the block path."""
    ti.loop_config(serialize=ti.static(layout != SITES))
    for r in range(y0.shape[0]):
        if counts[r, DONE] == 0:
            j = counts[r, STAGE] - 1
            if j == 1:
                add_into(y0, lo, d1, r, reals, counts, elapsed, table, j, compensated)
            elif j % 2 == 0 and j > 0:
                add_into(y0, lo, x, r, reals, counts, elapsed, table, j, compensated)
            elif j >= 3:
                add_into(y0, lo, y, r, reals, counts, elapsed, table, j, compensated)
            counts[r, STAGE] = 1
