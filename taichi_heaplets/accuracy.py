"""Error against wall time of the relaxation's numerical settings.

For one fixed initial state and seed, two cases are run under a grid of solver
settings (``SolverParams``: dt_safety c, slope_tolerance, check_interval; float32 and
float64):

relax   the initial state (the paper's random heights, or the scene's), relaxed once;
heap    a lone column on an empty lattice, relaxed into a cone of radius about a
        quarter of the lattice: the heap's slope ends up to ``slope_tolerance`` above s_c,
        and V = l**3 grows as the cube of that slope, so this case shows the bias the
        tolerance puts into heaps (which the saturated V of a long run inherits);
tap     one whole tap (tap + relaxation) from a fixed state with heaps: the state after
        ``start_tap`` taps (run once, float64, the explicit scheme at the default
        dt_safety and tolerance), or, with start_tap = 0,
        the reference's relaxed initial state. Every setting starts from that field and
        draws the same random numbers, so the tapped field is the same and only its
        relaxation differs. This is the relaxation a run spends its time on;
taps    a few whole taps from there (the same run, after its last tap): how the
        difference grows from tap to tap. The tap rule is discontinuous (a site sends
        all its grains away or none), so after a few taps a tiny difference has moved
        whole sites' worth of grains: pointwise errors there saturate at the level the
        reference check also shows, and V is the measure to read.

Each result is compared with a tight reference (float64, a small dt and a small
tolerance, ``REFERENCE``): L1 (mean |n - n_ref| per site, in grains), Linf
(max |n - n_ref|), the relative error of V = l**3, and the run's own relative mass
drift, beside its wall time (the best of ``repeats``; compilation is done before the
clock starts and reported apart). A point is on the Pareto front of a case and an
error measure when no other setting is at once no slower and no less accurate (and
better in one of the two). The joint front takes every error measure of the relax,
heap and tap cases together against the total time of the three: a setting is off it
only when another is at least as good in all of them.

The reference's own error is estimated by a second float64 run at twice its dt and
ten times its tolerance ("reference check"); errors below that are not resolved.

Taichi is started (and restarted, for the other precision) here: float64 settings run
first, then float32, and no Simulation is kept across the restart. The backend the
caller had is restored at the end.

    heaplets accuracy [SCENE] [-o DIR] [--taps K] [--repeats R] ...

writes ``accuracy.csv``, ``accuracy.png`` (log-log error against time, front marked) and
``accuracy.json`` (what the study was) into DIR and prints the table; a Ctrl-C keeps the
settings finished (``AccuracyInterrupted``). matplotlib is imported only for the plot; Taichi only
when the study runs.
"""
from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass
from itertools import product
from typing import Callable, Iterable, Sequence

import numpy as np

from .accuracy_report import CASES, COSTS, JOINT_CASES, METRICS, PRECISIONS, Report, Row, pareto_front
from .params import DEFAULT_SCHEME, RKL2_MAX_DT_SAFETY, ModelParams, SolverParams

log = logging.getLogger("taichi_heaplets")

__all__ = ["CASES", "CHECK_INTERVAL", "COSTS", "DEFAULT_MODEL", "DEFAULT_SEED", "DEFAULT_SHAPE", "DEFAULT_START_TAP",
           "DEFAULT_TAPS", "DT_SAFETY", "JOINT_CASES", "METRICS", "PRECISIONS", "REFERENCE", "SLOPE_TOLERANCE",
           "Problem", "Report", "Row", "Setting", "default_problem", "grid", "heap_height", "heap_initial",
           "pareto_front", "problem_from_scene", "run_accuracy"]

#: the tight reference: the explicit scheme in float64, a tenth of the default dt, a tolerance
#: 1000 times smaller
REFERENCE = SolverParams(dt_safety=0.1, slope_tolerance=1e-6, check_interval=16, max_iterations=2_000_000,
                         scheme="explicit")
