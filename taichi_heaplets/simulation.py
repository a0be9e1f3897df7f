"""Simulation: the height field n(x, k) of one lattice or a batch of replicas, and
the tap -> relax cycle of the model.

Fields have a leading replica axis (R, N, M) from the start. A Simulation made
without ``replicas=`` is one lattice: ``heights()`` is (N, M) and each history
column is 1-D. With ``replicas=R`` (or a list of models or seeds) ``heights()`` is
(R, N, M) and history columns are (taps, R); every replica has its own seed and
tapping intensity and evolves exactly as it would alone.
"""
from __future__ import annotations

import warnings
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import taichi as ti

from . import backend as _backend
from . import initial as _initial
from . import reference as _ref
from .kernels import avalanche as _av
from .kernels import lattice as _lattice
from .kernels import reductions as _red
from .kernels import rkl as _rkl
from .kernels import tap as _tap
from .params import ModelParams, SolverParams, check_heights, check_int
from .peak_rules import PEAK_RULES
from .runloop import Guard, SimulationError, stop_rule  # noqa: F401  (simulation.SimulationError)
from .schema import MEASURES  # noqa: F401  (simulation.MEASURES)

STATE_KEYS = ("heights", "k", "seeds", "models", "solver", "batched")     # what from_state needs
MAX_MASS = 2.0 ** 30   # grains per replica: the fixed-point scatter holds 2**31 on one site


class RelaxationWarning(UserWarning):
    """A relaxation stopped at ``SolverParams.max_iterations`` before it converged."""


# Loop layouts on CPUs (kernels.lattice), from side-by-side timings on two cores where a
# dispatch to the thread pool costs about 0.1 ms and a sleeping thread can take
# milliseconds to join (docs/PERFORMANCE.md). Up to SERIAL_MAX_SITES (all replicas
# together) every loop stays on the launching thread: whole taps at 160 x 160 ran as
# fast so as with a row per thread (0.070 against 0.077 s), at 256 x 256 1.4x slower
# (0.205 against 0.142 s). A batch of at least as many replicas as threads,
# over REPLICA_MIN_SITES in all and each at most REPLICA_MAX_SITES, relaxes a replica
# per thread: one dispatch per launch instead of one per sweep (10 x 80 x 80: 1.7x the
# serial rate, rows 1.3x).
SERIAL_MAX_SITES = 2 ** 15
REPLICA_MIN_SITES = 2 ** 15
REPLICA_MAX_SITES = 2 ** 18
# A relaxation on lanes (kernels.avalanche) sweeps up to 12x faster, so a dispatch per sweep
# pays off only on larger lattices. Per iteration, in-thread on one thread against a row
# per thread on two: 40 against 234 us at 256 x 256, 194 against 427 at 512 x 512, 810
# against 812 at 1024 x 1024, 5.1 against 3.2 ms at 2048 x 2048 (in f32 a site moves 16
# bytes per iteration with its rounding remainder, so 1024 x 1024 is near the copy
# bandwidth on one core already); a replica per thread against one thread: 6.1 against
# 8.6 us for 4 x 48 x 48, 2.0 against 1.1 us for 4 x 16 x 16, 839 against 916 us (rows)
# for 2 x 1024 x 1024. Where a row per thread, launches of LANES_BLOCK sweeps: LLVM took
# 1.2 s to compile two fused sweeps of lane code, 15 s for 8 and a minute for 16, while a
# launch of 2 ran as fast as one of 4 or 8 at 1024 x 1024.
LANES_SERIAL_MAX_SITES = 2 ** 20
LANES_REPLICA_MIN_SITES = 2 ** 13
LANES_BLOCK = 2
# Where a replica's iterations run on one thread (SERIAL, REPLICAS), a launch runs up to
# IN_THREAD_ITERATIONS and about IN_THREAD_WORK site updates per thread (some 30 ms, so
# that an interrupt or a progress bar is not held up; on lanes IN_THREAD_LANES_WORK),
# but no fewer than check_interval; each replica stops at its own convergence, so no
# iteration is wasted.
IN_THREAD_ITERATIONS = 256
IN_THREAD_WORK = 2 ** 22
IN_THREAD_LANES_WORK = 2 ** 25
IN_THREAD_LAYOUTS = (_av.SERIAL, _av.REPLICAS)
# The relaxation runs on vectors of lanes where it can (kernels.avalanche): at least
# MIN_LANES of them.
MIN_LANES = 2


