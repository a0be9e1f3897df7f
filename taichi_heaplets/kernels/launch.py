"""How the kernels of a Simulation are launched: the plan (loop layouts, lanes, spreads,
iterations per launch) and the relaxation's launches (its buffers, its per-replica
state, the explicit and the super steps' drivers).

The plan. On GPUs every loop gives a thread one site (``SITES``) and there are no lanes.
On CPUs (kernels.lattice says what each layout does) a parallel loop is a dispatch to
the thread pool, which costs about as much as a relaxation iteration of a small
lattice, and a sleeping thread joins late; so lattices of up to SERIAL_MAX_SITES (all
replicas together) run every loop on the launching thread (``SERIAL``), larger ones a
row per thread (``ROWS``), and a batch of at least as many replicas as threads, over
REPLICA_MIN_SITES in all and each of at most REPLICA_MAX_SITES, relaxes a replica per
thread (``REPLICAS``: one dispatch per launch instead of one per sweep). The relaxation
runs on vectors of lanes where it can (at least MIN_LANES of them, kernels.avalanche),
where a sweep is so much cheaper that a dispatch per sweep pays off only on far larger
lattices: its own thresholds are LANES_SERIAL_MAX_SITES and LANES_REPLICA_MIN_SITES,
and where a row per thread it launches LANES_BLOCK sweeps at a time (lane code is slow
to compile, and longer launches ran no faster). Where a replica's iterations run on one
thread (IN_THREAD_LAYOUTS), a launch runs up to IN_THREAD_ITERATIONS and about
IN_THREAD_WORK site updates per thread (IN_THREAD_LANES_WORK on lanes), so that an
interrupt or a progress bar is not held up, but no fewer than check_interval; each
replica stops at its own convergence, so no iteration is wasted. Every layout gives
the same field bit for bit. The timings behind each threshold: docs/PERFORMANCE.md
("The launch plan's thresholds").

The relaxation. ``Relaxation`` holds the buffers a relaxation sweeps (the field and its
scratch buffer, or with lanes two lifted copies; float32's rounding remainders; the super
steps' increments and tables), the per-replica state (``Replicas``, one bundle for every
scheme) and launches the kernels of kernels.avalanche and kernels.rkl as the plan says.
Nothing in the plan depends on the scheme: every scheme shares the layouts, lanes,
spreads and the iterations-per-launch rule, and ``Relaxation.relax`` picks the driver
from the solver of the moment.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import taichi as ti

from .. import backend as _backend
from . import avalanche as _av
from . import lattice as _lattice
from . import rkl as _rkl
from .lattice import REPLICAS, ROWS, SERIAL, SITES

SERIAL_MAX_SITES = 2 ** 16
REPLICA_MIN_SITES = 2 ** 15
REPLICA_MAX_SITES = 2 ** 18
LANES_SERIAL_MAX_SITES = 2 ** 20
LANES_REPLICA_MIN_SITES = 2 ** 13
LANES_BLOCK = 2
IN_THREAD_ITERATIONS = 4096
IN_THREAD_WORK = 2 ** 22
IN_THREAD_LANES_WORK = 2 ** 25
IN_THREAD_LAYOUTS = (SERIAL, REPLICAS)
MIN_LANES = 2

_NP_DTYPES = {ti.i32: np.int32, ti.i64: np.int64, ti.f32: np.float32, ti.f64: np.float64}


def small(a) -> np.ndarray:
    """A NumPy copy of a small ndarray (a few values per replica), copied on the launching
    thread (``to_numpy`` would cost a thread-pool dispatch)."""
    out = np.empty(a.shape, dtype=_NP_DTYPES[a.dtype])
    (_lattice.copy_out_1d if len(a.shape) == 1 else _lattice.copy_out_2d)(a, out)
    return out


def lanes_for(backend, rows: int) -> int:
    """The lanes W of the relaxation (kernels.avalanche): the most, up to
    ``backend.lanes``, that divide the rows into W stripes; 0 (no vectors) on GPUs or
    when no MIN_LANES or more do."""
    W = backend.lanes
    while W >= MIN_LANES and rows % W:
        W //= 2
    return W if W >= MIN_LANES else 0


def loop_layout(backend, replicas: int, sites: int, lanes: int = 0) -> int:
    """The kernels' loop layout (kernels.lattice) for ``replicas`` lattices of ``sites``;
    ``lanes``: the layout of a relaxation on that many lanes."""
    if backend.is_gpu:
        return SITES
    total = replicas * sites
    if backend.cpu_threads == 1:
        return SERIAL
    serial_max, replica_min, replica_max = (LANES_SERIAL_MAX_SITES, LANES_REPLICA_MIN_SITES, None) if lanes \
        else (SERIAL_MAX_SITES, REPLICA_MIN_SITES, REPLICA_MAX_SITES)
    if replicas >= backend.cpu_threads and total > replica_min and (replica_max is None or sites <= replica_max):
        return REPLICAS
    return SERIAL if total <= serial_max else ROWS


@dataclass(frozen=True)
class LaunchPlan:
    """How one Simulation's kernels are launched: ``layout`` for the tap, the peak search
    and the measures, ``relax_layout`` for the relaxation on ``lanes`` lanes (0: plain
    rows), the spreads of their loops (kernels.lattice) and the iterations per launch.
    ``LaunchPlan.build`` gives the plan for a backend and a size (module docstring)."""

    replicas: int
    rows: int
    columns: int
    threads: int            # the backend's CPU threads
    layout: int
    relax_layout: int
    lanes: int
    row_spread: int         # loops over the R * N rows (tap, measures)
    column_spread: int      # loops over the R blocks of columns (peak search; lattice.column_blocks)
    start_spread: int       # the relaxation's first steepest face, over the R * N rows
    relax_spread: int       # the relaxation's sweeps: over its rows (of stripes), or its replicas
    lane_spread: int        # loops of the tap's layout over the R * N / lanes rows of stripes (peaks.nearest_on_lanes)

    @classmethod
    def build(cls, backend, replicas: int, rows: int, columns: int) -> "LaunchPlan":
        """The plan for ``replicas`` lattices of ``rows`` x ``columns`` on ``backend``."""
        lanes = lanes_for(backend, rows)
        sites = rows * columns
        return cls._of(backend.cpu_threads, replicas, rows, columns, loop_layout(backend, replicas, sites),
                       loop_layout(backend, replicas, sites, lanes), lanes)

    @classmethod
    def _of(cls, threads: int, R: int, N: int, M: int, layout: int, relax: int, lanes: int) -> "LaunchPlan":
        if lanes and (N % lanes or relax == SITES or lanes & (lanes - 1) or lanes < MIN_LANES):
            # vectors of other widths crash Taichi 1.7's CPU code generation (6 lanes: a segfault)
            raise ValueError(f"lanes = {lanes} must be a power of two from {MIN_LANES} that divides N = {N}, "
                             f"and needs a CPU layout")
        relax_spread = _lattice.spread(relax, R, replicas=True) if relax == REPLICAS \
            else _lattice.spread(relax, R * (N // lanes if lanes else N))
        return cls(R, N, M, threads, layout, relax, lanes, _lattice.spread(layout, R * N),
                   _lattice.spread(layout, R * _lattice.column_blocks(layout, M)), _lattice.spread(relax, R * N),
                   relax_spread, _lattice.spread(layout, R * (N // lanes if lanes else N)))

    def with_layout(self, backend, layout: int, relax: int | None = None, lanes: int | None = None) -> "LaunchPlan":
        """This plan in another ``layout`` (every layout gives the same field bit for bit),
        the relaxation in ``relax`` (None: the same) on ``lanes`` lanes (None: by
        ``lanes_for``; none in the ``SITES`` layout). Raises ValueError for lanes that do
        not divide the rows, are not a power of two from MIN_LANES, or come with a GPU
        layout."""
        relax = layout if relax is None else relax
        if lanes is None:
            lanes = 0 if relax == SITES else lanes_for(backend, self.rows)
        return self._of(self.threads, self.replicas, self.rows, self.columns, layout, relax, lanes)

    @property
    def lifted_tap(self) -> bool:
        """Whether the tap's kernels may work on the relaxation's lifted buffers: lanes, and
        a CPU layout for the tap as well."""
        return bool(self.lanes) and self.layout != SITES

    @property
    def in_thread(self) -> bool:
        """Whether a replica's relaxation iterations all run on one thread."""
        return self.relax_layout in IN_THREAD_LAYOUTS

    def iterations_per_launch(self, check_interval: int, left: int) -> int:
        """``check_interval`` where every sweep is a loop of its own; where a replica's
        iterations run on one thread, which checks each of them, more (up to
        IN_THREAD_ITERATIONS, about IN_THREAD_WORK site updates per thread). Even, so that
        the next launch starts from the first buffer again, but never more than ``left``
        before max_iterations (the last launch of a capped relaxation may be odd)."""
        count = check_interval
        if self.in_thread:
            threads = 1 if self.relax_layout == SERIAL else self.threads
            per_thread = -(-self.replicas // threads) * self.rows * self.columns
            work = IN_THREAD_LANES_WORK if self.lanes else IN_THREAD_WORK
            count = max(count, min(IN_THREAD_ITERATIONS, work // per_thread))
        count += count % 2
        return max(1, min(count, left))


class Replicas(NamedTuple):
    """The relaxation's per-replica state, one bundle (columns: kernels.avalanche):
    ``reals`` (R, NREALS) in the field's dtype, ``counts`` (R, NCOUNTS) int32 and
    ``elapsed`` (R,) float64, the relaxation time in units where eta = 1. A kernel takes
    them as its three arguments ``reals, counts, elapsed`` (``*replicas``)."""

    reals: Any
    counts: Any
    elapsed: Any

    @classmethod
    def allocate(cls, R: int, real) -> "Replicas":
        return cls(_backend.ndarray(real, shape=(R, _av.NREALS)), _backend.ndarray(ti.i32, shape=(R, _av.NCOUNTS)),
                   _backend.ndarray(ti.f64, shape=R))


class SuperSteps(NamedTuple):
    """The super steps' buffers (kernels.rkl): the field they step (with lanes the lifted
    copy), three increments (D_1 in the relaxation's second buffer, then two that the
    later stages write in turn, each over the one two stages older), the rounding
    remainders (float32), the stage table of ``scheme`` and its excess bounds."""

    field: Any
    increments: tuple
    remainders: Any
    table: Any
    bounds: Any
    scheme: str


class Relaxation:
    """The relaxation of one Simulation's field ``field`` (R, N, M), with ``scratch`` its
    second buffer, under ``model`` and ``solver`` (which the Simulation may replace),
    launched as ``plan`` says (module docstring). ``relax`` runs a whole relaxation;
    ``start``, ``launch`` and ``finish`` are the explicit scheme's steps of one, for
    benchmarks and tests."""

    def __init__(self, plan: LaunchPlan, field, scratch, model, solver, precision: str):
        self.plan = plan
        self.field = field
        self.scratch = scratch
        self.model = model
        self.solver = solver
        self.real = ti.f64 if precision == "f64" else ti.f32
        self.np_real = np.float64 if precision == "f64" else np.float32
        self.compensated = precision == "f32"       # float32 carries its rounding remainders (kernels.avalanche)
        self.replicas = Replicas.allocate(plan.replicas, self.real)
        self._buffers = None
        self._carry = None
        self._super = None

    def buffers(self) -> tuple:
        """(a, b, lo_a, lo_b) of the relaxation (kernels.avalanche): the field and the
        scratch buffer, or with lanes two lifted copies; the rounding remainders where
        compensated (else a and b again, unused). Allocated on first use."""
        if self._buffers is None:
            R, N, M, W = self.plan.replicas, self.plan.rows, self.plan.columns, self.plan.lanes
            if W:
                def alloc():
                    return _backend.ndarray(ti.types.vector(W, self.real), shape=(R, N // W, M))
                a, b = alloc(), alloc()
            else:
                def alloc():
                    return _backend.ndarray(self.real, shape=(R, N, M))
                a, b = self.field, self.scratch
            self._buffers = (a, b, alloc(), alloc()) if self.compensated else (a, b, a, b)
        return self._buffers

    def carry(self):
        """The row of faces that a replica's passes on one thread carry from row to row
        (kernels.avalanche.walk_rows): (R, M), of the lifted buffers' vectors with lanes.
        Allocated on first use."""
        if self._carry is None:
            R, M, W = self.plan.replicas, self.plan.columns, self.plan.lanes
            self._carry = _backend.ndarray(ti.types.vector(W, self.real) if W else self.real, shape=(R, M))
        return self._carry

    def _threshold2(self) -> float:
        """g^2 at which a replica counts as relaxed: (s_c + slope_tolerance)^2."""
        return (self.model.critical_slope + self.solver.slope_tolerance) ** 2

    def start(self) -> None:
        """In one launch: reset the per-replica state; the first step from the field's own
        steepest face; with lanes, the field lifted; the remainders cleared."""
        sc = self.model.critical_slope
        a, _b, lo_a, _lo_b = self.buffers()
        _av.start(self.field, a, lo_a, *self.replicas, self.plan.relax_layout, self.plan.start_spread,
                  self.model.beta, sc * sc, self.solver.dt_safety, bool(self.plan.lanes), self.compensated)

    def launch(self, count: int, thr2: float) -> int:
        """``count`` explicit iterations (even unless the last) in one launch; replicas whose
        steepest face has g^2 <= thr2 stop. Returns how many replicas are not relaxed yet."""
        sc = self.model.critical_slope
        rest = (self.plan.relax_layout, self.plan.relax_spread, self.model.beta, sc * sc, thr2, self.solver.dt_safety,
                self.compensated)
        if self.plan.in_thread:
            return _av.relax_in_thread(*self.buffers(), self.carry(), *self.replicas, count, *rest)
        state = (*self.buffers(), *self.replicas)
        if not self.plan.lanes:
            return _av.relax_block(*state, count, *rest)
        for first in range(0, count, LANES_BLOCK):      # on lanes, launches of LANES_BLOCK sweeps
            active = _av.relax_block(*state, min(LANES_BLOCK, count - first), *rest)
            if active == 0:
                break
        return active

    def finish(self) -> np.ndarray:
        """The relaxed field into the field buffer. Returns a NumPy copy of the counts
        (``Replicas``), copied in the same launch."""
        a, b, _lo_a, _lo_b = self.buffers()
        return self._finish(a, b)

    def _finish(self, a, b) -> np.ndarray:
        """The latest field from a or b (WHERE) into the field buffer, and the counts copied
        out; with a is b and no lanes (the super steps add their increments into the field itself)
        only the counts."""
        counts = self.replicas.counts
        out = np.empty(counts.shape, dtype=np.int32)
        if self.plan.lanes:
            _av.unlift(a, b, counts, self.field, out, self.plan.relax_layout)
        elif a is not b:
            _av.finish(a, b, counts, out, self.plan.relax_layout)
        else:
            _lattice.copy_out_2d(counts, out)
        return out

    def allocate(self) -> None:
        """Allocate now the buffers that a relaxation under the solver's scheme takes on first
        use, so that timing one (``heaplets bench``, ``heaplets accuracy``) leaves them out, as
        a run's taps do after its first (at 96 x 96 on a CPU, 0.8 ms for the explicit
        scheme's, 2 ms more for the super steps')."""
        self.buffers()
        if self.plan.in_thread:
            self.carry()
        if self.solver.scheme in _rkl.SUPER_STEP_SCHEMES:
            self._super_steps()

    def relax(self) -> tuple[np.ndarray, bool]:
        """Relax until no face slope exceeds s_c + slope_tolerance or max_iterations.
        Returns (the iterations per replica, whether max_iterations stopped it before
        every replica was relaxed)."""
        thr2 = self._threshold2()
        counts = (self._relax_super_steps(thr2) if self.solver.scheme in _rkl.SUPER_STEP_SCHEMES
                  else self._relax_explicit(thr2))
        return counts[:, _av.ITERS].astype(np.int64), bool(counts[:, _av.DONE].min() == 0)

    def elapsed(self) -> np.ndarray:
        """The last relaxation's time per replica in units where eta = 1 (the sum of its
        steps' eta*dt; under super steps, of their tau)."""
        return small(self.replicas.elapsed)

    def _relax_explicit(self, thr2: float) -> np.ndarray:
        s = self.solver
        self.start()
        total = 0
        while total < s.max_iterations:
            count = self.plan.iterations_per_launch(s.check_interval, s.max_iterations - total)
            total += count
            if self.launch(count, thr2) == 0:
                break
        return self.finish()

    def _super_steps(self) -> SuperSteps:
        """The super steps' buffers (``SuperSteps``), allocated on first use; the stage
        table refilled where the solver's scheme changed since."""
        scheme = self.solver.scheme
        if self._super is None:
            R, N, M, W = self.plan.replicas, self.plan.rows, self.plan.columns, self.plan.lanes
            a, b, lo_a, _lo_b = self.buffers()      # lo_a: the remainders where compensated
            shape, dtype = ((R, N // W, M), ti.types.vector(W, self.real)) if W else ((R, N, M), self.real)
            table = _backend.ndarray(self.real, shape=(len(_rkl.ROW_STAGES), _rkl.MAX_STAGES + 1, 4))
            table.from_numpy(_rkl.stage_table(scheme).astype(self.np_real))
            limits = np.asarray(_rkl.excess_bounds(self.model.critical_slope), dtype=self.np_real)
            bounds = _backend.ndarray(self.real, shape=len(limits))
            bounds.from_numpy(limits)
            self._super = SuperSteps(a, (b, *[_backend.ndarray(dtype, shape=shape) for _ in range(2)]), lo_a, table,
                                     bounds, scheme)
        elif self._super.scheme != scheme:
            self._super.table.from_numpy(_rkl.stage_table(scheme).astype(self.np_real))
            self._super = self._super._replace(scheme=scheme)
        return self._super

    def _relax_super_steps(self, thr2: float) -> np.ndarray:
        """The relaxation by super steps (kernels.rkl: schemes "rkl2" and "rkl1"). Where a
        replica's passes run on one thread (IN_THREAD_LAYOUTS), launches of many passes,
        each replica through its own super steps; elsewhere super steps of one launch per
        stage and one to add the increment, the host reading one integer per super step
        (the most stages any replica takes next)."""
        st = self._super_steps()
        y0, (d1, x, y), lo = st.field, st.increments, st.remainders
        s, plan, rep = self.solver, self.plan, self.replicas
        sc = self.model.critical_slope
        layout, beta, sc2, comp = plan.relax_layout, self.model.beta, sc * sc, self.compensated
        safeties = (s.dt_safety * _rkl.EXPLICIT_SHARE, s.dt_safety * 2 * _rkl.STS_SAFETY, _rkl.START_PASSES)
        self.start()
        total = 0
        if plan.in_thread:
            while total < s.max_iterations:
                count = plan.iterations_per_launch(s.check_interval, s.max_iterations - total)
                active = _rkl.relax_in_thread(y0, lo, d1, x, y, self.carry(), *rep, st.bounds, st.table, count, layout,
                                              plan.relax_spread, beta, sc2, thr2, *safeties, comp)
                total += count
                if active == 0:
                    break
            else:
                _rkl.commit_partial(y0, lo, d1, x, y, *rep, st.table, layout, comp)
        else:
            while total < s.max_iterations:
                most = _rkl.first_stage(y0, d1, rep.reals, rep.counts, st.bounds, st.table, layout, plan.relax_spread,
                                        beta, sc2, thr2, *safeties)
                if most == 0:
                    break
                total += 1
                older, last, reached = d1, d1, 1        # stage 2's D_0, whose weight nu_2 is 0: D_1
                for j in range(2, most + 1):
                    if total >= s.max_iterations:
                        break
                    dst = x if j % 2 == 0 else y        # over D_{j-2} from stage 4 on, as in-thread
                    _rkl.next_stage(y0, last, dst, older, d1, rep.reals, rep.counts, st.table, j, layout,
                                    plan.relax_spread, beta, sc2)
                    older, last, reached = last, dst, j
                    total += 1
                _rkl.commit(y0, lo, last, *rep, st.table, reached, layout, comp)
        return self._finish(y0, y0)