#: the grid's values (each varied around the defaults; see ``grid``)
DT_SAFETY = (0.5, 1.0, 2.0, 3.0)
SLOPE_TOLERANCE = (1e-2, 1e-3, 1e-4)
CHECK_INTERVAL = (4, 16, 64)

#: the problem studied when no scene is given: the demo scene's A = 12 on 64 x 64, where heaps
#: form by tap 10 and coarsen (at this size A = 16.8 is past the no-pattern threshold, which
#: moves with the lattice: the layer would stay flat)
DEFAULT_SHAPE = (64, 64)
DEFAULT_MODEL = ModelParams(tapping_intensity=12.0)
DEFAULT_SEED = 1
DEFAULT_TAPS = 5
DEFAULT_START_TAP = 20


# ---------------------------------------------------------------- what is run
@dataclass(frozen=True)
class Setting:
    """One point of the grid: a precision and the solver settings.

    role  "default" (SolverParams() as shipped), "reference", "reference check",
          "scene" (the scene's own [solver]) or "" for the other grid points.
    """

    precision: str
    solver: SolverParams
    role: str = ""

    def __post_init__(self):
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision = {self.precision!r} is not allowed; choose 'f32' or 'f64'")
        if not isinstance(self.solver, SolverParams):
            raise ValueError("solver must be a SolverParams")

    @property
    def label(self) -> str:
        s = self.solver
        return f"{self.precision} c={s.dt_safety:g} tol={s.slope_tolerance:g} K={s.check_interval} {s.scheme}"


@dataclass(frozen=True)
class Problem:
    """The fixed input of a study: lattice, model, seed, the unrelaxed initial field
    (float64, (N, M)), the number of whole taps of the ``taps`` case and the tap after
    which the tap cases start (``start_tap``; 0: from the relaxed initial state)."""

    name: str
    shape: tuple[int, int]
    model: ModelParams
    seed: int
    initial: np.ndarray
    taps: int
    start_tap: int = DEFAULT_START_TAP

    def __post_init__(self):
        from .params import check_heights
        if not isinstance(self.model, ModelParams):
            raise ValueError("model must be a ModelParams")
        a = check_heights(self.initial, tuple(self.shape), "initial")
        object.__setattr__(self, "initial", np.asarray(a, dtype=np.float64))
        if isinstance(self.taps, bool) or not isinstance(self.taps, (int, np.integer)) or self.taps < 1:
            raise ValueError(f"taps = {self.taps!r} is out of range; allowed: integers >= 1")
        if isinstance(self.start_tap, bool) or not isinstance(self.start_tap, (int, np.integer)) \
                or self.start_tap < 0:
            raise ValueError(f"start_tap = {self.start_tap!r} is out of range; allowed: integers >= 0")

    @property
    def heap_height(self) -> float:
        return heap_height(self.shape, self.model)


def heap_height(shape: tuple[int, int], model: ModelParams) -> float:
    """The column of the heap case: the cone pi r^2 (s_c r) / 3 of radius r = min(N, M) / 4."""
    r = min(shape) / 4
    return max(10.0, math.pi * r ** 3 * model.critical_slope / 3)