def _lanes(backend, rows: int) -> int:
    """The lanes W of the relaxation (kernels.avalanche): the most, up to
    ``backend.lanes``, that divide the rows into W stripes; 0 (no vectors) on GPUs or
    when no MIN_LANES or more do."""
    W = backend.lanes
    while W >= MIN_LANES and rows % W:
        W //= 2
    return W if W >= MIN_LANES else 0


def _loop_layout(backend, replicas: int, sites: int, lanes: int = 0) -> int:
    """The kernels' loop layout (kernels.lattice) for ``replicas`` lattices of ``sites``;
    ``lanes``: the layout of a relaxation on that many lanes."""
    if backend.is_gpu:
        return _av.SITES
    total = replicas * sites
    if backend.cpu_threads == 1:
        return _av.SERIAL
    serial_max, replica_min, replica_max = (LANES_SERIAL_MAX_SITES, LANES_REPLICA_MIN_SITES, None) if lanes \
        else (SERIAL_MAX_SITES, REPLICA_MIN_SITES, REPLICA_MAX_SITES)
    if replicas >= backend.cpu_threads and total > replica_min and (replica_max is None or sites <= replica_max):
        return _av.REPLICAS
    return _av.SERIAL if total <= serial_max else _av.ROWS


_NP_DTYPES = {ti.i32: np.int32, ti.i64: np.int64, ti.f32: np.float32, ti.f64: np.float64}


def _small(a) -> np.ndarray:
    """A NumPy copy of a small ndarray (a few values per replica)."""
    out = np.empty(a.shape, dtype=_NP_DTYPES[a.dtype])
    (_lattice.copy_out_1d if len(a.shape) == 1 else _lattice.copy_out_2d)(a, out)
    return out


def _shape(shape) -> tuple[int, int]:
    if isinstance(shape, (int, np.integer)) and not isinstance(shape, bool):
        shape = (shape, shape)
    try:
        N, M = shape
    except (TypeError, ValueError):
        raise ValueError(f"shape = {shape!r} is not allowed; give (N, M) or N, with N, M >= 1") from None
    return (check_int("shape[0] (N)", N, lo=1, hi=2 ** 15), check_int("shape[1] (M)", M, lo=1, hi=2 ** 15))


def _listed(value) -> list | None:
    """A list of the items of a sequence (list, tuple, array, ...); None for anything else."""
    if isinstance(value, (str, bytes, dict)) or value is None:
        return None
    try:
        return list(value)
    except TypeError:
        return None


def _models(model, R: int | None) -> list[ModelParams]:
    if isinstance(model, ModelParams):
        return [model] * (R or 1)
    models = _listed(model)
    if not models or not all(isinstance(m, ModelParams) for m in models):
        raise ValueError(f"model = {model!r} is not allowed; give a ModelParams or a non-empty list of them "
                         "(one per replica)")
    if R is not None and len(models) != R:
        raise ValueError(f"model: {len(models)} ModelParams given for replicas = {R}")
    first = models[0].replace(tapping_intensity=0.0)
    for m in models[1:]:
        if m.replace(tapping_intensity=0.0) != first:
            raise ValueError("model: replicas of one Simulation may differ only in tapping_intensity; "
                             "run other parameters as separate Simulations")
    return models


