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
        ``start_tap`` taps (run once, float64, SolverParams()), or, with start_tap = 0,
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

writes ``accuracy.csv`` and ``accuracy.png`` (log-log error against time, front marked)
into DIR and prints the table. matplotlib is imported only for the plot; Taichi only
when the study runs.
"""
from __future__ import annotations

import argparse
import csv
import io
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .params import SCHEMES, ModelParams, SolverParams

log = logging.getLogger("taichi_heaplets")

CASES = ("relax", "heap", "tap", "taps")
JOINT_CASES = ("relax", "heap", "tap")
COSTS = ("wall", "cpu", "iterations")      # the taps case's pointwise errors are chaotic, see above
METRICS = ("L1", "Linf", "V_rel")
PRECISIONS = ("f64", "f32")

#: the tight reference: float64, a tenth of the default dt, a tolerance 1000 times smaller
REFERENCE = SolverParams(dt_safety=0.1, slope_tolerance=1e-6, check_interval=16, max_iterations=2_000_000)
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
        scheme = "" if s.scheme == "explicit" else f" {s.scheme}"
        return f"{self.precision} c={s.dt_safety:g} tol={s.slope_tolerance:g} K={s.check_interval}{scheme}"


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
    return Problem(f"{shape[0]}x{shape[1]}_A{model.tapping_intensity:g}_seed{seed}", shape, model, seed,
                   initial_heights(shape, seed, np.float64), taps, start_tap)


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
         schemes: Sequence[str] = ("explicit",)) -> list[Setting]:
    """The settings of a study, for each precision and each relaxation scheme
    (SolverParams.scheme): every (dt_safety, slope_tolerance) pair at the default
    check_interval, and every check_interval at the default dt_safety and tolerance
    (``full``: the whole product of the three). The defaults, SolverParams(), are always
    included (role "default"); ``extra`` adds more solver settings (role "scene")."""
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
            s = SolverParams(dt_safety=c, slope_tolerance=t, check_interval=k, max_iterations=d.max_iterations,
                             scheme=scheme)
            if s not in seen:
                seen.add(s)
                out.append(Setting(precision, s, "default" if s == d else ""))
        for s in extra:
            if s not in seen:
                seen.add(s)
                out.append(Setting(precision, s, "scene"))
    return out


# ---------------------------------------------------------------- results
@dataclass
class Row:
    """One setting on one case."""

    case: str
    setting: Setting
    seconds: float            # wall time of the case (best of the repeats)
    compile_seconds: float    # the first, untimed run on a small lattice (kernel compilation)
    iterations: int           # relaxation iterations (summed over the taps)
    L1: float                 # mean |n - n_ref| per site (grains)
    Linf: float               # max |n - n_ref| (grains)
    V_rel: float              # |V - V_ref| / V_ref
    mass_drift: float         # |mass - mass at the start| / mass at the start
    converged: bool           # no relaxation stopped at max_iterations
    V: float = math.nan
    cpu_seconds: float = math.nan   # CPU time of this process over the case (all its threads; best of the repeats)
    front: dict[str, bool] = field(default_factory=dict)   # metric -> on the Pareto front

    def cost(self, kind: str) -> float:
        """What the fronts weigh errors against: "wall" seconds, "cpu" seconds or "iterations"."""
        return {"wall": self.seconds, "cpu": self.cpu_seconds, "iterations": float(self.iterations)}[kind]


def pareto_front(seconds: Sequence[float], errors: Sequence[float], time_resolution: float = 0.0,
                 error_resolution: float = 0.0) -> np.ndarray:
    """Mask of the points no other point dominates. q dominates p when q is no slower and
    no less accurate than p, and better in one of the two; differences within the
    resolutions (relative: q is "no slower" when t_q <= t_p (1 + time_resolution), and
    "faster" when t_q (1 + time_resolution) < t_p; the same for errors) do not count.
    With zero resolutions this is the strict Pareto front. NaN points are never on the
    front and never dominate."""
    t = np.asarray(seconds, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    rt, re = 1.0 + float(time_resolution), 1.0 + float(error_resolution)
    ok = np.isfinite(t) & np.isfinite(e)
    on = ok.copy()
    for i in np.flatnonzero(ok):
        dom = ok & (t <= t[i] * rt) & (e <= e[i] * re) & ((t * rt < t[i]) | (e * re < e[i]))
        if dom.any():
            on[i] = False
    return on


@dataclass
class Report:
    """The outcome of ``run_accuracy``: one Row per setting and case."""

    problem: Problem
    rows: list[Row]
    reference: Setting
    reference_V: dict[str, float]
    arch: str
    repeats: int
    time_resolution: float = 0.1      # see pareto_front: timing noise on a shared machine
    error_resolution: float = 0.01
    cost: str = "wall"                # what the fronts weigh errors against (Row.cost)

    @property
    def _cost_name(self) -> str:
        return {"wall": "wall time (s)", "cpu": "CPU time (s)", "iterations": "iterations"}[self.cost]

    def rows_of(self, case: str, *, with_reference: bool = False) -> list[Row]:
        return [r for r in self.rows if r.case == case and (with_reference or r.setting.role != "reference")]

    def refront(self, cost: str | None = None, time_resolution: float | None = None,
                error_resolution: float | None = None) -> "Report":
        """Weigh the fronts again with another cost or resolution (in place; returns self)."""
        from .params import check_choice
        if cost is not None:
            self.cost = check_choice("cost", cost, COSTS)
        if time_resolution is not None:
            self.time_resolution = float(time_resolution)
        if error_resolution is not None:
            self.error_resolution = float(error_resolution)
        self.mark_fronts()
        return self

    def mark_fronts(self) -> None:
        """Set ``row.front[metric]`` for every case and error measure (the reference itself,
        with zero error, is left out)."""
        for case in CASES:
            rows = self.rows_of(case)
            for m in METRICS:
                on = pareto_front([r.cost(self.cost) for r in rows], [getattr(r, m) for r in rows],
                                  self.time_resolution, self.error_resolution)
                for r, f in zip(rows, on):
                    r.front[m] = bool(f)
            for r in self.rows_of(case, with_reference=True):
                if r.setting.role == "reference":
                    r.front = {m: False for m in METRICS}

    def settings(self) -> list[Setting]:
        out: list[Setting] = []
        for r in self.rows:
            if r.setting not in out:
                out.append(r.setting)
        return out

    def joint_front(self) -> dict[Setting, bool]:
        """Setting -> on the joint front (every error measure of JOINT_CASES against their
        total time; see the module docstring). The reference is left out."""
        settings = [s for s in self.settings() if s.role != "reference"]
        by = {(r.setting, r.case): r for r in self.rows}
        t, e = [], []
        for s in settings:
            rows = [by.get((s, c)) for c in JOINT_CASES]
            if any(r is None for r in rows):
                t.append(math.nan)
                e.append([math.nan] * (len(JOINT_CASES) * len(METRICS)))
                continue
            t.append(sum(r.cost(self.cost) for r in rows))
            e.append([getattr(r, m) for r in rows for m in METRICS])
        t, e = np.asarray(t), np.asarray(e)
        rt, re = 1 + self.time_resolution, 1 + self.error_resolution
        ok = np.isfinite(t) & np.isfinite(e).all(axis=1)
        out = {}
        for i, s in enumerate(settings):
            if not ok[i]:
                out[s] = False
                continue
            no_worse = ok & (t <= t[i] * rt) & (e <= e[i] * re).all(axis=1)
            better = (t * rt < t[i]) | (e * re < e[i]).any(axis=1)
            out[s] = not (no_worse & better).any()
        return out

    def defaults(self, precision: str | None = None) -> list[Row]:
        return [r for r in self.rows if r.setting.role == "default"
                and (precision is None or r.setting.precision == precision)]

    def reference_error(self, case: str) -> Row | None:
        """The "reference check" row: an estimate of the reference's own error."""
        for r in self.rows_of(case):
            if r.setting.role == "reference check":
                return r
        return None

    def defaults_on_front(self) -> dict[tuple[str, str, str], bool]:
        """(precision, case, metric) -> whether SolverParams() is on that front."""
        return {(r.setting.precision, r.case, m): r.front.get(m, False) for r in self.defaults() for m in METRICS}

    # ------------------------------------------------------------ output
    COLUMNS = ("case", "precision", "scheme", "dt_safety", "slope_tolerance", "check_interval", "role", "seconds",
               "cpu_seconds", "compile_seconds", "iterations", "L1", "Linf", "V_rel", "mass_drift", "converged", "V",
               "front_L1", "front_Linf", "front_V_rel", "front_joint")

    def records(self) -> list[dict[str, Any]]:
        out = []
        joint = self.joint_front()
        for r in self.rows:
            s = r.setting.solver
            out.append({"case": r.case, "precision": r.setting.precision, "scheme": s.scheme, "dt_safety": s.dt_safety,
                        "slope_tolerance": s.slope_tolerance, "check_interval": s.check_interval,
                        "role": r.setting.role, "seconds": r.seconds, "cpu_seconds": r.cpu_seconds,
                        "compile_seconds": r.compile_seconds,
                        "iterations": r.iterations, "L1": r.L1, "Linf": r.Linf, "V_rel": r.V_rel,
                        "mass_drift": r.mass_drift, "converged": r.converged, "V": r.V,
                        **{f"front_{m}": r.front.get(m, False) for m in METRICS},
                        "front_joint": joint.get(r.setting, False)})
        return out

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.COLUMNS, lineterminator="\n")
        w.writeheader()
        for rec in self.records():
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in rec.items()})
        return buf.getvalue()

    def write_csv(self, path) -> Path:
        from .recorders.files import write_text
        path = Path(path)
        write_text(path, self.to_csv())
        return path

    def table(self) -> str:
        """The table as text: one block per case, fastest first; * marks a point on the
        front (L1, Linf, V_rel in that order), D the defaults, R the reference."""
        p = self.problem
        lines = [f"accuracy of the relaxation: {p.name}, {p.shape[0]} x {p.shape[1]}, "
                 f"A = {p.model.tapping_intensity:g}, seed {p.seed}, arch {self.arch}, best of {self.repeats}",
                 f"cases: relax (the initial state), heap (a column of {p.heap_height:.4g} relaxing into a cone), "
                 f"tap (tap k = {p.start_tap + 1}), taps "
                 f"(k = {p.start_tap + 1}..{p.start_tap + p.taps}), from "
                 + (f"the state after {p.start_tap} taps (f64, SolverParams())" if p.start_tap
                    else "the reference's relaxed initial state"),
                 f"reference: {self.reference.label}"]
        head = (f"{'':2} {'prec':4} {'scheme':8} {'c':>5} {'tol':>7} {'K':>3} {'seconds':>9} {'cpu s':>9} {'iters':>7} "
                f"{'L1':>9} {'Linf':>9} {'V_rel':>9} {'drift':>9} front")
        for case in CASES:
            rows = sorted(self.rows_of(case, with_reference=True), key=lambda r: r.cost(self.cost))
            lines += ["", f"case {case}" + (f" (V_ref = {self.reference_V[case]:.6g})" if case in self.reference_V
                                            else ""), head]
            for r in rows:
                s = r.setting.solver
                tag = {"default": "D", "reference": "R", "reference check": "r", "scene": "S"}.get(r.setting.role, "")
                front = "".join("*" if r.front.get(m) else "." for m in METRICS)
                conv = "" if r.converged else "  (hit max_iterations)"
                lines.append(f"{tag:2} {r.setting.precision:4} {s.scheme:8} {s.dt_safety:5g} {s.slope_tolerance:7.0e} "
                             f"{s.check_interval:3d} {r.seconds:9.4f} {r.cpu_seconds:9.4f} {r.iterations:7d} "
                             f"{r.L1:9.2e} {r.Linf:9.2e} "
                             f"{r.V_rel:9.2e} {r.mass_drift:9.2e} {front}{conv}")
        lines += ["", "D: SolverParams() defaults, R: the reference, r: reference check (twice its dt, ten "
                      "times its tolerance: about the reference's own error); front: * on the Pareto front of "
                      f"({self._cost_name}, L1), ({self._cost_name}, Linf), ({self._cost_name}, V_rel), "
                      f"differences under {100 * self.time_resolution:g} % in cost and "
                      f"{100 * self.error_resolution:g} % in error not counting"]
        on = self.defaults_on_front()
        for prec in PRECISIONS:
            for case in CASES:
                keys = [(prec, case, m) for m in METRICS if (prec, case, m) in on]
                if keys:
                    off = [m for (_, _, m) in keys if not on[(prec, case, m)]]
                    lines.append(f"defaults ({prec}) on the front of case {case}: "
                                 + ("all measures" if not off else
                                    "none" if len(off) == len(keys) else f"not for {', '.join(off)}"))
        joint = self.joint_front()
        lines += ["", f"joint front (all measures of {', '.join(JOINT_CASES)} against their total "
                      f"{self._cost_name}):"]
        for st, on_front in joint.items():
            if on_front:
                lines.append(f"  {st.label}" + (f"  ({st.role})" if st.role else ""))
        for st in joint:
            if st.role == "default":
                lines.append(f"defaults ({st.precision}) on the joint front: {'yes' if joint[st] else 'no'}")
        return "\n".join(lines)

    def plot(self, path, dpi: int = 110) -> Path:
        """Log-log error against wall time, one panel per case and error measure; the
        front is the line, the defaults are stars, the reference check a cross."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.ticker import NullFormatter
        fig = Figure(figsize=(4.2 * len(METRICS), 3.6 * len(CASES)), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(CASES), len(METRICS), squeeze=False)
        colours = {"f64": "tab:blue", "f32": "tab:orange"}
        markers = dict(zip(SCHEMES, "o^sD"))
        for i, case in enumerate(CASES):
            rows = self.rows_of(case)
            for j, m in enumerate(METRICS):
                ax = axes[i][j]
                floor = _floor([getattr(r, m) for r in rows])
                for prec, scheme in product(PRECISIONS, SCHEMES):
                    pts = [r for r in rows if r.setting.precision == prec and r.setting.solver.scheme == scheme]
                    if pts:
                        ax.scatter([r.cost(self.cost) for r in pts], [max(getattr(r, m), floor) for r in pts], s=18,
                                   color=colours[prec], marker=markers[scheme], alpha=0.75, label=f"{prec} {scheme}")
                check = self.reference_error(case)
                if check is not None and getattr(check, m) > 0:
                    ax.axhline(getattr(check, m), color="grey", ls=":", lw=1,
                               label="reference's own error (estimate)")
                front = sorted((r for r in rows if r.front.get(m)), key=lambda r: r.cost(self.cost))
                if front:
                    ax.plot([r.cost(self.cost) for r in front], [max(getattr(r, m), floor) for r in front], "-",
                            color="k", lw=1, label="Pareto front", zorder=1)
                for r in rows:
                    if r.setting.role == "default":
                        ax.scatter([r.cost(self.cost)], [max(getattr(r, m), floor)], marker="*", s=160,
                                   facecolor=colours[r.setting.precision], edgecolor="k", zorder=3,
                                   label=f"defaults {r.setting.precision}")
                    elif r.setting.role == "reference check":
                        ax.scatter([r.cost(self.cost)], [max(getattr(r, m), floor)], marker="x", s=50, color="k",
                                   zorder=3, label="reference check")
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())     # no crowded minor labels on short axes
                ax.set_xlabel(self._cost_name)
                ax.set_ylabel({"L1": "L1 (grains per site)", "Linf": "Linf (grains)",
                               "V_rel": "|V - V_ref| / V_ref"}[m])
                ax.set_title(f"{case}: {m}", fontsize=10)
                ax.grid(True, which="both", alpha=0.25)
                if i == 0 and j == 0:
                    ax.legend(fontsize=7, loc="best")
        p = self.problem
        fig.suptitle(f"error against wall time ({p.name}, {p.shape[0]}x{p.shape[1]}, taps "
                     f"{p.start_tap + 1}..{p.start_tap + p.taps}, "
                     f"reference {self.reference.label})", fontsize=10)
        path = Path(path)
        from .recorders.files import atomic_path
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
        return path


def _floor(values: Sequence[float]) -> float:
    """Zeros are drawn at a tenth of the smallest positive value (log axes)."""
    pos = [v for v in values if v > 0 and math.isfinite(v)]
    return min(pos) / 10 if pos else 1e-16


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
        sim.k = k          # the next tap draws the random numbers of tap k + 1
        return sim

    def advance(self, mean: float) -> np.ndarray:
        """The state after ``start_tap`` taps from the initial state, under SolverParams()."""
        sim = self._sim(Setting("f64", SolverParams()), self.problem.initial, mean)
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
        """Compile the kernels this setting uses (a tiny lattice, same template arguments)."""
        from .simulation import Simulation
        p = self.problem
        t0 = time.perf_counter()
        small = np.asarray(self.problem.initial[:8, :8], dtype=self.dtype)
        sim = Simulation(small.shape, p.model, setting.solver, seed=p.seed, initial=small)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim.relax()
            sim.step()
        del sim
        return time.perf_counter() - t0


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
    previous = _backend._current
    rows: list[Row] = []
    ref_field: dict[str, np.ndarray] = {}
    ref_V: dict[str, float] = {}
    start: dict[str, np.ndarray] = {"relax": problem.initial, "heap": heap_initial(problem.shape, problem.model)}
    mean = float(problem.initial.mean())
    got_arch = arch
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
                say(f"{s.label:<32} " + "  ".join(
                    f"{r.case}: {r.seconds:.3f} s, L1 {r.L1:.2e}, V_rel {r.V_rel:.2e}" for r in done))
    finally:
        if previous is not None:
            _backend.init(arch=previous.requested, precision=previous.precision, threads=previous.threads)
    report = Report(problem, rows, ref_setting, ref_V, got_arch, repeats, time_resolution, error_resolution, cost)
    report.mark_fronts()
    return report


# ---------------------------------------------------------------- the command
def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated numbers, e.g. 0.5,1,2") from None


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated integers, e.g. 4,16,64") from None


def _names(text: str, allowed: Sequence[str], hint: str) -> list[str]:
    """A comma-separated list of names, each one of ``allowed``."""
    out = [x.strip() for x in text.split(",") if x.strip()]
    if not out or any(x not in allowed for x in out):
        raise argparse.ArgumentTypeError(f"{text!r}: {hint}")
    return out


def _schemes(text: str) -> list[str]:
    return _names(text, SCHEMES, f"choose from {', '.join(SCHEMES)}, comma-separated")


def _precisions(text: str) -> list[str]:
    return _names(text, PRECISIONS, "give f32, f64 or f64,f32")


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "accuracy", help="error against wall time of the relaxation's solver settings",
        description="For one initial state and seed, relax it and run a few whole taps under a grid of "
                    "solver settings (dt_safety, slope_tolerance, check_interval, f32 and f64); compare each "
                    "with a tight float64 reference (L1, Linf, relative error of V, mass drift) beside its "
                    "wall time. Prints the table and writes accuracy.csv and accuracy.png (log-log, Pareto "
                    "front marked) into the output folder.")
    p.add_argument("scene", type=Path, nargs="?", metavar="SCENE",
                   help="a scene file: its lattice, first model, seed and initial state are used (default: "
                        f"the paper's random state, {DEFAULT_SHAPE[0]} x {DEFAULT_SHAPE[1]}, "
                        f"A = {DEFAULT_MODEL.tapping_intensity:g}, seed {DEFAULT_SEED})")
    p.add_argument("-o", "--output", type=Path, metavar="DIR",
                   help="where accuracy.csv and accuracy.png go (default: runs/accuracy-<scene name>)")
    p.add_argument("--taps", type=int, default=DEFAULT_TAPS, metavar="K",
                   help=f"whole taps of the taps case (default {DEFAULT_TAPS})")
    p.add_argument("--from-tap", type=int, default=DEFAULT_START_TAP, metavar="K0",
                   help="the tap cases start from the state after K0 taps (float64, default solver; "
                        f"default {DEFAULT_START_TAP}, when heaps have formed); 0: the relaxed initial state")
    p.add_argument("--size", type=int, metavar="N", help="an N x N lattice instead of the scene's")
    p.add_argument("--seed", type=int, help="the seed (overrides the scene's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key, as in `heaplets run` (e.g. --set model.tapping_intensity=6)")
    p.add_argument("--dt-safety", type=_floats, default=list(DT_SAFETY), metavar="LIST",
                   help=f"dt safety factors c (default {','.join(map(str, DT_SAFETY))})")
    p.add_argument("--tolerance", type=_floats, default=list(SLOPE_TOLERANCE), metavar="LIST",
                   help=f"slope tolerances (default {','.join(f'{t:g}' for t in SLOPE_TOLERANCE)})")
    p.add_argument("--check-interval", type=_ints, default=list(CHECK_INTERVAL), metavar="LIST",
                   help=f"check intervals (default {','.join(map(str, CHECK_INTERVAL))})")
    p.add_argument("--scheme", type=_schemes, default=["explicit"], metavar="LIST",
                   help=f"relaxation schemes to study, of {','.join(SCHEMES)} (default explicit); each runs the "
                        "whole grid")
    p.add_argument("--precision", type=_precisions, default=list(PRECISIONS), metavar="LIST",
                   help="precisions to study: f64,f32 (default), f64 or f32")
    p.add_argument("--full", action="store_true",
                   help="the whole product of the three lists (default: dt x tolerance, then the check "
                        "intervals at the default dt and tolerance)")
    p.add_argument("--repeats", type=int, default=3, metavar="R", help="timed runs per setting; the best counts")
    p.add_argument("--time-resolution", type=float, default=0.1, metavar="F",
                   help="relative time differences below F do not count on the Pareto front (default 0.1: "
                        "timing noise); errors within 1 %% count as equal")
    p.add_argument("--cost", choices=COSTS, default="wall",
                   help="what the fronts weigh errors against: wall time (default), the process's CPU time "
                        "(steadier on a shared machine) or relaxation iterations")
    p.add_argument("--arch", choices=("auto", "cpu", "gpu", "cuda", "vulkan"), default=None,
                   help="the backend (default: the scene's, else cpu)")
    p.add_argument("--threads", type=int, metavar="N", help="CPU threads")
    p.add_argument("--no-plot", action="store_true", help="write the CSV only")
    p.add_argument("-v", "--verbose", action="store_true", help="log each setting's result as it finishes")
    p.set_defaults(func=main)
    return p


def main(args) -> int:
    scene = None
    if args.scene is not None:
        from .commands.run import overrides_of
        from .scene import load_scene
        overrides = overrides_of(argparse.Namespace(set=args.set))
        if args.size is not None:
            overrides["lattice.size"] = args.size
        if args.seed is not None:
            overrides["run.seed"] = args.seed
        scene = load_scene(args.scene, overrides)
        problem = problem_from_scene(scene, args.taps, args.from_tap)
        extra = [scene.solver] if scene.solver != SolverParams() else []
        arch = args.arch or scene.arch
        threads = args.threads if args.threads is not None else scene.threads
    else:
        if args.set:
            raise ValueError("--set needs a SCENE to override")
        size = args.size if args.size is not None else DEFAULT_SHAPE[0]
        if size < 1:
            raise ValueError(f"--size = {size} is out of range; allowed: integers >= 1")
        problem = default_problem((size, size), args.taps,
                                  seed=args.seed if args.seed is not None else DEFAULT_SEED, start_tap=args.from_tap)
        extra = []
        arch = args.arch or "cpu"
        threads = args.threads
    settings = grid(args.dt_safety, args.tolerance, args.check_interval, args.precision, full=args.full,
                    extra=extra, schemes=args.scheme)
    out = args.output or Path("runs") / f"accuracy-{problem.name}"
    if args.repeats < 1:
        raise ValueError(f"--repeats = {args.repeats} is out of range; allowed: integers >= 1")
    report = run_accuracy(problem, settings, repeats=args.repeats, arch=arch, threads=threads,
                          progress=lambda line: log.info("%s", line), time_resolution=args.time_resolution,
                          cost=args.cost)
    out.mkdir(parents=True, exist_ok=True)
    print(report.table())
    paths = [report.write_csv(out / "accuracy.csv")]
    if not args.no_plot:
        paths.append(report.plot(out / "accuracy.png"))
    print("wrote " + ", ".join(map(str, paths)))
    return 0