def heap_initial(shape: tuple[int, int], model: ModelParams) -> np.ndarray:
    """The heap case's column at the centre of an empty lattice: l = sum n^2 / sum n is
    then the cone's alone, proportional to its slope."""
    n = np.zeros(shape)
    n[shape[0] // 2, shape[1] // 2] = heap_height(shape, model)
    return n


def default_problem(shape: tuple[int, int] = DEFAULT_SHAPE, taps: int = DEFAULT_TAPS,
                    model: ModelParams = DEFAULT_MODEL, seed: int = DEFAULT_SEED,
                    start_tap: int = DEFAULT_START_TAP) -> Problem:
    """The paper's initial state (uniform in [0, 5], from the seed) under ``model``."""
    from .reference import initial_heights
    shape = (int(shape[0]), int(shape[1]))
    return Problem(default_name(shape, model, seed), shape, model, seed, initial_heights(shape, seed, np.float64),
                   taps, start_tap)


def default_name(shape: tuple[int, int], model: ModelParams, seed: int) -> str:
    """The name of ``default_problem``'s problem (which names its output folder)."""
    return f"{shape[0]}x{shape[1]}_A{model.tapping_intensity:g}_seed{seed}"


def problem_from_scene(scene, taps: int = DEFAULT_TAPS, start_tap: int = DEFAULT_START_TAP) -> Problem:
    """The lattice, first model, seed and initial state of a scene (``scene.Scene``);
    a batch contributes its first replica."""
    from .reference import initial_heights
    a = scene.initial_heights()
    if a is None:
        a = initial_heights(scene.shape, scene.seed, np.float64)
    a = np.asarray(a)
    if a.ndim == 3:
        a = a[0]
    return Problem(scene.name, tuple(scene.shape), scene.models[0], scene.seed, a, taps, start_tap)


def grid(dt_safety: Sequence[float] = DT_SAFETY, slope_tolerance: Sequence[float] = SLOPE_TOLERANCE,
         check_interval: Sequence[int] = CHECK_INTERVAL, precisions: Sequence[str] = PRECISIONS,
         full: bool = False, extra: Iterable[SolverParams] = (),
         schemes: Sequence[str] = (DEFAULT_SCHEME,)) -> list[Setting]:
    """The settings of a study, for each precision and each relaxation scheme
    (SolverParams.scheme): every (dt_safety, slope_tolerance) pair at the default
    check_interval, and every check_interval at the default dt_safety and tolerance
    (``full``: the whole product of the three). The defaults, SolverParams(), are always
    included (role "default", whatever ``schemes``); ``extra`` adds more solver settings
    (role "scene"). rkl2 leaves out the dt_safety above RKL2_MAX_DT_SAFETY (refused)."""
    d = SolverParams()
    combos: list[tuple[float, float, int]] = []
    if full:
        combos += list(product(dt_safety, slope_tolerance, check_interval))
    else:
        combos += [(c, t, d.check_interval) for c, t in product(dt_safety, slope_tolerance)]
        combos += [(d.dt_safety, d.slope_tolerance, k) for k in check_interval]
    combos.append((d.dt_safety, d.slope_tolerance, d.check_interval))
    extra = list(extra)
    out: list[Setting] = []
    for precision in precisions:
        seen: set[SolverParams] = set()
        for scheme, (c, t, k) in product(schemes, combos):
            if scheme == "rkl2" and c > RKL2_MAX_DT_SAFETY:     # refused: it can cycle there
                continue
            s = SolverParams(dt_safety=c, slope_tolerance=t, check_interval=k, max_iterations=d.max_iterations,
                             scheme=scheme)
            if s not in seen:
                seen.add(s)
                out.append(Setting(precision, s, "default" if s == d else ""))
        for s in (d, *extra):
            if s not in seen:
                seen.add(s)
                out.append(Setting(precision, s, "default" if s == d else "scene"))
    return out


# ---------------------------------------------------------------- running
def _errors(h: np.ndarray, ref: np.ndarray, V_ref: float) -> tuple[float, float, float, float]:
    from .reference import measures
    d = np.abs(h.astype(np.float64) - ref)
    V = measures(h.astype(np.float64))["V"]
    V_rel = abs(V - V_ref) / V_ref if V_ref > 0 else abs(V - V_ref)
    return float(d.mean()), float(d.max()), float(V_rel), float(V)


class _Runner:
    """Runs the cases of one setting in the current backend."""

    def __init__(self, problem: Problem, dtype):
        self.problem = problem
        self.dtype = dtype

    def _sim(self, setting: Setting, start: np.ndarray, mean: float, k: int = 0):
        from .simulation import Simulation
        p = self.problem
        a = start.astype(self.dtype)
        sim = Simulation(p.shape, p.model, setting.solver, seed=p.seed, initial=a)
        sim.set_heights(a, mean_thickness=mean)
        sim.set_tap(k)          # the next tap draws the random numbers of tap k + 1
        return sim

    def advance(self, mean: float) -> np.ndarray:
        """The state after ``start_tap`` taps from the initial state, under the reference's
        scheme at the default settings (so the problem does not move with the default scheme)."""
        start = SolverParams(scheme=REFERENCE.scheme)
        sim = self._sim(Setting("f64", start), self.problem.initial, mean)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim.relax()
            for _ in range(self.problem.start_tap):
                sim.step()
        h = sim.heights().astype(np.float64)
        del sim
        return h

    def run(self, setting: Setting, kind: str, start: np.ndarray, mean: float, repeats: int
            ) -> list[tuple[str, np.ndarray, float, float, int, bool, float]]:
        """kind "relax" or "heap": [(kind, ...)], one relaxation; kind "taps": [("tap", ...),
        ("taps", ...)], the first whole tap and all of them, from one run. Each entry is
        (case, field, best wall seconds, best CPU seconds, iterations, converged, mass
        drift); the fields are those of the last repeat."""
        from .simulation import RelaxationWarning

        def relaxation_warned(caught):
            return any(issubclass(w.category, RelaxationWarning) for w in caught)

        best: dict[str, tuple[float, float]] = {}
        out: dict[str, tuple] = {}
        for _ in range(max(1, repeats)):
            sim = self._sim(setting, start, mean, self.problem.start_tap if kind == "taps" else 0)
            sim.relaxation.allocate()       # a run allocates once; the timed relaxation leaves it out
            m0 = float(sim.heights().astype(np.float64).sum())
            marks: list[tuple[str, float, float, int, np.ndarray | None, bool]] = []
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RelaxationWarning)
                wall = cpu = 0.0
                iterations = 0
                for k in range(1 if kind != "taps" else self.problem.taps):
                    t0, c0 = time.perf_counter(), time.process_time()
                    iterations += int(sim.relax() if kind != "taps" else sim.step())
                    wall += time.perf_counter() - t0
                    cpu += time.process_time() - c0
                    if kind == "taps" and k == 0:
                        marks.append(("tap", wall, cpu, iterations, sim.heights(), not relaxation_warned(caught)))
                marks.append((kind, wall, cpu, iterations, None, not relaxation_warned(caught)))
            h_end = sim.heights()
            del sim
            for case, wall, cpu, iters, h, ok in marks:
                h = h_end if h is None else h
                drift = abs(float(h.astype(np.float64).sum()) - m0) / m0 if m0 > 0 else 0.0
                w0, c0 = best.get(case, (math.inf, math.inf))
                best[case] = (min(w0, wall), min(c0, cpu))
                out[case] = (h, iters, ok, drift)
        return [(case, out[case][0], *best[case], *out[case][1:]) for case in out]

    def warm_up(self, setting: Setting) -> float:
        """Compile the kernels this setting uses: one relaxation and one tap on the
        problem's own lattice, whose size decides the launch plan (its lanes, its layout),
        so that no timed run compiles (an 8 x 8 lattice took 8 lanes where 16 x 16 takes
        16, and the 64 x 64 study then timed rkl1's compilation, 1.5 s, as its relaxation)."""
        from .simulation import Simulation
        p = self.problem
        t0 = time.perf_counter()
        sim = Simulation(p.shape, p.model, setting.solver, seed=p.seed,
                         initial=np.asarray(p.initial, dtype=self.dtype))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim.relax()
            sim.step()
        del sim
        return time.perf_counter() - t0