def _seeds(seed, R: int) -> list[int]:
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        seeds = [int(seed) + r for r in range(R)]
    else:
        seeds = _listed(seed)
        if seeds is None or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in seeds):
            raise ValueError(f"seed = {seed!r} is not allowed; give an integer in [0, 2**32) or a list of "
                             "them (one per replica)")
        seeds = [int(s) for s in seeds]
        if len(seeds) != R:
            raise ValueError(f"seed: {len(seeds)} seeds given for {R} replicas")
    for s in seeds:
        check_int("seed", s, lo=0, hi=2 ** 32 - 1)
    return seeds


class Simulation:
    """A tapped granular layer on an N x M periodic lattice (the paper's model).

    shape       (N, M) or N for N x N.
    model       ModelParams, or a sequence of them (one per replica; they may differ only
                in tapping_intensity).
    solver      SolverParams of the relaxation (default SolverParams()).
    seed        int (replica r gets seed + r) or one seed per replica, each in [0, 2**32).
    replicas    None for one lattice, or the number R of replicas in the batch.
    initial     None: the paper's state (uniform in [0, 5] from the seed, then relaxed);
                the name of an initial state of ``initial.INITIAL_STATES`` or a dict of
                its options with ``kind`` ({"kind": "two_heaps", "overlap": 0.5}), built
                and relaxed unless its relax is false; or an array (N, M) or (R, N, M)
                taken as it is.
    """

    def __init__(self, shape, model: ModelParams | Sequence[ModelParams], solver: SolverParams | None = None,
                 *, seed: int | Sequence[int] = 0, replicas: int | None = None,
                 initial: np.ndarray | str | dict[str, Any] | None = None):
        N, M = _shape(shape)
        if replicas is not None:
            replicas = check_int("replicas", replicas, lo=1, hi=2 ** 16)
        if replicas is None and not isinstance(model, ModelParams):
            replicas = len(_models(model, None))
        if replicas is None and not isinstance(seed, (int, np.integer)):
            replicas = len(_seeds(seed, len(_listed(seed) or [])))
        self.batched = replicas is not None
        R = replicas or 1
        self.models = _models(model, R)
        self.model = self.models[0]
        self.solver = solver if solver is not None else SolverParams()
        if not isinstance(self.solver, SolverParams):
            raise ValueError("solver must be a SolverParams")
        self.seeds = _seeds(seed, R)
        spec = _initial.simulation_spec(initial, (N, M), replicas)
        self.shape = (R, N, M)
        self.k = 0
        self.backend = _backend.current()
        self._generation = _backend.generation()
        lanes = _lanes(self.backend, N)
        self._set_layout(_loop_layout(self.backend, R, N * M), _loop_layout(self.backend, R, N * M, lanes), lanes)
        self._real = self.backend.real
        self._np_real = np.float64 if self.backend.precision == "f64" else np.float32
        self._allocate()
        self.last_iterations = np.zeros(R, dtype=np.int64)
        if spec is None:
            self.set_heights(initial)
        else:
            start = _initial.heights(spec, (N, M), self.model, self.seeds, self._np_real)
            self.set_heights(start[0] if start.ndim == 3 and not self.batched else start)
            if spec.get("relax", True):
                self.relax()

    def _set_layout(self, layout: int, relax: int | None = None, lanes: int | None = None) -> None:
        """The kernels' loop layout and the matching spreads (kernels.lattice): ``layout``
        for the tap and the measures, ``relax`` for the relaxation (None: the same), whose
        lanes are ``lanes`` (None: by ``_lanes``; none in the ``SITES`` layout)."""
        R, N, M = self.shape
        relax = layout if relax is None else relax
        self._layout = layout
        self._relax_layout = relax
        self._lanes = (0 if relax == _av.SITES else _lanes(self.backend, N)) if lanes is None else lanes
        if self._lanes and (N % self._lanes or relax == _av.SITES):
            raise ValueError(f"lanes = {self._lanes} must divide N = {N} and needs a CPU layout")
        self._row_spread = _lattice.spread(layout, R * N)
        self._column_spread = _lattice.spread(layout, R * M)
        self._start_spread = _lattice.spread(relax, R * N)
        self._relax_spread = _lattice.spread(relax, R, replicas=True) if relax == _av.REPLICAS \
            else _lattice.spread(relax, R * (N // self._lanes if self._lanes else N))
        self._buffers = None
        self._rkl = None

    # ------------------------------------------------------------ allocation
    def _allocate(self):
        R, N, M = self.shape
        real = self._real
        self._n = _backend.ndarray(real, shape=self.shape)
        self._m = _backend.ndarray(real, shape=self.shape)       # second buffer; the scatter's scratch
        self._acc = _backend.ndarray(ti.i64, shape=self.shape)
        # float32 relaxations carry their rounding remainders (see kernels.avalanche)
        self._compensated = self.backend.precision == "f32"
        # the peak rule (peak_rules) where there is a screening term: its n_T and scratch
        # buffers; the tap reads n_T where the rule computes one, else n itself
        self._peak_rule = PEAK_RULES[self.model.peak_rule] if self.model.screening > 0 else None
        self._screened = self._peak_rule is not None and self._peak_rule.screens
        self._top, self._peak_scratch = self._peak_rule.allocate(self.shape, real) if self._screened else (None, ())
        self._a_eff = _backend.ndarray(real, shape=R)
        self._mean = _backend.ndarray(real, shape=R)
        self._seed = _backend.ndarray(ti.u32, shape=R)
        self._unstable = _backend.ndarray(ti.i32, shape=R)
        self._smax2 = _backend.ndarray(real, shape=R)
        self._step = _backend.ndarray(real, shape=R)
        self._where = _backend.ndarray(ti.i32, shape=R)
        self._done = _backend.ndarray(ti.i32, shape=R)
        self._iters = _backend.ndarray(ti.i32, shape=R)
        self._last2 = _backend.ndarray(real, shape=R)
        self._out = _backend.ndarray(ti.f64, shape=(R, _red.NCOLS))
        self._out_rows = _backend.ndarray(ti.f64, shape=(R, N, _red.NCOLS))
        self._seed.from_numpy(np.asarray(self.seeds, dtype=np.uint32))

    # ------------------------------------------------------------ state
    @property
    def replicas(self) -> int:
        return self.shape[0]

    @property
    def lattice(self) -> tuple[int, int]:
        return self.shape[1:]

    def heights(self, replica: int | None = None) -> np.ndarray:
        """A numpy copy of n(x, k): (N, M) for one lattice, (R, N, M) for a batch."""
        a = self._n.to_numpy()
        if replica is not None:
            return a[replica]
        return a if self.batched else a[0]

    def set_heights(self, heights, mean_thickness=None) -> None:
        """Replace the field. (N, M) sets every replica; (R, N, M) one field each.
        mean_thickness: nbar per replica (None: the mass of ``heights`` over N*M); a
        checkpoint passes the nbar of its run so that a resumed run stays bit-identical."""
        R, N, M = self.shape
        a = np.asarray(heights)
        expected = (R, N, M) if self.batched else (N, M)
        a = check_heights(a, a.shape if a.shape in ((N, M), (R, N, M)) else expected)
        if a.ndim == 2:
            a = np.broadcast_to(a, self.shape)
        a = np.ascontiguousarray(a, dtype=self._np_real)
        mass = a.astype(np.float64).sum(axis=(1, 2))
        if (mass > MAX_MASS).any():
            raise ValueError(f"heights: total mass {mass.max():.4g} grains exceeds the allowed {MAX_MASS:.4g} "
                             "per replica (the range of the exact fixed-point scatter)")
        self._n.from_numpy(a)
        self.mean_thickness = mass / (N * M) if mean_thickness is None else \
            np.broadcast_to(np.asarray(mean_thickness, dtype=np.float64), (R,)).copy()
        self._mean.from_numpy(self.mean_thickness.astype(self._np_real))
        self._a_eff.from_numpy(np.array([m.effective_intensity(nb) for m, nb in zip(self.models, self.mean_thickness)],
                                        dtype=self._np_real))
        self.initial_mass = mass

    # ------------------------------------------------------------ the model
    def peak_heights(self) -> np.ndarray | None:
        """Compute n_T into the device field and return a copy (a copy of n where the peak
        rule's n_T is n itself; None when screening = 0)."""
        if self._peak_rule is None:
            return None
        if not self._screened:
            return self.heights()
        self._compute_peaks()
        a = self._top.to_numpy()
        return a if self.batched else a[0]

    def _compute_peaks(self):
        """n_T of the field into the n_T buffer, by the peak rule's kernels."""
        self._peak_rule.compute(self._n, self._top, self._peak_scratch, self.model, self._layout,
                                self._column_spread)

    def tap(self) -> None:
        """One tap: every site with dv > 0 sends all its grains on random hops."""
        if self._screened:
            self._compute_peaks()
        self.k += 1
        self._scatter()

    def _scatter(self) -> None:
        """The hops of tap k (n_T computed already)."""
        top = self._top if self._screened else self._n
        _tap.scatter(self._n, top, self._m, self._acc, self._a_eff, self._seed, self._unstable,
                     self.k & 0xFFFFFFFF, self.model.hop_scale, self.model.screening_weight, self._screened,
                     self._layout, self._row_spread)

    def relax(self) -> int | np.ndarray:
        """Relax until no face slope exceeds s_c + slope_tolerance. Returns the iterations
        (an int, or one per replica)."""
        s = self.solver
        sc = self.model.critical_slope
        if s.scheme == "rkl2":
            capped = self._relax_rkl2((sc + s.slope_tolerance) ** 2)
        else:
            self._relax_start()
            total = 0
            while True:
                count = self._iterations_per_launch(s.max_iterations - total)
                active = self._relax_launch(count, (sc + s.slope_tolerance) ** 2)
                total += count
                if active == 0:
                    break
                if total >= s.max_iterations:
                    break
            capped = active != 0
            self._relax_finish()
        if capped:
            warnings.warn(f"relaxation stopped at max_iterations = {s.max_iterations} before every face "
                          f"slope fell below s_c + {s.slope_tolerance:g} (tap k = {self.k})",
                          RelaxationWarning, stacklevel=2)
        self.last_iterations = _small(self._iters).astype(np.int64)
        return self.last_iterations.copy() if self.batched else int(self.last_iterations[0])

    def _rkl_state(self) -> dict:
        """The buffers and per-replica arrays of the rkl2 relaxation (kernels.rkl): the
        field (with lanes a lifted copy) and four increments, the stage table and the
        excess bounds. Allocated on first use."""
        if self._rkl is None:
            R, N, M = self.shape
            W = self._lanes
            real = self._real
            a, b, lo_a, _lo_b = self._relax_buffers()      # lo_a: the remainders where compensated
            if W:
                fields = [a, b, *[_backend.ndarray(ti.types.vector(W, real), shape=(R, N // W, M)) for _ in range(3)]]
            else:
                fields = [self._n, self._m, *[_backend.ndarray(real, shape=self.shape) for _ in range(3)]]
            table = _backend.ndarray(real, shape=(len(_rkl.STAGE_TABLE), _rkl.MAX_STAGES + 1, 4))
            table.from_numpy(_rkl.stage_table().astype(self._np_real))
            bounds = _backend.ndarray(real, shape=len(_rkl.STAGE_TABLE))
            bounds.from_numpy(np.asarray(_rkl.excess_bounds(self.model.critical_slope), dtype=self._np_real))
            self._rkl = {"field": fields[0], "increments": fields[1:], "remainders": lo_a, "table": table,
                         "bounds": bounds,
                         "stages": _backend.ndarray(ti.i32, shape=R), "row": _backend.ndarray(ti.i32, shape=R),
                         "tau": _backend.ndarray(real, shape=R), "weights": _backend.ndarray(real, shape=(R, 3)),
                         "stage": _backend.ndarray(ti.i32, shape=R), "fallback": _backend.ndarray(ti.i32, shape=R),
                         "low": _backend.ndarray(real, shape=R),
                         "spread": _lattice.spread(self._relax_layout, R * (N // W if W else N))}
        return self._rkl

    def _relax_rkl2(self, thr2: float) -> bool:
        """The rkl2 relaxation (kernels.rkl). Where a replica's passes run on one thread
        (IN_THREAD_LAYOUTS), launches of many passes, each replica through its own super
        steps; elsewhere super steps of one launch per stage and one to add the increment,
        the host reading one integer per super step (the most stages any replica takes
        next). Returns whether max_iterations stopped it before every replica was relaxed."""
        st = self._rkl_state()
        y0, (d1, *rest) = st["field"], st["increments"]
        s = self.solver
        sc = self.model.critical_slope
        layout, beta, sc2 = self._relax_layout, self.model.beta, sc * sc
        safeties = (s.dt_safety * _rkl.EXPLICIT_SHARE, s.dt_safety * 2 * _rkl.STS_SAFETY, _rkl.EXPLICIT_PASSES)
        per = (self._smax2, self._done, self._iters, self._last2, st["stages"], st["row"], st["tau"], self._step,
               st["fallback"])
        _av.start(self._n, self._smax2, self._done, self._iters, self._last2, self._step, self._where, layout,
                  self._start_spread, beta, sc2, s.dt_safety)
        if self._lanes:
            _av.lift(self._n, y0, layout)
        lo, comp = st["remainders"], self._compensated
        if comp:
            _av.clear(lo, layout)
        total = 0
        if layout in IN_THREAD_LAYOUTS:
            while total < s.max_iterations:
                count = self._iterations_per_launch(s.max_iterations - total)
                active = _rkl.relax_in_thread(y0, lo, d1, *rest, st["weights"], *per, st["stage"], st["bounds"],
                                              st["table"], count, layout, self._relax_spread, beta, sc2, thr2,
                                              *safeties, comp)
                total += count
                if active == 0:
                    break
            else:
                _rkl.commit_partial(y0, lo, d1, *rest, self._done, st["stage"], st["stages"], st["fallback"], layout,
                                    comp)
        else:
            spread = st["spread"]
            while total < s.max_iterations:
                most = _rkl.first_stage(y0, d1, *per, st["bounds"], st["table"], layout, spread, beta, sc2, thr2,
                                        *safeties)
                if most == 0:
                    break
                total += 1
                older, last = d1, d1
                for j in range(2, most + 1):
                    if total >= s.max_iterations:
                        break
                    dst = next(b for b in rest if b is not last and b is not older)
                    _rkl.next_stage(y0, last, dst, older, d1, st["weights"], *per, st["table"], j, layout, spread,
                                    beta, sc2)
                    older, last = last, dst
                    total += 1
                _rkl.commit(y0, lo, last, self._done, st["stages"], st["fallback"], st["low"], layout, comp)
        if self._lanes:
            _av.unlift(y0, y0, self._where, self._n, layout)
        return _small(self._done).min() == 0

    def _relax_buffers(self) -> tuple:
        """(a, b, lo_a, lo_b) of the relaxation (kernels.avalanche): the field and the
        scratch buffer, or with lanes two lifted copies; the rounding remainders where
        compensated (else a and b again, unused). Allocated on first use."""
        if self._buffers is None:
            R, N, M = self.shape
            W = self._lanes
            if W:
                def alloc():
                    return _backend.ndarray(ti.types.vector(W, self._real), shape=(R, N // W, M))
                a, b = alloc(), alloc()
            else:
                def alloc():
                    return _backend.ndarray(self._real, shape=self.shape)
                a, b = self._n, self._m
            self._buffers = (a, b, alloc(), alloc()) if self._compensated else (a, b, a, b)
        return self._buffers

    def _relax_start(self) -> None:
        """Reset the per-replica state; the first step from the field's own steepest face;
        with lanes, the field lifted."""
        sc = self.model.critical_slope
        _av.start(self._n, self._smax2, self._done, self._iters, self._last2, self._step, self._where, self._relax_layout,
                  self._start_spread, self.model.beta, sc * sc, self.solver.dt_safety)
        a, _b, lo_a, _lo_b = self._relax_buffers()
        if self._lanes:
            _av.lift(self._n, a, self._relax_layout)
        if self._compensated:
            _av.clear(lo_a, self._relax_layout)

    def _relax_finish(self) -> None:
        """The relaxed field into the field buffer."""
        a, b, _lo_a, _lo_b = self._relax_buffers()
        if self._lanes:
            _av.unlift(a, b, self._where, self._n, self._relax_layout)
        else:
            _av.finish(a, b, self._where, self._relax_layout)

    def _iterations_per_launch(self, left: int) -> int:
        """``check_interval`` where every sweep is a loop of its own; where a replica's
        iterations run on one thread, which checks each of them, more (see
        IN_THREAD_ITERATIONS). Even, so that the next launch starts from the first
        buffer again, but never more than ``left`` before max_iterations (the last
        launch of a capped relaxation may be odd)."""
        count = self.solver.check_interval
        if self._relax_layout in IN_THREAD_LAYOUTS:
            R, N, M = self.shape
            threads = 1 if self._relax_layout == _av.SERIAL else self.backend.cpu_threads
            per_thread = -(-R // threads) * N * M
            work = IN_THREAD_LANES_WORK if self._lanes else IN_THREAD_WORK
            count = max(count, min(IN_THREAD_ITERATIONS, work // per_thread))
        count += count % 2
        return max(1, min(count, left))

    def _relax_launch(self, count: int, thr2: float) -> int:
        """``count`` iterations (even unless the last) in one launch; replicas whose
        steepest face has g^2 <= thr2 stop. Returns how many replicas are not relaxed yet."""
        sc = self.model.critical_slope
        state = (*self._relax_buffers(), self._smax2, self._done, self._iters, self._last2, self._step, self._where)
        rest = (self._relax_layout, self._relax_spread, self.model.beta, sc * sc, thr2, self.solver.dt_safety,
                self._compensated)
        if self._relax_layout in IN_THREAD_LAYOUTS:
            return _av.relax_in_thread(*state, count, *rest)
        if not self._lanes:
            return _av.relax_block(*state, count, *rest)
        # on lanes, launches of LANES_BLOCK sweeps (see there)
        for first in range(0, count, LANES_BLOCK):
            active = _av.relax_block(*state, min(LANES_BLOCK, count - first), *rest)
            if active == 0:
                break
        return active

    def step(self) -> int | np.ndarray:
        """One tap and its relaxation. Returns the relaxation iterations."""
        self.tap()
        return self.relax()

    # ------------------------------------------------------------ measures
    def measure(self) -> dict[str, np.ndarray]:
        """The measures of the current field, one value per replica (always arrays)."""
        _red.measures(self._n, self._mean, self._out_rows, self._out, self._layout, self._row_spread)
        o = _small(self._out)
        mass = o[:, _red.MASS]
        l, V = _ref.heap_size(mass, o[:, _red.SUM_SQ])
        return {"mass": mass, "l": l, "V": V, "max_slope": np.sqrt(o[:, _red.SLOPE2]),
                "peaks": o[:, _red.PEAKS].astype(np.int64), "min": o[:, _red.MIN], "max": o[:, _red.MAX],
                "nonfinite": o[:, _red.NONFINITE].astype(np.int64)}

    def unstable_sites(self) -> np.ndarray:
        """The sites with dv > 0 in the last tap, per replica."""
        return _small(self._unstable).astype(np.int64)

    def run(self, taps: int, recorders: Iterable[Any] = (), *, progress: Any = None,
            guard: Guard | None = None, stop: Callable[["Simulation", dict], bool] | None = None
            ) -> dict[str, np.ndarray]:
        """Tap and relax ``taps`` times (through ``runloop.run``). Returns the history: one
        record per tap, numpy arrays keyed by measure (``MEASURES``): 1-D for one lattice,
        (taps, R) for a batch.

        recorders  objects with ``initialize(sim)``, ``handle(sim, record)`` (called when
                   ``recorder.due(k)``), ``finalize(sim)``: files, frames (see recorders).
        progress   an object with ``update(record)`` and ``close()`` (see recorders).
        guard      Guard(): stop with SimulationError on NaN, negative n or mass drift.
        stop       ``stop(sim, record) -> bool``: end the run early (e.g. saturation).
        """
        from . import runloop
        callbacks = [guard or Guard(), *recorders]
        if progress is not None:
            callbacks.append(progress if hasattr(progress, "handle") else runloop.ProgressCallback(progress))
        if stop is not None:
            callbacks.append(stop_rule(stop))
        return runloop.run(self, taps, callbacks)

    # ------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        """Everything needed to continue this run exactly (``from_state``)."""
        return {"heights": self._n.to_numpy(), "k": self.k, "seeds": np.asarray(self.seeds, dtype=np.int64),
                "models": [m.to_dict() for m in self.models], "solver": self.solver.to_dict(),
                "batched": self.batched, "precision": self.backend.precision,
                "mean_thickness": self.mean_thickness.copy()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Simulation":
        """A Simulation that continues exactly from ``state`` (``Simulation.state()``, or
        the state of ``recorders.read_checkpoint``). Raises ValueError naming a missing
        or bad entry."""
        if not isinstance(state, dict):
            raise ValueError(f"state must be a dict from Simulation.state(), got {type(state).__name__}")
        missing = [key for key in STATE_KEYS if key not in state]
        if missing:
            raise ValueError(f"state is missing {', '.join(map(repr, missing))}; a state holds "
                             f"{', '.join(STATE_KEYS)} (from Simulation.state() or read_checkpoint)")
        heights = np.asarray(state["heights"])
        if heights.ndim != 3 or 0 in heights.shape:
            raise ValueError(f"state['heights'] has shape {heights.shape}; it must be (R, N, M)")
        try:
            models = [ModelParams(**m) for m in state["models"]]
            solver = SolverParams(**state["solver"])
        except TypeError as e:
            raise ValueError(f"state['models'] or state['solver']: {e}") from None
        if len(models) != heights.shape[0]:
            raise ValueError(f"state['models'] has {len(models)} entries for {heights.shape[0]} replicas")
        seeds = np.asarray(state["seeds"])
        if seeds.shape != (heights.shape[0],) or seeds.dtype.kind not in "iu":
            raise ValueError(f"state['seeds'] = {state['seeds']!r} must hold one integer per replica "
                             f"({heights.shape[0]})")
        batched = bool(state["batched"])
        sim = cls(heights.shape[1:], models if batched else models[0], solver,
                  seed=[int(s) for s in state["seeds"]] if batched else int(state["seeds"][0]),
                  initial=heights if batched else heights[0])
        if "mean_thickness" in state:
            sim.set_heights(heights if batched else heights[0], mean_thickness=state["mean_thickness"])
        sim.k = int(state["k"])
        return sim


# ---------------------------------------------------------------- a re-initialised backend
def _checked(method):
    """``method``, first checking that Taichi was not re-initialised since the
    Simulation was made (one integer comparison per call; kernels are not touched)."""
    import functools

    @functools.wraps(method)
    def entry(self, *args, **kwargs):
        if self._generation != _backend.generation():
            _backend.check_generation(self._generation)
        return method(self, *args, **kwargs)
    return entry


for _name in ("tap", "relax", "step", "run", "measure", "heights", "set_heights", "state", "peak_heights"):
    setattr(Simulation, _name, _checked(getattr(Simulation, _name)))
del _name