class AccuracyInterrupted(KeyboardInterrupt):
    """A Ctrl-C during ``run_accuracy``: ``report`` holds the settings finished before it
    (their fronts marked among themselves), or is None when the reference was not."""

    def __init__(self, report: "Report | None"):
        super().__init__()
        self.report = report


def run_accuracy(problem: Problem, settings: Sequence[Setting] | None = None, *,
                 reference: SolverParams = REFERENCE, repeats: int = 3, arch: str = "cpu",
                 threads: int | None = None, progress: Callable[[str], None] | None = None,
                 time_resolution: float = 0.1, error_resolution: float = 0.01, cost: str = "wall") -> Report:
    """Run every setting on every case and compare with the reference (see the module
    docstring). ``progress`` is called with a line per finished setting; ``cost`` ("wall",
    "cpu" or "iterations") and the resolutions are those of the Pareto fronts
    (``pareto_front``; ``Report.refront`` weighs them again)."""
    from . import backend as _backend
    if isinstance(repeats, bool) or not isinstance(repeats, (int, np.integer)) or repeats < 1:
        raise ValueError(f"repeats = {repeats!r} is out of range; allowed: integers >= 1")
    if not isinstance(reference, SolverParams):
        raise ValueError("reference must be a SolverParams")
    from .params import check_choice, check_range
    check_range("time_resolution", time_resolution, lo=0)
    check_range("error_resolution", error_resolution, lo=0)
    check_choice("cost", cost, COSTS)
    settings = list(grid() if settings is None else settings)
    for s in settings:
        if not isinstance(s, Setting):
            raise ValueError(f"settings must be Setting objects, got {s!r}")
    say = progress or (lambda line: log.info("%s", line))
    ref_setting = Setting("f64", reference, "reference")
    check = Setting("f64", reference.replace(dt_safety=min(3.0, 2 * reference.dt_safety),
                                             slope_tolerance=10 * reference.slope_tolerance),
                    "reference check")
    previous = _backend.current_or_none()
    rows: list[Row] = []
    ref_field: dict[str, np.ndarray] = {}
    ref_V: dict[str, float] = {}
    start: dict[str, np.ndarray] = {"relax": problem.initial, "heap": heap_initial(problem.shape, problem.model)}
    mean = float(problem.initial.mean())
    got_arch = arch

    def report_of(rows: list[Row]) -> Report:
        report = Report(problem, rows, ref_setting, ref_V, got_arch, repeats, time_resolution, error_resolution,
                        cost)
        report.mark_fronts()
        return report

    try:
        for precision in ("f64", "f32"):
            todo = [s for s in settings if s.precision == precision]
            if precision == "f64":
                todo = [ref_setting, check] + [s for s in todo if s.solver not in (reference, check.solver)]
            if not todo:
                continue
            be = _backend.init(arch=arch, precision=precision, threads=threads)
            got_arch = be.arch
            runner = _Runner(problem, np.float64 if precision == "f64" else np.float32)
            if precision == "f64" and problem.start_tap > 0:
                start["taps"] = runner.advance(mean)
            for s in todo:
                compile_s = runner.warm_up(s)
                done: list[Row] = []
                for kind in ("relax", "heap", "taps"):
                    if kind == "taps" and kind not in start:
                        start["taps"] = ref_field["relax"]      # start_tap = 0: the reference's relaxed start
                    for case, h, secs, cpu, iters, conv, drift in runner.run(
                            s, kind, start[kind], mean, 1 if s.role == "reference" else repeats):
                        if s.role == "reference":
                            ref_field[case] = h.astype(np.float64)
                            ref_V[case] = _errors(h, ref_field[case], 1.0)[3]
                        L1, Linf, V_rel, V = _errors(h, ref_field[case], ref_V[case])
                        done.append(Row(case, s, secs, compile_s, iters, L1, Linf, V_rel, drift, conv, V, cpu))
                rows += done
                say(f"{s.label:<38} " + "  ".join(
                    f"{r.case}: {r.seconds:.3f} s, L1 {r.L1:.2e}, V_rel {r.V_rel:.2e}" for r in done))
    except KeyboardInterrupt:
        raise AccuracyInterrupted(report_of(rows) if rows else None) from None
    finally:
        if previous is not None:
            _backend.init(arch=previous.requested, precision=previous.precision, threads=previous.threads)
    return report_of(rows)

